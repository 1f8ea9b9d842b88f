"""Spot filtering in 4DRO and the plan's spot set in IPO, IPRO and IPAO (docs/method.md §6, §7.1.1).

The filtered plan must hold no spot below the minimum spot weight l and none that a filter pass
removed; IPAO must never deliver a removed spot; with ``[filtering] enabled = false`` the
grid-wide bound of every spot (the behaviour before spot filtering) must be reproduced bit for
bit; and IPAO started from an IPO optimum in the nominal scenario must stay there.
"""

import dataclasses
import shutil

import numpy as np
import pytest

from ipao.core.config import load_experiment_config
from ipao.core.store import read_plan, read_spot_data
from ipao.dose.products import PhaseStack
from ipao.model.delivery import scenario_cover_ms
from ipao.model.motion import CycleSampler, nominal_scenario
from ipao.model.prediction import Predictor
from ipao.optimize.common import Budget, nominal_timing, restrict_to_spots, uniform_start
from ipao.optimize.fourdro import FILTER_EPS, STUDY_STAGES, fourdro_problem
from ipao.optimize.ipao import IpaoSettings, run_ipao
from ipao.optimize.objectives import ObjectiveSet
from ipao.optimize.problem import FixedPhaseProblem, LogSumExp, RobustRows
from ipao.optimize.run import optimize_file
from ipao.optimize.solvers import lbfgsb
from ipao.optimize.time_structure import solve_fixed, time_structure_loop

CFG = load_experiment_config()
L = CFG.min_spot_weight_mu


@pytest.fixture(scope="module")
def tiny(tiny_planned):
    data = read_spot_data(tiny_planned)
    stack = PhaseStack(data.dose_influence)
    return tiny_planned, data, stack, ObjectiveSet.from_spot_data(CFG, data)


def test_filtered_plan_has_no_spot_below_l_and_none_the_filter_removed(tiny):
    path, data, stack, objset = tiny
    assert CFG.filtering.enabled
    plan = read_plan(path, "4dro")
    g = plan.spots
    assert g is not None and 0 < g.size < data.n_spots
    assert np.all(plan.weights[g] >= L)
    outside = np.setdiff1d(np.arange(data.n_spots), g)
    assert np.all(plan.weights[outside] == 0.0)
    assert plan.attrs["n_grid_spots"] == data.n_spots and plan.attrs["n_plan_spots"] == g.size
    # the first filter pass, recomputed from its definition: x >= 0 from the uniform start for
    # checkpoints[0] iterations; every spot below the threshold there must be out of the plan
    prob = fourdro_problem(stack, objset, data.reference_phase, robust_rows=RobustRows(stack, objset))
    x0 = uniform_start(stack, data, CFG)
    prob.aggregate = LogSumExp(FILTER_EPS * float(np.max(prob.robust_values(x0))))
    first = lbfgsb(prob.value_grad, x0, 0.0, max_iter=CFG.filtering.checkpoints[0],
                   upper=np.full(data.n_spots, np.inf)).x
    removed_first = np.flatnonzero(first < CFG.filtering.threshold_mu)
    assert removed_first.size > 0
    assert np.intersect1d(removed_first, g).size == 0
    assert int(plan.arrays["filter_removed"][0]) == removed_first.size
    assert int(plan.arrays["filter_removed"].sum()) == data.n_spots - g.size
    # IPO and IPRO work on the same spot set and respect the bound there
    for m in ("ipo", "ipro"):
        p = read_plan(path, m)
        np.testing.assert_array_equal(p.spots, g)
        assert np.all(p.weights[g] >= L) and np.all(p.weights[outside] == 0.0)


@pytest.mark.parametrize("scenario_index", [-1, 0, 1])
def test_ipao_never_reintroduces_a_removed_spot(tiny, scenario_index):
    path, data, stack, objset = tiny
    plan = read_plan(path, "4dro")
    g = plan.spots
    cover = scenario_cover_ms(data.spots, [(plan.weights, g)], CFG.timing)
    scen = (nominal_scenario(data.mean_period_s, cover, CFG.breathing) if scenario_index < 0 else
            CycleSampler(data.mean_period_s, data.sd_period_s, CFG.breathing, 5, data.name)
            .scenario(scenario_index, cover))
    settings = IpaoSettings(lower=L, predictor=Predictor("study", data.mean_period_s))
    dl = run_ipao(stack, data.spots, objset, plan.weights, scen, CFG.timing, settings, g)
    outside = np.setdiff1d(np.arange(data.n_spots), g)
    assert np.all(dl.weights[outside] == 0.0)
    assert np.all(dl.phases[outside] == -1) and np.all(np.isnan(dl.start_ms[outside]))
    assert np.all(dl.weights[g] >= L)
    assert not np.array_equal(dl.weights[g], plan.weights[g])  # it did re-optimize
    # the dose is that of the delivered spots only, in the phases they were delivered in
    direct = stack.dose(dl.phases[g].astype(np.int64), dl.weights[g], spots=g)
    np.testing.assert_allclose(dl.dose, direct, rtol=1e-12, atol=1e-15)
    # re-optimization points are the layers that still have spots (grid layer indices)
    layers_with_spots = np.unique(data.spots.layer[g])
    np.testing.assert_array_equal(dl.layers["layer"], layers_with_spots[1:])


def test_filtering_off_reproduces_the_grid_wide_bound_bit_for_bit(tiny, tmp_path):
    path, data, stack, objset = tiny
    cfg = dataclasses.replace(CFG, filtering=dataclasses.replace(CFG.filtering, enabled=False))
    copy = tmp_path / "tiny_off.h5"
    shutil.copy(path, copy)
    optimize_file(copy, "4dro,ipo", "study", cfg, progress=False)
    fd, ip = read_plan(copy, "4dro"), read_plan(copy, "ipo")
    assert fd.spots is None and ip.spots is None
    # the algorithm before spot filtering, composed from its parts: every grid spot x >= l
    # from the uniform start, one log-sum-exp stage of 40 iterations; IPO on the whole grid
    bud = Budget.from_config("study", cfg)
    prob = fourdro_problem(stack, objset, data.reference_phase, robust_rows=RobustRows(stack, objset))
    x = np.maximum(uniform_start(stack, data, cfg), L)
    prob.aggregate = LogSumExp(STUDY_STAGES[0][0] * float(np.max(prob.robust_values(x))))
    x = np.maximum(lbfgsb(prob.value_grad, x, L, max_iter=bud.fourdro_iterations).x, L)
    np.testing.assert_array_equal(fd.weights, x)
    loop = time_structure_loop(nominal_timing(data, cfg),
                               lambda ph: FixedPhaseProblem(stack, objset, ph[0]), x, L, bud)
    np.testing.assert_array_equal(ip.weights, np.maximum(loop.x, L))


def test_ipao_from_an_ipo_optimum_in_the_nominal_scenario_stays_there(tiny):
    """A controller that starts from the optimum and meets no surprise must stay there.

    Timing held fixed: the dose-rate term of the time model is set to zero, so spot start times
    do not depend on the weights (beta and gamma stay); IPO's fixed-timing problem solved to
    tolerance is then IPO's optimum, and in the nominal scenario the study predictor is exact.
    """
    path, data, stack, objset = tiny
    timing_model = dataclasses.replace(CFG.timing, dose_rate_a=0.0, dose_rate_d=0.0)
    cfg = dataclasses.replace(CFG, timing=timing_model)
    g = read_plan(path, "4dro").spots
    sub = restrict_to_spots(data, g)
    sub_stack = PhaseStack(sub.dose_influence)
    x0 = read_plan(path, "ipo").weights[g]
    ph = nominal_timing(sub, cfg).phases(x0)[0]
    prob = FixedPhaseProblem(sub_stack, objset, ph)
    x = solve_fixed(prob, x0, L, max_iter=200, rtol=1e-15, method="newton").x
    np.testing.assert_array_equal(nominal_timing(sub, cfg).phases(x)[0], ph)
    f_ipo = prob.value(x)
    w = np.zeros(data.n_spots)
    w[g] = x
    cover = scenario_cover_ms(data.spots, [(w, g)], timing_model)
    scen = nominal_scenario(data.mean_period_s, cover, CFG.breathing)
    settings = IpaoSettings(max_iter=None, rtol=1e-14, lower=L,
                            predictor=Predictor("study", data.mean_period_s))
    dl = run_ipao(stack, data.spots, objset, w, scen, timing_model, settings, g)
    np.testing.assert_array_equal(dl.phases[g], ph)  # the prediction met no surprise
    assert np.max(np.abs(dl.weights[g] - x)) <= 1e-7 * float(x.max())
    assert np.all(dl.weights[np.setdiff1d(np.arange(data.n_spots), g)] == 0.0)
    assert objset.value(dl.dose) == pytest.approx(f_ipo, rel=1e-10)
    # and the controller's per-layer objectives never left IPO's optimum
    np.testing.assert_allclose(dl.layers["objective"], f_ipo, rtol=1e-9)
