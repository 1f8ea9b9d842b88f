"""make reproduce-quick end to end (tiny phantom), and stage skipping on a second run."""

import subprocess
import sys

import pandas as pd
import pytest


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    """One `make reproduce-quick` (two workers), shared by the tests below: (results, the
    command, its completed process). About 50 s, so its users are ``slow`` (make test-all); the
    stages' pieces have fast tests of their own (test_evaluate, test_optimize, test_report)."""
    root = tmp_path_factory.mktemp("quick")
    data, res = root / "data", root / "results"
    data.mkdir()
    cmd = [sys.executable, "-m", "ipao.reproduce", "--quick", "--workers", "2",
           "--data", str(data), "--results", str(res),
           "--predictor-ablations", "oracle,adaptive-period", "--ablations", "oracle"]
    return res, cmd, subprocess.run(cmd, capture_output=True, text=True, timeout=900)


@pytest.mark.slow
def test_reproduce_quick(quick_run):
    res, cmd, r = quick_run
    assert r.returncode == 0, r.stderr[-2000:]
    for f in ("metrics.csv", "summary.csv", "delivery_time.csv", "ipao_layers.csv",
              "figures/dvh_bands.png", "figures/ctv_boxplots.png", "figures/oar_boxplots.png",
              "figures/breathing_tiny.png", "figures/prediction_tiny.png", "tiny/phantom.png",
              "tiny/scenarios_study.csv", "ablations/tiny/scenarios_oracle.csv",
              "ablations/tiny/scenarios_adaptive-period.csv", "ablations.csv",
              "figures/ablations.png", "run_info.json"):
        assert (res / f).exists(), f
    # a predictor ablation named again in --ablations runs once; the study's record holds the
    # study's stages only (its time is the study's), the ablation record the predictor ones
    assert r.stdout.count("ablation tiny (oracle):") == 1
    import json
    stages = [s["stage"] for s in json.loads((res / "run_info.json").read_text())["stages"]]
    assert stages == ["generate tiny", "optimize tiny", "evaluate tiny (study)", "report"]
    runs = json.loads((res / "ablations" / "run_info.json").read_text())["runs"]
    assert "ablation tiny (adaptive-period)" in [s["stage"] for s in runs[-1]["stages"]]
    summary = pd.read_csv(res / "summary.csv")
    assert set(summary.method) == {"4dro", "ipo", "ipro", "ipao"}
    abl = pd.read_csv(res / "ablations.csv")
    assert list(abl.variant) == ["study", "oracle", "adaptive-period"]  # data/ablations.toml order
    assert "stage timings" in r.stdout
    before = (res / "metrics.csv").read_bytes()
    r2 = subprocess.run(cmd, capture_output=True, text=True, timeout=900)
    assert r2.returncode == 0, r2.stderr[-2000:]
    assert r2.stdout.count("up to date, skipped") == 6
    assert (res / "metrics.csv").read_bytes() == before
    # nothing ran: the record of the run that did is kept
    assert "run record unchanged" in r2.stdout
    assert json.loads((res / "run_info.json").read_text())["stages"][0]["status"] == "ran"


@pytest.mark.slow
def test_reproduce_killed_mid_stage_resumes_to_the_same_files(tmp_path, quick_run):
    """SIGKILL during the evaluate stage, then the same command: the same tables as the
    uninterrupted run of ``quick_run`` (stage-level resume; evaluate resumes its checkpointed
    chunks; one worker here, two there; without the predictor ablations, which the compared
    tables do not depend on)."""
    import os
    import signal
    import time

    def cmd(root):
        return [sys.executable, "-m", "ipao.reproduce", "--quick", "--workers", "1",
                "--data", str(root / "data"), "--results", str(root / "results"),
                "--predictor-ablations", ""]

    import shutil

    from ipao.core.provenance import source_fingerprint
    from ipao.reproduce import plan_stages, write_stamp

    a_results, _, ra = quick_run
    assert ra.returncode == 0, ra.stderr[-2000:]
    b = tmp_path / "b"
    (b / "data").mkdir(parents=True)
    # the spot file and plans of quick_run, recorded as done (what a first run of generate and
    # optimize would leave): the run under test starts at the evaluate stage it is killed in
    shutil.copyfile(a_results.parent / "data" / "tiny.h5", b / "data" / "tiny.h5")
    shutil.copytree(a_results.parent / "data" / "tiny.plans", b / "data" / "tiny.plans")
    stamps = b / "results" / ".stamps"
    stamps.mkdir(parents=True)
    for st in plan_stages(["tiny"], True, 1, (b / "data").resolve(), (b / "results").resolve()):
        if st.name in ("generate tiny", "optimize tiny"):
            write_stamp(stamps, st, source_fingerprint())
    proc = subprocess.Popen(cmd(b), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)
    parts = b / "results" / "tiny" / "parts-study"
    deadline = time.time() + 300
    while time.time() < deadline and len(list(parts.glob("chunk_*.npz"))) < 1:
        time.sleep(0.05)
    os.killpg(proc.pid, signal.SIGKILL)  # the driver and its ipao sub-process
    proc.wait()
    assert not (b / "results" / "metrics.csv").exists()
    r = subprocess.run(cmd(b), capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "generate tiny: up to date, skipped" in r.stdout
    assert "optimize tiny: up to date, skipped" in r.stdout
    for f in ("metrics.csv", "summary.csv", "tiny/scenarios_study.csv", "tiny/layers_study.csv"):
        assert (a_results / f).read_bytes() == (b / "results" / f).read_bytes(), f


def test_progress_relay_prints_lines_not_carriage_returns(capsys):
    """Output that is not a terminal gets periodic ``done/total`` lines (no carriage-return
    flood) from the stage's tqdm status, and the stage's other stderr lines unchanged."""
    import sys

    from ipao.reproduce import run_stage
    child = ("import sys, time\n"
             "for i in range(13):\n"
             "    sys.stderr.write(f'\\rP1 ipao:  {i}/12 [00:01<00:02, 2scen/s]')\n"
             "    sys.stderr.flush()\n"
             "    time.sleep(0.1)\n"
             "sys.stderr.write('\\nsomething the user must see\\n')\n")
    rc = run_stage([sys.executable, "-c", child], "[stage 3/7] evaluate P1 (study)", None, 100.0,
                   tty=False, every_s=0.25)
    out, err = capsys.readouterr()
    assert rc == 0
    assert "\r" not in out
    lines = [ln for ln in out.splitlines() if "scenarios" in ln]
    assert lines and all(ln.strip().startswith("[stage 3/7] evaluate P1 (study)") for ln in lines)
    assert any("/12 scenarios" in ln and "ETA" in ln for ln in lines)
    assert "something the user must see" in err


def test_set_toml_value_changes_one_value_and_keeps_the_rest():
    import pytest

    from ipao.reproduce import set_toml_value
    text = ('objective_normalization = "mean"   # or sum\n[filtering]\nenabled = true  # on\n'
            'threshold_mu = 0.02\n[other]\nenabled = false\n')
    out = set_toml_value(text, "filtering", "enabled", "false")
    assert out == text.replace("enabled = true  # on", "enabled = false  # on")
    out = set_toml_value(text, None, "objective_normalization", '"sum"')
    assert out.splitlines()[0] == 'objective_normalization = "sum"   # or sum'
    with pytest.raises(ValueError):
        set_toml_value(text, "filtering", "checkpoints", "[10]")


@pytest.mark.slow
def test_data_ablations_run_ipro_and_ipao_on_their_own_spot_data(quick_run):
    """--data-ablations: the configuration variant shares the spot file (hard link) with a
    changed setting and its own plans; the motion variant is a regenerated phantom; both give
    rows of the ablation table with IPRO of their own data as the reference. Added to the
    finished study of ``quick_run`` (its stages up to date, skipped; the tests above have
    compared its files): the report runs again after them."""
    import json
    import os

    from ipao.core.config import load_experiment_config
    from ipao.core.store import read_plan
    res, quick_cmd, rq = quick_run
    assert rq.returncode == 0, rq.stderr[-2000:]
    data = res.parent / "data"
    runs_before = len(json.loads((res / "ablations" / "run_info.json").read_text())["runs"])
    cmd = [sys.executable, "-m", "ipao.reproduce", "--quick", "--workers", "2",
           "--data", str(data), "--results", str(res),
           "--predictor-ablations", "", "--data-ablations", "filtering-off,motion-1.5"]
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr[-2000:]
    for st in ("generate tiny", "optimize tiny", "evaluate tiny (study)"):
        assert f"{st}: up to date, skipped" in r.stdout, st
    assert "report: up to date" not in r.stdout
    assert os.path.samefile(data / "tiny.h5", data / "tiny-filtering-off.h5")
    cfg = load_experiment_config(res / "ablations" / "configs" / "filtering-off.toml")
    assert cfg.filtering.enabled is False
    on = read_plan(data / "tiny.h5", "4dro")
    off = read_plan(data / "tiny-filtering-off.h5", "4dro")
    assert on.spots is not None and off.spots is None
    abl = pd.read_csv(res / "ablations.csv")
    rows = abl.set_index("phantom")
    for folder in ("tiny-filtering-off", "tiny-m1.5"):
        assert (res / "ablations" / folder / "scenarios_study.csv").exists()
        assert folder in rows.index and np_isfinite(rows.loc[folder, "d98_iqr_rel_ipro"])
    bad = subprocess.run(cmd[:-1] + ["motion-9"], capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "unknown data ablation" in bad.stderr
    # --ablations-only: the IPAO variants on the existing study, whose stages are not planned
    only = [sys.executable, "-m", "ipao.reproduce", "--quick", "--workers", "1", "--data",
            str(data), "--results", str(res), "--ablations-only", "--ablations", "trust-region"]
    r = subprocess.run(only, capture_output=True, text=True, timeout=900)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "generate tiny:" not in r.stdout and "evaluate tiny (study)" not in r.stdout
    assert (res / "ablations" / "tiny" / "scenarios_trust-region.csv").exists()
    assert "trust-region" in set(pd.read_csv(res / "ablations.csv").variant)
    assert "(oracle)" not in r.stdout and "(adaptive-period)" not in r.stdout  # none asked for
    runs = json.loads((res / "ablations" / "run_info.json").read_text())["runs"]
    # both runs recorded, after those before
    assert len(runs) == runs_before + 2 and "--ablations-only" in runs[-1]["command"]
    assert "--data-ablations" in runs[-2]["command"]
    r = subprocess.run(only[:-3] + ["--ablations-only"], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "needs --ablations" in r.stderr


def test_a_stage_after_one_that_ran_runs_again(tmp_path):
    """The report's inputs are folders (no fingerprint): it runs again whenever a stage before
    it ran in the same run, e.g. an ablation added to a finished study; not when nothing ran."""
    from ipao.reproduce import Stage, run_stages
    inp = tmp_path / "in.txt"
    inp.write_text("1")
    log = []
    stages = [Stage("work", "x", ["work"], [inp], [], action=lambda: log.append("work")),
              Stage("report", "x", ["report"], [tmp_path], [], action=lambda: log.append("report"),
                    after_any=True)]
    stamps = tmp_path / "stamps"
    stamps.mkdir()
    for _ in range(2):
        rc, _t = run_stages(stages, stamps, "src")
        assert rc == 0
    assert log == ["work", "report"]  # the second run: both up to date
    inp.write_text("2")
    run_stages(stages, stamps, "src")
    assert log == ["work", "report", "work", "report"]


def np_isfinite(v) -> bool:
    import numpy as np
    return bool(np.all(np.isfinite(np.asarray(v, dtype=float))))


def test_expected_time_ignores_stages_recorded_without_a_time(tmp_path):
    import json

    from ipao.reproduce import Stage, expected_seconds
    (tmp_path / "run_info.json").write_text(json.dumps({"speed_probe_gbs": 10.0, "stages": [
        {"stage": "a", "status": "ran", "seconds": 100.0},
        {"stage": "b", "status": "ran", "seconds": None},
        {"stage": "c", "status": "ran with one worker by hand", "seconds": 5.0}]}))
    got = expected_seconds(tmp_path, [Stage(n, "x", []) for n in "abc"], 10.0)
    assert got == {"a": 100.0}


def test_expected_time_takes_each_stage_from_the_last_run_that_ran_it(tmp_path):
    """Ablation stages are estimated from the ablation record (its later runs first), study
    stages from the study's record; each run's times are scaled by its own speed probe."""
    import json

    from ipao.reproduce import Stage, expected_seconds
    (tmp_path / "ablations").mkdir()
    (tmp_path / "run_info.json").write_text(json.dumps({"speed_probe_gbs": 10.0, "stages": [
        {"stage": "evaluate P1 (study)", "status": "ran", "seconds": 300.0},
        {"stage": "ablation P1 (oracle)", "status": "ran", "seconds": 90.0}]}))
    (tmp_path / "ablations" / "run_info.json").write_text(json.dumps({"runs": [
        {"speed_probe_gbs": 5.0, "stages": [
            {"stage": "ablation P1 (oracle)", "status": "ran", "seconds": 40.0},
            {"stage": "ablation P1 (trust-region)", "status": "ran", "seconds": 60.0}]},
        {"speed_probe_gbs": 20.0, "stages": [
            {"stage": "ablation P1 (trust-region)", "status": "ran", "seconds": 30.0}]}]}))
    names = ["evaluate P1 (study)", "ablation P1 (oracle)", "ablation P1 (trust-region)", "new"]
    got = expected_seconds(tmp_path, [Stage(n, "x", []) for n in names], 10.0)
    assert got == {"evaluate P1 (study)": 300.0, "ablation P1 (oracle)": 90.0,
                   "ablation P1 (trust-region)": 60.0}


def test_predictor_ablations_run_on_all_scenarios_when_asked_and_not_by_default():
    from pathlib import Path

    from ipao.reproduce import PREDICTOR_ABLATIONS, plan_stages
    st = plan_stages(["P101"], False, 2, Path("d"), Path("r"), ["oracle", "trust-region"], 200,
                     predictor_ablations=PREDICTOR_ABLATIONS)
    by = {s.name: s.argv for s in st}
    for name in PREDICTOR_ABLATIONS:
        argv = by[f"ablation P101 ({name})"]
        assert "--scenarios" not in argv  # the configured 500, as the study's own evaluate
    assert by["ablation P101 (trust-region)"][by["ablation P101 (trust-region)"].index("--scenarios") + 1] == "200"
    assert [s.name for s in st].count("ablation P101 (oracle)") == 1
    # the default (make reproduce): the study, no ablation at all
    none = plan_stages(["P101"], False, 2, Path("d"), Path("r"))
    assert [s.name for s in none] == ["generate P101", "optimize P101", "evaluate P101 (study)",
                                      "report"]
    only = plan_stages(["P101"], False, 2, Path("d"), Path("r"), ["oracle"], 200, study=False)
    assert [s.name for s in only] == ["ablation P101 (oracle)", "report"]
    assert "200" in only[0].argv
    # on an existing study (--ablations-only) a predictor ablation runs on all its scenarios
    only = plan_stages(["P101"], False, 2, Path("d"), Path("r"), study=False,
                       predictor_ablations=("oracle",))
    assert [s.name for s in only] == ["ablation P101 (oracle)", "report"]
    assert "--scenarios" not in only[0].argv


def test_ablations_all_means_every_variant_this_run_does_not_run_already():
    """``--ablations all`` with no predictor ablations includes the predictor variants (before,
    a fixed list left them out, so ``--predictor-ablations "" --ablations all`` ran the oracle
    nowhere); with predictor ablations, those run once, on all scenarios."""
    from ipao.core.config import load_ablations
    from ipao.reproduce import resolve_ablations
    known = list(load_ablations())
    assert {"oracle", "adaptive-period", "trust-region"} <= set(known)
    # the named methods ipao-field and ipao-model-range (variants "field", "model-range") are
    # not ablations: "all" leaves them out
    assert {"field", "model-range"} <= set(known)
    assert resolve_ablations("all", known) == [n for n in known if n not in ("field", "model-range")]
    some = resolve_ablations("all", known, ("oracle",))
    assert "oracle" not in some and "adaptive-period" in some and len(some) == len(known) - 3
    assert resolve_ablations("oracle, trust-region", known, ("oracle",)) == ["oracle",
                                                                           "trust-region"]


def test_the_stages_see_the_sidecar_plans():
    """optimize writes the plan files, not the spot file: they are its outputs (a deleted plan
    re-runs it) and inputs of every stage that evaluates plans, make beyond's too (a new plan
    re-runs those). Before, the spot file stood for both, and no longer changes."""
    from pathlib import Path

    from ipao.core.store import plan_file
    from ipao.reproduce import plan_stages
    d = Path("d")
    st = {s.name: s for s in plan_stages(["P101"], False, 2, d, Path("r"),
                                         ["start-4dro-converged", "oracle"], 200,
                                         ["filtering-off"])}
    plans = [plan_file(d / "P101.h5", m) for m in ("4dro", "ipo", "ipro")]
    assert st["optimize P101"].outputs == plans
    for name in ("evaluate P101 (study)", "ablation P101 (oracle)"):
        assert set(plans) <= set(st[name].inputs), name
    conv = plan_file(d / "P101.h5", "4dro-converge")
    assert st["optimize P101 (4dro converged)"].outputs == [conv]
    assert conv in st["ablation P101 (start-4dro-converged)"].inputs
    var = [plan_file(d / "P101-filtering-off.h5", m) for m in ("4dro", "ipo", "ipro")]
    assert st["optimize P101-filtering-off"].outputs == var
    assert set(var) <= set(st["ablation P101-filtering-off"].inputs)
    from ipao.beyond import plan_beyond_stages
    for s in plan_beyond_stages(["P101"], 20, 1, d, Path("r")):
        assert set(plans) <= set(s.inputs), s.name


def test_make_reproduce_runs_no_predictor_ablation_and_make_ablations_both():
    import shutil
    from pathlib import Path

    if shutil.which("make") is None:
        pytest.skip("no make")
    repo = Path(__file__).resolve().parents[1]

    def dry(*args):
        r = subprocess.run(["make", "-n", "-s", "-C", str(repo), *args], capture_output=True,
                           text=True, timeout=60)
        assert r.returncode == 0, r.stderr
        return r.stdout

    assert '--predictor-ablations ""' in dry("reproduce")
    assert '--predictor-ablations "oracle,adaptive-period"' in dry("ablations")
    assert '--predictor-ablations ""' in dry("ablations", "PREDICTOR_ABLATIONS=")
    assert '--predictor-ablations "oracle"' in dry("reproduce", "PREDICTOR_ABLATIONS=oracle")


@pytest.mark.slow
def test_a_named_ipao_method_is_its_variant_and_runs_alone(quick_run, tmp_path):
    """``-m ipao-NAME`` runs IPAO as the ablation variant NAME: the same rows, on the same
    scenarios, as that variant's run inside make reproduce-quick; mixed with other methods it
    is a one-line error."""
    res, cmd, r = quick_run
    assert r.returncode == 0, r.stderr[-2000:]
    spot = cmd[cmd.index("--data") + 1] + "/tiny.h5"
    out = tmp_path / "named"
    ipao = [sys.executable, "-m", "ipao.cli.main", "evaluate", spot]
    r1 = subprocess.run(ipao + ["-m", "ipao-oracle", "-n", "3", "-j", "1", "-q", "-o", str(out)],
                        capture_output=True, text=True, timeout=300)
    assert r1.returncode == 0, r1.stderr[-2000:]
    got = pd.read_csv(out / "scenarios_oracle.csv", comment="#")
    ref = pd.read_csv(res / "ablations" / "tiny" / "scenarios_oracle.csv", comment="#")
    ref = ref[ref.scenario < 3].reset_index(drop=True)
    assert len(got) == 4 and set(got.method) == {"ipao"} and set(got.predictor) == {"oracle"}
    pd.testing.assert_frame_equal(got.reset_index(drop=True), ref, check_exact=False, rtol=1e-9)
    r2 = subprocess.run(ipao + ["-m", "ipro,ipao-oracle", "-n", "1", "-o", str(tmp_path / "x")],
                        capture_output=True, text=True, timeout=120)
    assert r2.returncode != 0 and "runs alone" in r2.stderr and "Traceback" not in r2.stderr
    assert not (tmp_path / "x").exists()
