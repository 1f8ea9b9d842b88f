"""The P101 DICOM round trip against the issue's targets (issue 25): opt-in.

It exports P101, imports it back and runs the study (4DRO, IPO, IPRO, IPAO on the nominal and
20 scenarios) on both spot files: about 20 min on 2 shared cores, so `make test` skips it. Run it
with

    IPAO_ROUNDTRIP=1 .venv/bin/python -m pytest tests/test_dicom_roundtrip.py -s

(``IPAO_ROUNDTRIP_WORK=DIR`` keeps the work folder, e.g. ``data/dicom_roundtrip`` of
``make dicom-roundtrip``, whose finished stages are then reused). The quick tests below check
the comparison itself on made-up numbers and always run.
"""

import json
import os

import numpy as np
import pandas as pd
import pytest

from ipao.dicom.roundtrip import d98_summary, main, roundtrip_table


def _anatomy(imported_ctv=30.0, mean_mm=0.9, p95_mm=1.8):
    return {"volumes_phantom_cm3": {"CTV": 30.0, "heart": 300.0},
            "volumes_imported_cm3": {"CTV": imported_ctv, "heart": 303.0},
            "registration_error": {"mean_mm": mean_mm, "p95_mm": p95_mm}}


def _scenarios(path, d98_gy):
    rows = [{"phantom": "P", "scenario": s, "method": m, "ctv_d98": v}
            for m, values in d98_gy.items() for s, v in zip(range(-1, len(values) - 1), values,
                                                            strict=True)]
    with open(path, "w") as fh:
        fh.write("# header\n")
        pd.DataFrame(rows).to_csv(fh, index=False)


def test_d98_summary_separates_the_nominal_from_the_sampled_mean(tmp_path):
    _scenarios(tmp_path / "s.csv", {"ipo": [1.9, 1.8, 2.0, 1.7], "ipao": [2.0, 2.0, 1.9, 1.9]})
    d = d98_summary(tmp_path / "s.csv", prescription_gy=2.0)
    assert d["ipo"]["nominal"] == pytest.approx(95.0)
    assert d["ipo"]["mean"] == pytest.approx(100 * (1.8 + 2.0 + 1.7) / 3 / 2.0)
    assert d["ipo"]["n"] == 3 and set(d) == {"ipo", "ipao"}


def test_roundtrip_table_flags_each_missed_target():
    good = {"ipo": {"mean": 95.0, "nominal": 99.0}}
    table = roundtrip_table(_anatomy(), good, {"ipo": {"mean": 94.2, "nominal": 99.5}})
    assert table["met"].all()
    heart = table[(table.quantity == "roi_volume") & (table.item == "heart")].iloc[0]
    assert heart.difference == pytest.approx(1.0)  # per cent
    bad = roundtrip_table(_anatomy(imported_ctv=30.7, p95_mm=2.1), good,
                          {"ipo": {"mean": 93.9, "nominal": 99.0}})
    missed = set(zip(bad.quantity[~bad.met], bad.item[~bad.met], strict=True))
    assert missed == {("roi_volume", "CTV"), ("registration_error_itv", "p95"),
                      ("ctv_d98_mean", "ipo")}
    row = bad[bad.quantity == "ctv_d98_mean"].iloc[0]
    assert row.difference == pytest.approx(-1.1)
    assert np.isnan(bad[bad.quantity == "registration_error_itv"].phantom).all()


@pytest.mark.skipif(os.environ.get("IPAO_ROUNDTRIP") != "1",
                    reason="the P101 round trip takes ~20 min: set IPAO_ROUNDTRIP=1")
def test_p101_roundtrip_meets_the_issue_targets(tmp_path):
    work = os.environ.get("IPAO_ROUNDTRIP_WORK") or str(tmp_path / "work")
    rc = main(["--phantom", "P101", "--scenarios", "20", "--workers", "1", "--work", work,
               "--results", str(tmp_path)])
    assert rc == 0
    table = pd.read_csv(tmp_path / "dicom_roundtrip.csv", comment="#")
    assert len(table) == 8 + 2 + 8  # 8 ROIs, mean and p95, 4 methods x (mean, nominal)
    info = json.loads((tmp_path / "dicom_roundtrip.json").read_text())
    assert info["registration_error_itv"]["largest_true_mm"] > 5.0
    missed = table[~table.met.astype(bool)]
    assert missed.empty, "\n" + missed.to_string(index=False)
