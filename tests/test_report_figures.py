"""The report's figures from a small hand-made results folder (and a synthetic spot file)."""

import h5py
import numpy as np
import pandas as pd
import pytest

from ipao.core.store import Plan, write_plan, write_spot_data
from ipao.evaluate.metrics import metric_columns
from ipao.report.figures import (
    all_figures,
    plot_dvh_bands,
    prediction_cases,
    read_dvh_results,
)
from ipao.report.tables import load_results
from synthetic import make_spot_data

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
SPREAD = {"4dro": 0.06, "ipo": 0.05, "ipro": 0.035, "ipao": 0.02, "oracle": 0.012}


def _png_size(path):
    head = path.read_bytes()[:24]
    assert head[:8] == PNG_MAGIC
    return int.from_bytes(head[16:20], "big"), int.from_bytes(head[20:24], "big")


def _dvh(grid, centre, width):
    """A smooth cumulative CTV DVH: fraction of volume >= each grid dose."""
    return 1.0 / (1.0 + np.exp((grid - centre) / width))


def _write_phantom(root, phantom, n=30, seed=0, methods=("4dro", "ipo", "ipro", "ipao"),
                   predictor="study"):
    """scenarios_<predictor>.csv, dvh_<predictor>.h5 (rows aligned), layers_<predictor>.csv."""
    rng = np.random.default_rng(seed)
    grid = np.linspace(0.0, 3.0, 601)
    rows, dvhs = [], []
    for method in methods:
        spread = SPREAD["oracle" if predictor == "oracle" else method]
        for s in range(-1, n):
            shift = 0.0 if s < 0 else rng.normal(0.0, spread)
            r = {"phantom": phantom, "scenario": s, "method": method,
                 "predictor": predictor if method == "ipao" else ""}
            for m in metric_columns():
                base = {"ctv_d98": 1.94, "ctv_d2": 2.08, "ctv_mean": 2.01}.get(m, 0.4 + 0.3 * rng.random())
                r[m] = base + (shift if m.startswith("ctv") else 0.3 * shift)
            r["delivery_time_s"] = 60.0 + rng.normal()
            r["objective"] = 1.0
            rows.append(r)
            dvhs.append(_dvh(grid, 2.01 + shift, 0.015 + abs(shift) / 3))
    df = pd.DataFrame(rows)
    d = root / phantom
    d.mkdir(parents=True, exist_ok=True)
    df.to_csv(d / f"scenarios_{predictor}.csv", index=False)
    with h5py.File(d / f"dvh_{predictor}.h5", "w") as h5:
        h5.attrs["phantom"] = phantom
        h5.attrs["predictor"] = predictor
        h5.create_dataset("dose_grid_gy", data=grid)
        h5.create_dataset("scenario", data=df["scenario"].to_numpy())
        h5.create_dataset("method", data=df["method"].to_numpy().astype("S8"))
        h5.create_dataset("ctv_dvh", data=np.asarray(dvhs, dtype=np.float32))
    if "ipao" in methods:
        lay = pd.DataFrame([{"scenario": s, "layer": k, "objective": 1.0, "iterations": 20,
                             "predicted_correct": rng.uniform(0.6, 1.0)}
                            for s in range(-1, n) for k in range(1, 6)])
        lay.to_csv(d / f"layers_{predictor}.csv", index=False)
    return df


def make_results(root, phantoms=("P101", "P111"), n=30):
    for i, ph in enumerate(phantoms):
        _write_phantom(root, ph, n=n, seed=i)
        _write_phantom(root, ph, n=n, seed=10 + i, predictor="oracle")
    return load_results(root)


def test_figures_3_to_5(tmp_path):
    res = tmp_path / "results"
    df = make_results(res)
    empty = tmp_path / "spots"
    empty.mkdir()
    files = all_figures(res, df, 2.0, empty)
    assert set(files) == {"dvh_bands", "ctv_boxplots", "oar_boxplots"}
    for name, path in files.items():
        assert path.parent == res / "figures"
        assert path.name == f"{name}.png"
        w, h = _png_size(path)
        assert 1000 <= w <= 1600, (name, w)  # ~7 inch at 150-200 dpi
        assert 400 <= h <= 2400, (name, h)
    assert _png_size(files["oar_boxplots"])[1] > _png_size(files["ctv_boxplots"])[1]


def test_dvh_results_labels_and_rows(tmp_path):
    make_results(tmp_path, phantoms=("P101",), n=8)
    r = read_dvh_results(tmp_path / "P101")
    assert set(r) == {"4dro", "ipo", "ipro", "ipao", "ipao-oracle"}
    for v in r.values():
        assert v["sampled"].shape == (8, 601)
        assert v["nominal"] is not None and v["nominal"][0] == pytest.approx(1.0, abs=1e-6)
    # standalone use, and nothing to draw without DVH files
    assert plot_dvh_bands(tmp_path, tmp_path / "x.png").exists()
    bare = tmp_path / "bare"
    (bare / "P101").mkdir(parents=True)
    assert plot_dvh_bands(bare, tmp_path / "y.png") is None


def _spot_file(tmp_path):
    data = make_spot_data(n_spots_per_layer=18, n_layers=8, n_fields=2, seed=1)
    data.name = "P101"
    path = tmp_path / "spots" / "P101.h5"
    path.parent.mkdir(parents=True, exist_ok=True)
    write_spot_data(path, data)
    w = np.random.default_rng(0).uniform(0.02, 4.0, data.n_spots)
    write_plan(path, Plan("4dro", w))
    return data, w, path


def _write_cycles(folder, data, n=3, seed=7):
    from ipao.core.config import load_experiment_config
    from ipao.model.motion import CycleSampler

    cfg = load_experiment_config()
    sampler = CycleSampler(data.mean_period_s, data.sd_period_s, cfg.breathing, seed, data.name)
    scen = sampler.scenarios(range(n), np.full(data.spots.n_fields, 60000.0))
    folder.mkdir(parents=True, exist_ok=True)
    pd.concat([pd.DataFrame({"scenario": s.index, **s.cycle_table()}) for s in scen]).to_csv(
        folder / "cycles.csv", index=False)
    return scen


@pytest.mark.parametrize("with_cycles", [False, True])
def test_figures_1_and_2_with_spot_file(tmp_path, with_cycles):
    res = tmp_path / "results"
    df = make_results(res, phantoms=("P101",), n=6)
    data, _, _ = _spot_file(tmp_path)
    if with_cycles:
        _write_cycles(res / "P101", data)
    files = all_figures(res, df, 2.0, tmp_path / "spots")
    assert {"breathing_P101", "prediction_P101"} <= set(files)
    for key in ("breathing_P101", "prediction_P101"):
        w, h = _png_size(files[key])
        assert 1000 <= w <= 1600 and 500 <= h <= 2000, (key, w, h)


def test_prediction_cases_use_cycles_csv_and_plan_times(tmp_path):
    from ipao.core.config import load_experiment_config
    from ipao.model.prediction import Predictor
    from ipao.report.figures import _scenarios_from_cycles

    data, w, _ = _spot_file(tmp_path)
    cfg = load_experiment_config()
    scen = _write_cycles(tmp_path / "P101", data)
    back = _scenarios_from_cycles(tmp_path / "P101" / "cycles.csv", 2, 10)
    assert [b.index for b in back] == [0, 1, 2]
    for a, b in zip(scen, back, strict=True):
        np.testing.assert_allclose(a.fields[1].period_ms, b.fields[1].period_ms)
    cases = prediction_cases(data, w, back, cfg, Predictor("study", data.mean_period_s))
    # re-optimization points within a field only: 7 per field, 2 fields, 3 scenarios
    assert len(cases) == 3 * 2 * 7
    assert (cases["n_spots"] == 18).all()
    assert ((cases["n_correct"] >= 0) & (cases["n_correct"] <= 18)).all()
    # the oracle predictor is right everywhere (same times as the truth)
    oracle = prediction_cases(data, w, back, cfg, Predictor("oracle", data.mean_period_s))
    assert (oracle["n_correct"] == oracle["n_spots"]).all()


def test_missing_plan_skips_figures_1_and_2(tmp_path):
    res = tmp_path / "results"
    df = make_results(res, phantoms=("P101",), n=4)
    data = make_spot_data(n_layers=2)
    data.name = "P101"
    (tmp_path / "spots").mkdir()
    write_spot_data(tmp_path / "spots" / "P101.h5", data)  # no plan stored
    files = all_figures(res, df, 2.0, tmp_path / "spots")
    assert not any(k.startswith(("breathing", "prediction")) for k in files)
