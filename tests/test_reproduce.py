"""make reproduce-quick end to end (tiny phantom), and stage skipping on a second run."""

import subprocess
import sys

import pandas as pd


def test_reproduce_quick(tmp_path):
    data, res = tmp_path / "data", tmp_path / "results"
    data.mkdir()
    cmd = [sys.executable, "-m", "ipao.reproduce", "--quick", "--workers", "2",
           "--data", str(data), "--results", str(res)]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr[-2000:]
    for f in ("metrics.csv", "summary.csv", "delivery_time.csv", "ipao_layers.csv",
              "figures/dvh_bands.png", "figures/ctv_boxplots.png", "figures/oar_boxplots.png",
              "figures/breathing_tiny.png", "figures/prediction_tiny.png", "tiny/phantom.png",
              "tiny/scenarios_study.csv", "tiny/scenarios_oracle.csv",
              "tiny/scenarios_adaptive-period.csv"):
        assert (res / f).exists(), f
    summary = pd.read_csv(res / "summary.csv")
    assert set(summary.method) == {"4dro", "ipo", "ipro", "ipao", "ipao-oracle", "ipao-adaptive-period"}
    assert "stage timings" in r.stdout
    before = (res / "metrics.csv").read_bytes()
    r2 = subprocess.run(cmd, capture_output=True, text=True, timeout=900)
    assert r2.returncode == 0, r2.stderr[-2000:]
    assert r2.stdout.count("up to date, skipped") == 6
    assert (res / "metrics.csv").read_bytes() == before
