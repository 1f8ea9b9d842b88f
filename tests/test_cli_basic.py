"""The command line: help lists the stages; scenarios writes CSV; bad options exit 2 in one line."""

import subprocess
import sys

import pandas as pd

IPAO = [sys.executable, "-m", "ipao.cli.main"]


def run(*args):
    return subprocess.run(IPAO + list(args), capture_output=True, text=True, timeout=120)


def test_help_lists_commands():
    r = run("--help")
    assert r.returncode == 0
    assert "scenarios" in r.stdout


def test_scenarios_csv_and_determinism(tmp_path):
    out1, out2 = tmp_path / "a.csv", tmp_path / "b.csv"
    r = run("scenarios", "--phantom", "P101", "-n", "20", "--seed", "7", "--out", str(out1))
    assert r.returncode == 0, r.stderr
    assert "period: mean" in r.stdout
    run("scenarios", "--phantom", "P101", "-n", "20", "--seed", "7", "--out", str(out2))
    assert out1.read_bytes() == out2.read_bytes()
    df = pd.read_csv(out1, comment="#")
    assert list(df.columns) == ["scenario", "field", "cycle", "A", "n", "tau_s", "start_s"]
    assert df.scenario.nunique() == 20
    assert df.tau_s.between(3.70 - 0.84, 3.70 + 0.84).all()


def test_scenarios_bad_options(tmp_path):
    for args, needle in [
        (["--phantom", "P999", "--out", str(tmp_path / "x.csv")], "unknown phantom 'P999'"),
        (["--phantom", "P101", "-n", "0", "--out", str(tmp_path / "x.csv")], "--scenarios must be >= 1"),
        (["--phantom", "P101", "--seed", "-1", "--out", str(tmp_path / "x.csv")], "--seed must be >= 0"),
    ]:
        r = run("scenarios", *args)
        assert r.returncode == 2
        assert needle in r.stderr and "Traceback" not in r.stderr
        assert len(r.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "x.csv").exists()
