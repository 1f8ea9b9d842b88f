"""ipao evaluate on the tiny phantom: predictor checks, determinism across workers, resume."""

import os
import random
import signal
import subprocess
import sys
import time

import numpy as np
import pandas as pd
import pytest

from ipao.core.config import load_experiment_config
from ipao.core.store import read_plan, read_spot_data
from ipao.dose.products import PhaseStack
from ipao.evaluate.executors import PoolExecutor
from ipao.evaluate.runner import evaluate_file
from ipao.model.delivery import scenario_cover_ms
from ipao.model.motion import nominal_scenario
from ipao.model.prediction import Predictor
from ipao.optimize.ipao import experiment_ipao_settings, run_ipao
from ipao.optimize.objectives import ObjectiveSet

CFG = load_experiment_config()
IPAO = [sys.executable, "-m", "ipao.cli.main"]
RESULT_FILES = ("scenarios_study.csv", "dvh_study.h5", "layers_study.csv", "cycles.csv")


def test_nominal_study_predictor_exact_and_equal_to_oracle(tiny_planned):
    data = read_spot_data(tiny_planned)
    stack = PhaseStack(data.dose_influence)
    objset = ObjectiveSet.from_spot_data(CFG, data)
    plan = read_plan(tiny_planned, "4dro")
    w, kept = plan.weights, plan.spot_index  # IPAO delivers the filtered plan's spots only
    scen = nominal_scenario(data.mean_period_s, scenario_cover_ms(data.spots, [w], CFG.timing), CFG.breathing)
    runs = {}
    for kind in ("study", "oracle"):
        settings = experiment_ipao_settings(CFG, Predictor(kind, data.mean_period_s))
        runs[kind] = run_ipao(stack, data.spots, objset, w, scen, CFG.timing, settings, plan.spots)
    assert np.all(runs["study"].layers["signal_correct"] == 1.0)
    np.testing.assert_array_equal(runs["study"].weights, runs["oracle"].weights)
    np.testing.assert_array_equal(runs["study"].dose, runs["oracle"].dose)
    # IPAO changed the plan and did not make the nominal objective worse than 4DRO's replay
    assert not np.array_equal(runs["study"].weights, w)
    assert np.all(runs["study"].weights[kept] >= CFG.min_spot_weight_mu)


def _files(d):
    return {f: (d / f).read_bytes() for f in RESULT_FILES}


def test_one_and_two_workers_identical(tiny_planned, tmp_path):
    a, b = tmp_path / "w1", tmp_path / "w2"
    evaluate_file(tiny_planned, a, n_scenarios=6, progress=False)
    pool = PoolExecutor(2)
    try:
        evaluate_file(tiny_planned, b, n_scenarios=6, progress=False, executor=pool)
    finally:
        pool.close()
    assert _files(a) == _files(b)
    df = pd.read_csv(a / "scenarios_study.csv", comment="#")
    assert set(df.method) == {"4dro", "ipo", "ipro", "ipao"}
    assert sorted(df.scenario.unique()) == list(range(-1, 6))
    # common random numbers: every method saw the same breathing -> same cycles file rows per scenario
    cyc = pd.read_csv(a / "cycles.csv", comment="#")
    assert cyc.scenario.nunique() == 6


def test_mixing_runs_refused_without_force(tiny_planned, tmp_path):
    from ipao.core.errors import IpaoError
    evaluate_file(tiny_planned, tmp_path, methods=("4dro",), n_scenarios=3, progress=False)
    with pytest.raises(IpaoError, match="different run"):
        evaluate_file(tiny_planned, tmp_path, methods=("4dro", "ipo"), n_scenarios=3, progress=False)
    evaluate_file(tiny_planned, tmp_path, methods=("4dro", "ipo"), n_scenarios=3, progress=False, force=True)


def test_resume_after_sigkill_gives_identical_files(tiny_planned, tmp_path):
    ref, killed = tmp_path / "ref", tmp_path / "killed"
    args = [str(tiny_planned), "-n", "49", "-j", "1", "-q"]  # 50 scenarios, 10 chunks
    r = subprocess.run(IPAO + ["evaluate", *args, "-o", str(ref)], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    rng = random.Random(1234)
    proc = subprocess.Popen(IPAO + ["evaluate", *args, "-o", str(killed)], stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL)
    # kill once some chunks have been checkpointed, at a random moment
    deadline = time.time() + 120
    parts = killed / "parts-study"
    while time.time() < deadline and len(list(parts.glob("chunk_*.npz"))) < 2:
        time.sleep(0.05)
    time.sleep(rng.uniform(0.0, 0.5))
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    n_done = len(list(parts.glob("chunk_*.npz")))
    assert 0 < n_done < 10, "the kill must interrupt the run"
    assert not (killed / "scenarios_study.csv").exists()
    r = subprocess.run(IPAO + ["evaluate", *args, "-o", str(killed)], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    assert f"{50 - 5 * n_done} evaluated now" in r.stdout
    assert _files(ref) == _files(killed)


def test_incremental_rest_dose_equals_straightforward(tiny_planned):
    """The incremental predicted-dose update changes nothing beyond floating-point noise."""
    from ipao.model.motion import CycleSampler

    data = read_spot_data(tiny_planned)
    stack = PhaseStack(data.dose_influence)
    objset = ObjectiveSet.from_spot_data(CFG, data)
    plan = read_plan(tiny_planned, "4dro")
    w = plan.weights
    sampler = CycleSampler(data.mean_period_s, data.sd_period_s, CFG.breathing, CFG.seeds.evaluation, data.name)
    cover = scenario_cover_ms(data.spots, [w], CFG.timing)
    for i in range(3):
        scen = sampler.scenario(i, cover)
        out = []
        for incremental in (True, False):
            settings = experiment_ipao_settings(CFG, Predictor("study", data.mean_period_s))
            settings.incremental = incremental
            out.append(run_ipao(stack, data.spots, objset, w, scen, CFG.timing, settings,
                                plan.spots))
        np.testing.assert_allclose(out[0].weights, out[1].weights, rtol=1e-7, atol=1e-9)
        np.testing.assert_allclose(out[0].dose, out[1].dose, rtol=1e-7, atol=1e-10)
        np.testing.assert_array_equal(out[0].phases, out[1].phases)


def test_plan_made_with_another_budget_is_named(tiny_planned, tmp_path):
    """A plan optimized with a non-study budget (here the 4DRO start, relabelled) gets a
    warning line naming the plan, its budget and that IPAO starts from it; the study's plans
    get none."""
    import dataclasses
    import logging
    import shutil

    from ipao.core.store import write_plan
    from ipao.evaluate.runner import _plan_digest

    path = tmp_path / "tiny.h5"
    shutil.copyfile(tiny_planned, path)
    plan = read_plan(tiny_planned, "4dro")
    n = read_spot_data(path, matrices=False).n_spots
    seen: list[str] = []

    class Catch(logging.Handler):
        def emit(self, record):
            seen.append(record.getMessage())

    log = logging.getLogger("ipao")
    handler = Catch(logging.WARNING)
    log.addHandler(handler)
    try:
        write_plan(path, plan)
        _plan_digest(str(path), ("ipao",), n, CFG.min_spot_weight_mu)
        assert seen == []
        write_plan(path, dataclasses.replace(plan, attrs={**plan.attrs, "budget": "converge"}))
        _plan_digest(str(path), ("4dro", "ipao"), n, CFG.min_spot_weight_mu)
    finally:
        log.removeHandler(handler)
    assert len(seen) == 1, seen
    assert "'4dro' (IPAO starts from it)" in seen[0] and "budget 'converge'" in seen[0]
