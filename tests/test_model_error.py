"""IPAO and the fixed plans under a wrong dose model (issue 36 items 2-4)."""

import shutil

import numpy as np
import pytest
import scipy.sparse as sp

from ipao.core.config import load_experiment_config
from ipao.dose.products import PhaseStack, expected_stack, layer_matrix
from ipao.dose.scenario_stack import ScenarioStack
from ipao.model.delivery import scenario_cover_ms
from ipao.model.motion import CycleSampler
from ipao.model.prediction import Predictor
from ipao.optimize.ipao import experiment_ipao_settings, run_ipao
from ipao.optimize.objectives import ObjectiveSet
from synthetic import make_spot_data

CFG = load_experiment_config()


def _setup(seed=3):
    data = make_spot_data(n_spots_per_layer=10, n_layers=5, n_fields=2, seed=seed)
    stack = PhaseStack(data.dose_influence)
    objset = ObjectiveSet.from_spot_data(CFG, data)
    w = np.full(data.n_spots, 0.6)
    cover = scenario_cover_ms(data.spots, [w], CFG.timing)
    scen = CycleSampler(data.mean_period_s, data.sd_period_s, CFG.breathing, 11, "x").scenario(4, cover)
    settings = experiment_ipao_settings(CFG, Predictor("study", data.mean_period_s))
    return data, stack, objset, w, scen, settings


def _perturbed(data, factor_seed):
    """Each phase's matrix with every entry scaled by its own factor in [0.8, 1.2]."""
    rng = np.random.default_rng(factor_seed)
    out = []
    for m in data.dose_influence:
        m = sp.csc_array(m, copy=True)
        m.data = (m.data * rng.uniform(0.8, 1.2, m.data.size)).astype(np.float32)
        out.append(m)
    return out


def test_zero_model_error_is_the_study_controller_bit_for_bit():
    data, stack, objset, w, scen, settings = _setup()
    ref = run_ipao(stack, data.spots, objset, w, scen, CFG.timing, settings)
    truth = PhaseStack([sp.csc_array(m, copy=True) for m in data.dose_influence])
    got = run_ipao(stack, data.spots, objset, w, scen, CFG.timing, settings, truth=truth)
    np.testing.assert_array_equal(got.weights, ref.weights)
    np.testing.assert_array_equal(got.dose, ref.dose)
    np.testing.assert_array_equal(got.phases, ref.phases)


def test_the_controller_plans_on_its_model_and_the_patient_gets_the_truth():
    """With a truth other than the model, the controller's decisions (weights, phases) are the
    ones it makes without it (it cannot see the error), and the dose returned is those weights
    in those phases through the truth."""
    data, stack, objset, w, scen, settings = _setup()
    truth = PhaseStack(_perturbed(data, 7))
    ref = run_ipao(stack, data.spots, objset, w, scen, CFG.timing, settings)
    got = run_ipao(stack, data.spots, objset, w, scen, CFG.timing, settings, truth=truth)
    np.testing.assert_array_equal(got.weights, ref.weights)
    np.testing.assert_array_equal(got.phases, ref.phases)
    expected = truth.dose(got.phases.astype(np.int64), got.weights)
    np.testing.assert_allclose(got.dose, expected, rtol=1e-10, atol=1e-14)
    assert np.abs(got.dose - ref.dose).max() > 1e-3 * ref.dose.max()


def test_scenario_rows_stacked_and_the_mean_objective():
    """A stack of 3 scenarios' rows gives each scenario's dose on its rows; the expectation
    objective on it is the mean of the objective over the scenarios, gradient and Hessian
    diagonal too."""
    data, stack, objset, w, scen, settings = _setup()
    stacks = [stack, PhaseStack(_perturbed(data, 1)), PhaseStack(_perturbed(data, 2))]
    big = ScenarioStack(stacks)
    assert (big.n_vox, big.n_spots, big.n_phases) == (3 * stack.n_vox, stack.n_spots, stack.n_phases)
    rng = np.random.default_rng(0)
    phases = rng.integers(0, 10, stack.n_spots)
    x = rng.uniform(0.1, 2.0, stack.n_spots)
    doses = [s.dose(phases, x) for s in stacks]
    np.testing.assert_allclose(big.dose(phases, x), np.concatenate(doses), rtol=1e-12, atol=1e-15)
    mean = objset.expectation(3)
    d = np.concatenate(doses)
    want = np.mean([objset.value(di) for di in doses])
    assert mean.value(d) == pytest.approx(want, rel=1e-12)
    g = np.zeros(d.size)
    for t in mean.terms:
        t.value_grad(d, g)
    parts = []
    for di in doses:
        gi = np.zeros(di.size)
        for t in objset.terms:
            t.value_grad(di, gi)
        parts.append(gi / 3.0)
    np.testing.assert_allclose(g, np.concatenate(parts), rtol=1e-12, atol=1e-18)
    assert objset.expectation(1) is objset


def _rows_end_to_end(mats_per_scenario):
    """The oracle: one PhaseStack of every phase's scenario matrices stacked by scipy (rows of
    scenario k at k * n_vox ..), the taller copy ipao built before ScenarioStack."""
    return PhaseStack([sp.csc_array(sp.vstack(list(ms), format="csc"))
                       for ms in zip(*mats_per_scenario, strict=True)])


def test_scenario_stack_is_the_taller_matrix_bit_for_bit():
    """Dose, layer matrices and the phase-averaged belief of a ScenarioStack equal
    those of the scenarios' rows copied into one taller CSC, to the last bit, and the controller
    run on either makes the same decisions and dose."""
    data, stack, objset, w, scen, settings = _setup()
    mats = [data.dose_influence, _perturbed(data, 1), _perturbed(data, 2)]
    stacks = [stack, PhaseStack(mats[1]), PhaseStack(mats[2])]
    mine, tall = ScenarioStack(stacks), _rows_end_to_end(mats)
    assert mine.n_vox == tall.n_vox and mine.nnz == tall.nnz
    rng = np.random.default_rng(5)
    spots = rng.choice(stack.n_spots, 17, replace=False)
    phases = rng.integers(0, 10, spots.size)
    x = rng.uniform(0.0, 2.0, spots.size)
    np.testing.assert_array_equal(mine.dose(phases, x, spots=spots), tall.dose(phases, x, spots=spots))
    for a, b in zip(mine.layer_matrix(spots, phases), layer_matrix(tall, spots, phases), strict=True):
        np.testing.assert_array_equal(a, b)
    occupancy = rng.dirichlet(np.ones(10))
    e_mine, e_tall = expected_stack(mine, occupancy), expected_stack(tall, occupancy)
    assert expected_stack(mine, occupancy) is e_mine
    np.testing.assert_array_equal(e_mine.dose(0, x, spots=spots), e_tall.dose(0, x, spots=spots))
    model = objset.expectation(3)
    a = run_ipao(mine, data.spots, model, w, scen, CFG.timing, settings, truth=stack)
    b = run_ipao(tall, data.spots, model, w, scen, CFG.timing, settings, truth=stack)
    np.testing.assert_array_equal(a.weights, b.weights)
    np.testing.assert_array_equal(a.dose, b.dose)
    with pytest.raises(ValueError, match="different shapes"):
        ScenarioStack([stack, stack.restricted(np.arange(3))])


def test_the_mean_over_identical_scenarios_is_the_single_scenario_controller():
    """Three copies of the model's rows with the mean objective: the same problem, so the same
    layer weights (to the solver's rounding)."""
    data, stack, objset, w, scen, settings = _setup()
    ref = run_ipao(stack, data.spots, objset, w, scen, CFG.timing, settings)
    big = ScenarioStack([stack, stack, stack])
    got = run_ipao(big, data.spots, objset.expectation(3), w, scen, CFG.timing, settings,
                   truth=stack)
    np.testing.assert_allclose(got.weights, ref.weights, rtol=1e-5, atol=1e-9 * ref.weights.max())
    np.testing.assert_allclose(got.dose, ref.dose, rtol=1e-5, atol=1e-9 * ref.dose.max())


# ---------------------------------------------------------------- evaluate and 4dro-robust on tiny
@pytest.fixture(scope="module")
def tiny_errors(tiny_planned, tmp_path_factory):
    """tiny with its plans and the perturbed dose of range+-3.5 % and z+3mm."""
    from ipao.dose.perturbed import generate_perturbed
    from ipao.dose.uncertainty import scenario_list

    folder = tmp_path_factory.mktemp("tiny_errors")
    shutil.copy(tiny_planned, folder / "tiny.h5")
    shutil.copytree(tiny_planned.with_name("tiny.plans"), folder / "tiny.plans")
    generate_perturbed(folder / "tiny.h5", scenario_list("range+3.5%,range-3.5%,z+3mm"),
                       progress=False)
    return folder / "tiny.h5"


def test_fixed_plans_are_delivered_on_the_perturbed_dose(tiny_errors, tmp_path):
    import pandas as pd

    from ipao.core.store import read_plan, read_spot_data, read_uncertainty_dose
    from ipao.evaluate.metrics import scenario_metrics
    from ipao.evaluate.replay import replay
    from ipao.evaluate.runner import evaluate_file, load_context

    out = tmp_path / "res"
    evaluate_file(tiny_errors, out, ("4dro", "ipao"), 3, progress=False)
    evaluate_file(tiny_errors, out, ("4dro", "ipao"), 3, progress=False, uncertainty="z+3mm")
    nom = pd.read_csv(out / "scenarios_study.csv", comment="#")
    err = pd.read_csv(out / "scenarios_study-z+3mm.csv", comment="#")
    assert list(nom["scenario"]) == list(err["scenario"])
    # the 4DRO rows are its replay through the perturbed matrices, on the same scenarios
    data = read_spot_data(tiny_errors)
    truth = PhaseStack(read_uncertainty_dose(tiny_errors, "z+3mm")[1])
    from ipao.core.config import default_experiment_path
    from ipao.evaluate.runner import RunSpec
    ctx = load_context(RunSpec(str(tiny_errors), str(default_experiment_path()), ("4dro",),
                               "study", 3, CFG.seeds.evaluation))
    plan = read_plan(tiny_errors, "4dro", data.n_spots)
    dl = replay(truth, data.spots, plan.weights, ctx.scenario(1), CFG.timing, plan.spots)
    met = scenario_metrics(dl.dose, data.rois, data.voxel_volume)
    row = err[(err["method"] == "4dro") & (err["scenario"] == 1)].iloc[0]
    assert row["ctv_d98"] == pytest.approx(met["ctv_d98"], rel=1e-9)
    assert not np.isclose(row["ctv_d98"], nom[(nom["method"] == "4dro") & (nom["scenario"] == 1)]
                          .iloc[0]["ctv_d98"], rtol=1e-4)


def test_bad_uncertainty_gets_one_line_errors(tiny_errors, tmp_path):
    from typer.testing import CliRunner

    from ipao.cli.main import app

    run = CliRunner().invoke
    for argv, text in (
            (["--uncertainty", "x+3cm"], "unknown uncertainty scenario 'x+3cm'"),
            (["--uncertainty", "y+3mm"], "ipao generate --uncertainty y+3mm --extend"),
            (["--uncertainty", "z+3mm", "--motion", "irregular"], "--motion study"),
            (["-m", "ipao-model-range", "--uncertainty", "range+50%"], "beyond 10 %")):
        r = run(app, ["evaluate", str(tiny_errors), "-n", "2", "-j", "1", "-q", "-o",
                      str(tmp_path / "r"), *argv])
        assert r.exit_code == 2, r.output
        assert text in r.output and len(r.output.strip().splitlines()) == 1, r.output
    r = run(app, ["optimize", str(tiny_errors), "--method", "4dro-robust", "--robust-errors",
                  "lung"])
    assert r.exit_code == 2 and "no perturbed dose" in r.output
    assert len(r.output.strip().splitlines()) == 1


def test_the_error_aware_controller_and_its_report(tiny_errors, tmp_path):
    import pandas as pd
    from typer.testing import CliRunner

    from ipao.cli.main import app

    out = tmp_path / "r"
    r = CliRunner().invoke(app, ["evaluate", str(tiny_errors), "-m", "ipao-model-range",
                                 "--uncertainty", "nominal,range+3.5%", "-n", "3", "-j", "1",
                                 "-q", "-o", str(out)])
    assert r.exit_code == 0, r.output
    t = pd.read_csv(out / "uncertainty_model-range.csv")
    assert list(t["uncertainty"]) == ["nominal", "range+3.5%", "worst"]
    assert set(t["method"]) == {"ipao-model-range"}
    assert (t["solve_ms_p99"] > 0).all() and (out / "uncertainty_model-range.png").stat().st_size > 0


def test_4dro_robust_is_more_robust_than_4dro_on_its_own_scenarios(tiny_errors):
    from ipao.core.store import read_plan, read_spot_data, read_uncertainty_dose
    from ipao.optimize.fourdro import fourdro_problem
    from ipao.optimize.run import optimize_fourdro_robust

    s = optimize_fourdro_robust(tiny_errors, "study", CFG, progress=False,
                                errors="range+3.5%,range-3.5%,z+3mm", phases=(0, 5))
    assert s["robust_scenarios"] == 10 + 3 * 2
    data = read_spot_data(tiny_errors)
    plan = read_plan(tiny_errors, "4dro-robust", data.n_spots)
    assert plan.attrs["robust_errors"] == "range+3.5%,range-3.5%,z+3mm"
    mats = list(data.dose_influence)
    for e in ("range+3.5%", "range-3.5%", "z+3mm"):
        mats += read_uncertainty_dose(tiny_errors, e, (0, 5))[1]
    stack = PhaseStack(mats)
    prob = fourdro_problem(stack, ObjectiveSet.from_spot_data(CFG, data), data.reference_phase)
    fd = read_plan(tiny_errors, "4dro", data.n_spots)
    assert prob.worst_case(plan.weights) < prob.worst_case(fd.weights)
    assert np.all(plan.weights[plan.spots] >= CFG.min_spot_weight_mu)


@pytest.mark.slow  # the whole driver: 4dro-robust and three families (about a minute on 2 cores)
def test_make_beyond_uncertainty_on_tiny(tiny_errors, tmp_path):
    """The uncertainty stages of make beyond: perturbed dose kept (already stored), 4dro-robust,
    the three families, one table over them with a nominal, every error and a worst row per
    method, on common breathing scenarios."""
    import pandas as pd

    from ipao.beyond import main
    from ipao.core.store import list_uncertainty

    data = tmp_path / "data"
    data.mkdir()
    shutil.copy(tiny_errors, data / "tiny.h5")
    for side in ("tiny.plans", "tiny.uncertainty"):
        shutil.copytree(tiny_errors.with_name(side), data / side)
    results = tmp_path / "results"
    errors = "range+3.5%,range-3.5%,z+3mm"
    assert main(["--phantoms", "tiny", "--workers", "1", "--data", str(data),
                 "--results", str(results), "--only-uncertainty", "--uncertainty", errors,
                 "--uncertainty-scenarios", "3", "--drop-perturbed"]) == 0
    # the perturbed dose was used, then dropped (--drop-perturbed), the source's kept
    assert list_uncertainty(data / "tiny.h5") == []
    assert len(list_uncertainty(tiny_errors)) == 3
    # the uncertainty-only driver records its stages (names, status, seconds)
    import json
    info = json.loads((results / "beyond" / "uncertainty_run_info.json").read_text())
    assert [s["stage"] for s in info["stages"]][:2] == ["perturbed dose tiny", "optimize tiny (4dro-robust)"]
    assert all(s["seconds"] >= 0 for s in info["stages"]) and "--drop-perturbed" in info["command"]
    t = pd.read_csv(results / "beyond" / "uncertainty.csv", comment="#")
    assert set(t["uncertainty"]) == {"nominal", "range+3.5%", "range-3.5%", "z+3mm", "worst"}
    assert set(t["method"]) == {"4dro", "ipo", "ipro", "ipao", "4dro-robust",
                                "ipao-from-4dro-robust", "ipao-model-range"}
    assert len(t) == 7 * 5 and set(t["scenarios"]) == {3}
    worst = t[t.uncertainty == "worst"].set_index("method")["d98_p5"]
    errs = t[~t.uncertainty.isin(["nominal", "worst"])].groupby("method")["d98_p5"].min()
    pd.testing.assert_series_equal(worst.sort_index(), errs.sort_index(), check_names=False)
    folder = results / "beyond" / "tiny" / "uncertainty"
    a = pd.read_csv(folder / "scenarios_study-z+3mm.csv", comment="#")
    b = pd.read_csv(folder / "scenarios_model-range-z+3mm.csv", comment="#")
    assert sorted(set(a.scenario)) == sorted(set(b.scenario)) == [-1, 0, 1, 2]
