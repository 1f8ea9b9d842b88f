"""Report statistics against numpy on a small hand-made scenario table."""

import numpy as np
import pandas as pd
import pytest

from ipao.core.errors import IpaoError
from ipao.evaluate.metrics import metric_columns
from ipao.report.tables import build_report, load_results, nominal_ipao_vs_ipo


def _fake_results(root, n=40, seed=0):
    rng = np.random.default_rng(seed)
    rows = []
    for method, spread in (("4dro", 0.08), ("ipo", 0.06), ("ipro", 0.04), ("ipao", 0.02)):
        for s in range(-1, n):
            r = {"phantom": "PX", "scenario": s, "method": method,
                 "predictor": "study" if method == "ipao" else ""}
            for m in metric_columns():
                r[m] = 2.0 + (0.0 if s < 0 else rng.normal(0, spread))
            r["delivery_time_s"] = 60.0 + rng.normal()
            r["objective"] = 1.0
            rows.append(r)
    df = pd.DataFrame(rows)
    (root / "PX").mkdir(parents=True)
    df.to_csv(root / "PX" / "scenarios_study.csv", index=False)
    return df


def test_statistics_match_numpy(tmp_path):
    df = _fake_results(tmp_path)
    files = build_report(tmp_path, prescription_gy=2.0, figures=False)
    table = pd.read_csv(files["metrics"])
    for method in ("4dro", "ipo", "ipro", "ipao"):
        for metric in ("ctv_d98", "heart_mean"):
            v = 100 * df[(df.method == method) & (df.scenario >= 0)][metric].to_numpy() / 2.0
            row = table[(table.method == method) & (table.metric == metric)].iloc[0]
            p = np.percentile(v, [5, 25, 50, 75, 95])
            assert row["mean"] == pytest.approx(v.mean())
            for q, x in zip((5, 25, 50, 75, 95), p, strict=True):
                assert row[f"p{q}"] == pytest.approx(x)
            assert row["iqr"] == pytest.approx(p[3] - p[1])
            v_ipro = 100 * df[(df.method == "ipro") & (df.scenario >= 0)][metric].to_numpy() / 2.0
            iqr_ipro = np.subtract(*np.percentile(v_ipro, [75, 25]))
            assert row["iqr_rel_ipro"] == pytest.approx((p[3] - p[1]) / iqr_ipro)
            assert row["nominal"] == pytest.approx(100.0)
            assert row["p5_ci_low"] < row["p5_ci_high"]
            assert row["p5_ci_low"] <= row["p5"] + 1e-9 and row["p5"] <= row["p5_ci_high"] + 1e-9
            assert row["iqr_ci_low"] < row["iqr_ci_high"]
    summary = pd.read_csv(files["summary"])
    assert list(summary.columns) == ["phantom", "method", "ctv_d98_p5", "ctv_d98_iqr", "ctv_d2_mean", "ctv_d2_iqr"]
    assert len(summary) == 4
    # deterministic: same input, same bytes
    first = files["metrics"].read_bytes()
    build_report(tmp_path, prescription_gy=2.0, figures=False)
    assert files["metrics"].read_bytes() == first


def test_report_errors(tmp_path):
    with pytest.raises(IpaoError, match="not found"):
        load_results(tmp_path / "nope")
    with pytest.raises(IpaoError, match="no scenarios"):
        load_results(tmp_path)
    (tmp_path / "PX").mkdir()
    (tmp_path / "PX" / "scenarios_study.csv").write_text("a,b\n1,2\n")
    with pytest.raises(IpaoError, match="missing columns"):
        load_results(tmp_path)


def test_nominal_ipao_vs_ipo_diagnostic(tmp_path):
    df = _fake_results(tmp_path)
    # give the nominal rows distinct, known values: IPO D98 = 1.96 Gy, IPAO 1.93 Gy; D2 2.1/2.2
    sel = df["scenario"] < 0
    df.loc[sel & (df.method == "ipo"), ["ctv_d98", "ctv_d2"]] = [1.96, 2.1]
    df.loc[sel & (df.method == "ipao"), ["ctv_d98", "ctv_d2"]] = [1.93, 2.2]
    df.to_csv(tmp_path / "PX" / "scenarios_study.csv", index=False)
    files = build_report(tmp_path, prescription_gy=2.0, figures=False)
    diag = pd.read_csv(files["nominal_ipao_vs_ipo"])
    assert len(diag) == 1 and diag.phantom[0] == "PX"
    r = diag.iloc[0]
    assert r.ipo_d98 == pytest.approx(98.0) and r.ipao_d98 == pytest.approx(96.5)
    assert r.d98_diff == pytest.approx(-1.5) and r.d98_rel == pytest.approx(-1.5 / 98.0)
    assert r.ipo_d2 == pytest.approx(105.0) and r.ipao_d2 == pytest.approx(110.0)
    assert r.d2_diff == pytest.approx(5.0) and r.d2_rel == pytest.approx(5.0 / 105.0)
    assert r.controller == "study"
    # a horizon variant's nominal replay gets its own row, against the same IPO
    abl = tmp_path / "ablations" / "PX"
    abl.mkdir(parents=True)
    v = df[df.method == "ipao"].copy()
    v.loc[v.scenario < 0, ["ctv_d98", "ctv_d2"]] = [1.95, 2.15]
    v.to_csv(abl / "scenarios_horizon-field.csv", index=False)
    diag = nominal_ipao_vs_ipo(load_results(tmp_path), 2.0, tmp_path)
    assert list(diag.controller) == ["study", "horizon-field"]
    h = diag.iloc[1]
    assert h.ipo_d98 == pytest.approx(98.0) and h.ipao_d98 == pytest.approx(97.5)
    assert h.d2_diff == pytest.approx(2.5)
