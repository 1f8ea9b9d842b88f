"""The per-layer IPAO subproblem: the restricted problem, the box QP and the three solvers."""


import numpy as np
import pytest

from ipao.core.config import load_experiment_config
from ipao.core.errors import IpaoError
from ipao.dose.products import PhaseStack
from ipao.optimize.box_qp import _pdas, _primal_active_set, box_qp
from ipao.optimize.layer import solve_layer
from ipao.optimize.layer_problem import LayerProblem
from ipao.optimize.objectives import ObjectiveSet
from ipao.optimize.problem import FixedPhaseProblem
from synthetic import make_spot_data

LOWER = 0.02


def _instance(data, layer=1, seed=0):
    """A layer problem: other layers at a perturbed uniform plan, random phases."""
    cfg = load_experiment_config()
    stack = PhaseStack(data.dose_influence)
    obj = ObjectiveSet.from_spot_data(cfg, data)
    rng = np.random.default_rng(seed)
    n = data.n_spots
    phases = rng.integers(0, 10, n)
    d1 = stack.dose(0, np.ones(n))
    x = np.full(n, 2.0 / d1[data.rois["CTV"]].mean()) * rng.uniform(0.5, 1.5, n)
    sl = np.flatnonzero(data.spots.layer == layer)
    others = np.where(data.spots.layer == layer, 0.0, x)
    const = stack.dose(phases, others)
    return obj, const, stack, sl, phases[sl], x[sl]


@pytest.fixture(scope="module")
def small():
    return _instance(make_spot_data(n_spots_per_layer=24, n_layers=3, seed=2))


def test_layer_problem_is_the_full_problem_restricted(small):
    obj, const, stack, sl, ph, x0 = small
    prob = LayerProblem(obj, const, stack, sl, ph)
    full = FixedPhaseProblem(stack, obj, ph, spots=sl, constant=const)
    rng = np.random.default_rng(5)
    x = x0 * rng.uniform(0.5, 1.5, x0.size)
    f, g = prob.value_grad(x)
    ff, gf = full.value_grad(x)
    assert f == pytest.approx(ff, rel=1e-12)
    assert np.allclose(g, gf, rtol=1e-10, atol=1e-14)
    assert prob.rows.size < stack.n_vox  # really restricted


def test_layer_gradient_matches_central_differences(small):
    obj, const, stack, sl, ph, x0 = small
    prob = LayerProblem(obj, const, stack, sl, ph)
    x = x0.copy()
    _, g = prob.value_grad(x)
    h = 1e-6 * np.mean(x)
    fd = np.array([(prob.value(x + h * e) - prob.value(x - h * e)) / (2 * h)
                   for e in np.eye(x.size)])
    assert np.linalg.norm(fd - g) <= 1e-6 * np.linalg.norm(g)


def test_dense_hessian_incremental_update_and_hessp(small):
    obj, const, stack, sl, ph, x0 = small
    prob = LayerProblem(obj, const, stack, sl, ph)
    H1 = prob.hessian(x0)
    x2 = 1.3 * x0
    H2 = prob.hessian(x2)  # incremental from x0's active pattern
    fresh = LayerProblem(obj, const, stack, sl, ph).hessian(x2)
    assert not np.allclose(H1, H2)  # the active pattern did change
    assert np.allclose(H2, fresh, rtol=1e-10, atol=1e-14 * np.abs(fresh).max())
    v = np.random.default_rng(0).standard_normal(x0.size)
    assert np.allclose(prob.hessp(x2, v), fresh @ v, rtol=1e-9, atol=1e-14)
    assert np.allclose(H2, H2.T)


def _kkt_violation(H, c, lower, y):
    g = H @ y + c
    at = y <= lower
    return max(float(np.max(np.abs(g[~at]), initial=0.0)), float(np.max(-g[at], initial=0.0)))


def test_box_qp_solves_ill_conditioned_problems_exactly():
    rng = np.random.default_rng(7)
    m = 60
    A = np.exp(-0.5 * ((np.arange(3 * m)[:, None] * 0.33 - np.arange(m)[None, :]) / 2.5) ** 2)
    H = A.T @ A + 1e-9 * np.eye(m)
    c = -A.T @ rng.uniform(0.2, 1.5, 3 * m)
    lower = np.full(m, 0.02)
    y0 = np.full(m, 1.0)
    y = box_qp(H, c, lower, y0)
    assert np.all(y >= lower)
    assert np.any(y == lower) and np.any(y > lower)
    assert _kkt_violation(H, c, lower, y) <= 1e-9 * np.abs(c).max()
    # the primal active-set fallback alone reaches the same point
    y2 = _primal_active_set(H, c, lower, y0, None)
    assert _kkt_violation(H, c, lower, y2) <= 1e-9 * np.abs(c).max()
    q = lambda z: 0.5 * z @ H @ z + c @ z  # noqa: E731
    assert q(y2) == pytest.approx(q(y), rel=1e-10, abs=1e-12)
    r = _pdas(H, c, lower, y0 <= lower)
    if r is not None:  # PDAS either settles on the optimum or reports failure
        assert _kkt_violation(H, c, lower, r) <= 1e-9 * np.abs(c).max()


@pytest.mark.parametrize("method", ["newton", "lbfgs"])
def test_layer_optimum_matches_clarabel(small, method):
    obj, const, stack, sl, ph, x0 = small
    ref = solve_layer(obj, const, stack, sl, ph, x0, LOWER, method="clarabel")
    res = solve_layer(obj, const, stack, sl, ph, x0, LOWER, method=method, rtol=1e-13)
    assert np.all(np.isfinite(res.x)) and np.all(res.x >= LOWER)
    assert res.objective <= ref.objective * (1 + 1e-6)
    assert abs(res.objective - ref.objective) <= 1e-6 * ref.objective
    start = LayerProblem(obj, const, stack, sl, ph).value(np.maximum(x0, LOWER))
    assert res.objective < start


def test_layer_budget_and_bad_method(small):
    obj, const, stack, sl, ph, x0 = small
    res = solve_layer(obj, const, stack, sl, ph, x0, LOWER, method="lbfgs", max_iter=5)
    assert res.iterations <= 5
    res = solve_layer(obj, const, stack, sl, ph, x0, LOWER, method="newton", max_iter=1)
    assert res.iterations <= 1 and res.solver == "newton"
    with pytest.raises(IpaoError, match="unknown layer solver"):
        solve_layer(obj, const, stack, sl, ph, x0, LOWER, method="simplex")


def test_layer_optimum_matches_clarabel_on_tiny(tiny_planned):
    from ipao.core.store import read_spot_data
    data = read_spot_data(tiny_planned)
    sizes = np.bincount(data.spots.layer)
    layer = int(np.argmax(np.where(sizes <= 150, sizes, 0)))
    obj, const, stack, sl, ph, x0 = _instance(data, layer=layer)
    ref = solve_layer(obj, const, stack, sl, ph, x0, LOWER, method="clarabel")
    res = solve_layer(obj, const, stack, sl, ph, x0, LOWER, method="newton", rtol=1e-13)
    assert abs(res.objective - ref.objective) <= 1e-6 * ref.objective


# ---- the robust-layer and trust-region ablations (issue 15) -----------------------------------

@pytest.mark.parametrize("spread, kappa", [(0.15, 0.0), (0.0, 1.0), (0.2, 3.0)])
def test_robust_and_trust_region_layer_match_clarabel(small, spread, kappa):
    from ipao.optimize.reference import solve_layer_sum_exact
    obj, const, stack, sl, ph, x0 = small
    res = solve_layer(obj, const, stack, sl, ph, x0, LOWER, rtol=1e-13,
                      phase_spread=spread, trust_weight=kappa)
    assign = [(1 - 2 * spread, ph), (spread, (ph - 1) % 10), (spread, (ph + 1) % 10)]
    rho = 0.0
    if kappa > 0:
        # the same unitless kappa: hbar is the mean Hessian diagonal of the expected objective
        from ipao.optimize.layer_problem import LayerProblemSum
        parts = [(w, LayerProblem(obj, const, stack, sl, p)) for w, p in assign]
        rho = kappa * float(np.mean(np.diag(LayerProblemSum(parts).hessian(np.maximum(x0, LOWER)))))
    x_ref, f_ref = solve_layer_sum_exact(obj, const, stack, sl, assign, LOWER, x0, rho)
    assert np.all(res.x >= LOWER)
    assert abs(res.objective - f_ref) <= 1e-6 * f_ref
    # the expected objective is the weighted sum of the point problems (formula check)
    point = [LayerProblem(obj, const, stack, sl, p).value(res.x) for _, p in assign]
    prox = 0.5 * rho * float((res.x - x0) @ (res.x - x0))
    assert res.objective == pytest.approx(sum(w * v for (w, _), v in zip(assign, point, strict=True)) + prox,
                                          rel=1e-12)


def test_trust_region_keeps_the_layer_near_its_plan(small):
    obj, const, stack, sl, ph, x0 = small
    x0 = np.maximum(x0, LOWER)
    moves = [np.abs(solve_layer(obj, const, stack, sl, ph, x0, LOWER, rtol=1e-13,
                                trust_weight=k).x - x0).sum() for k in (0.0, 1.0, 100.0)]
    assert moves[0] > moves[1] > moves[2] and moves[2] < 0.05 * moves[0]


def test_zero_spread_and_trust_are_the_point_problem_bit_for_bit(small):
    obj, const, stack, sl, ph, x0 = small
    a = solve_layer(obj, const, stack, sl, ph, x0, LOWER)
    b = solve_layer(obj, const, stack, sl, ph, x0, LOWER, phase_spread=0.0, trust_weight=0.0)
    assert np.array_equal(a.x, b.x) and a.objective == b.objective
    with pytest.raises(IpaoError):
        solve_layer(obj, const, stack, sl, ph, x0, LOWER, phase_spread=0.6)
    with pytest.raises(IpaoError):
        solve_layer(obj, const, stack, sl, ph, x0, LOWER, method="clarabel", trust_weight=1.0)
