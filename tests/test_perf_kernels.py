"""The fast paths of the performance work against the straightforward computations they replace.

* the layer problem's fused local objective against :class:`ObjectiveSet` on the full dose;
* the compiled PDAS box QP against the numpy PDAS;
* the layer taken out of the constant inside the solve against the caller doing it;
* IPRO's scenarios computed together against one scenario at a time (bit-identical);
* OSQP on the bounded QP formulation of a layer problem against Clarabel (bench).
"""

import numpy as np
import pytest

from ipao.core.config import load_experiment_config
from ipao.dose.products import PhaseStack, layer_matrix
from ipao.optimize.box_qp import _pdas, _pdas_kernel
from ipao.optimize.layer import solve_layer
from ipao.optimize.layer_problem import LayerProblem
from ipao.optimize.objectives import ObjectiveSet
from ipao.optimize.problem import PowerMean, RobustRows, ScenarioSet
from synthetic import make_spot_data

LOWER = 0.02


@pytest.fixture(scope="module")
def inst():
    data = make_spot_data(n_spots_per_layer=24, n_layers=3, seed=4)
    cfg = load_experiment_config()
    stack = PhaseStack(data.dose_influence)
    obj = ObjectiveSet.from_spot_data(cfg, data)
    rng = np.random.default_rng(3)
    n = data.n_spots
    phases = rng.integers(0, stack.n_phases, n)
    d1 = stack.dose(0, np.ones(n))
    x = np.full(n, 2.0 / d1[data.rois["CTV"]].mean()) * rng.uniform(0.5, 1.5, n)
    return data, stack, obj, phases, x


def test_layer_csr_is_the_columns_on_their_rows(inst):
    data, stack, obj, phases, x = inst
    sl = np.flatnonzero(data.spots.layer == 1)
    rows, ptr, idx, val = layer_matrix(stack, sl, phases[sl])
    import scipy.sparse as sp
    A = sp.csr_array((val.astype(np.float64), idx, ptr), shape=(rows.size, sl.size)).toarray()
    full = stack.submatrix(sl, phases[sl]).toarray()
    touched = np.flatnonzero(np.any(full != 0, axis=1))
    assert np.array_equal(rows, touched)
    assert np.array_equal(A, full[rows])


@pytest.mark.parametrize("block", [1, 7, 300, 1 << 40])
def test_layer_csr_blocked_fill_is_the_same_matrix(inst, block):
    """The fill pass in row blocks (a cursor per column) gives the same CSR, entry for entry
    and in the same order (columns ascending within a row), for blocks of one row, a few rows
    or the whole layer."""
    from ipao.dose.products import _layer_csr
    data, stack, obj, phases, x = inst
    sl = np.flatnonzero(data.spots.layer <= 2)  # several layers: columns with far-apart rows
    cols = np.ascontiguousarray(stack.columns(sl, phases[sl]), dtype=np.int64)
    full = stack.submatrix(sl, phases[sl]).tocsr()  # scipy's, independent of the kernel
    full.sort_indices()
    touched = np.flatnonzero(np.diff(full.indptr))
    sub = full[touched]
    ref = (touched, sub.indptr.astype(np.int64), sub.indices.astype(np.int32),
           sub.data.astype(np.float32))
    got = _layer_csr(stack.data, stack.indices, stack.indptr, cols,
                     np.zeros(stack.n_vox, dtype=np.int32), block)
    assert ref[2].size > 3000  # the small blocks do split the layer
    for a, b in zip(ref, got, strict=True):
        assert a.dtype == b.dtype and np.array_equal(a, b)
    assert all(np.array_equal(a, b) for a, b in zip(layer_matrix(stack, sl, phases[sl]), got,
                                                     strict=True))
    rows, ptr, idx, _ = got
    assert all(np.all(np.diff(idx[ptr[r]:ptr[r + 1]]) > 0) for r in range(rows.size))


def test_local_objective_is_the_full_objective(inst):
    data, stack, obj, phases, x = inst
    sl = np.flatnonzero(data.spots.layer == 2)
    const = stack.dose(phases, np.where(data.spots.layer == 2, 0.0, x))
    prob = LayerProblem(obj, const, stack, sl, phases[sl])
    for scale in (0.5, 1.0, 1.7):
        xl = scale * x[sl]
        d_full = const + stack.dose(phases[sl], xl, spots=sl)
        f, vals, g = obj.evaluate(d_full)
        fl, vl, gl = prob.local.evaluate(prob.dose(xl))
        assert fl == pytest.approx(f, rel=1e-13)
        assert np.allclose(vl, vals, rtol=1e-12, atol=1e-15)
        # the gradient and Hessian diagonal on the layer's rows, exactly zero elsewhere
        assert np.allclose(gl, g[prob.rows], rtol=1e-12, atol=1e-15)
        h = obj.hess_diag(d_full)
        assert np.array_equal(prob.local.hess_diag(prob.dose(xl)), h[prob.rows])


def test_compiled_pdas_is_the_numpy_pdas():
    rng = np.random.default_rng(11)
    agreed = 0
    for _ in range(30):
        m = int(rng.integers(5, 60))
        B = rng.standard_normal((2 * m, m))
        H = B.T @ B + 1e-6 * np.eye(m)
        c = rng.standard_normal(m) * 3
        lower = np.full(m, 0.02)
        guess = rng.random(m) < 0.3
        ref = _pdas(H, c, lower, guess)
        y = np.empty(m)
        ok = _pdas_kernel(H, c, lower, guess, 8, y)
        assert ok == (ref is not None)
        if ok:
            agreed += 1
            assert np.allclose(y, ref, rtol=1e-9, atol=1e-12)
    assert agreed > 0


def test_layer_in_constant_is_the_same_problem(inst):
    data, stack, obj, phases, x = inst
    sl = np.flatnonzero(data.spots.layer == 1)
    without = stack.dose(phases, np.where(data.spots.layer == 1, 0.0, x))
    with_layer = stack.dose(phases, x)
    a = solve_layer(obj, without, stack, sl, phases[sl], x[sl], LOWER, max_iter=20, rtol=1e-9)
    b = solve_layer(obj, with_layer, stack, sl, phases[sl], x[sl], LOWER, max_iter=20, rtol=1e-9,
                    layer_in_constant=True)
    assert b.objective == pytest.approx(a.objective, rel=1e-12)
    assert np.allclose(b.x, a.x, rtol=1e-7, atol=1e-9)
    # what the caller takes out of its own dose is the layer's dose at x0 on its rows
    layer_dose = stack.dose(phases[sl], x[sl], spots=sl)
    assert np.allclose(b.layer_dose0, layer_dose[b.rows], rtol=1e-12, atol=1e-15)


def test_start_dose_from_the_layer_dose_is_the_kernels(inst):
    """With the layer in the constant, the dose at the start x0 is ``c + A x0`` from the
    known ``A x0``: bit for bit the kernel's ``c + A x`` (any other x still runs the kernel)."""
    data, stack, obj, phases, x = inst
    sl = np.flatnonzero(data.spots.layer == 1)
    with_layer = stack.dose(phases, x)
    prob = LayerProblem(obj, with_layer, stack, sl, phases[sl], layer_in_constant=x[sl])
    shortcut = prob.dose(x[sl].copy())
    kernel = prob.matvec(x[sl], prob.c)
    assert shortcut.tobytes() == kernel.tobytes()
    other = x[sl] * 1.01
    assert prob.dose(other).tobytes() == prob.matvec(other, prob.c).tobytes()


def test_scenarios_together_are_bit_identical_to_one_at_a_time(inst):
    data, stack, obj, phases, x = inst
    rng = np.random.default_rng(8)
    n = data.n_spots
    # scenarios that share most phases (as IPRO's do), one nominal
    base = rng.integers(0, stack.n_phases, n)
    scen = [np.where(rng.random(n) < 0.3, rng.integers(0, stack.n_phases, n), base)
            for _ in range(7)]
    rr = RobustRows(stack, obj)
    together = ScenarioSet(stack, obj, scen, 0, PowerMean(8.0), rr)
    one_by_one = ScenarioSet(stack, obj, scen, 0, PowerMean(8.0), None)
    for scale in (0.8, 1.0, 1.3):
        f1, g1 = together.value_grad(scale * x)
        f2, g2 = one_by_one.value_grad(scale * x)
        assert f1 == f2
        assert np.array_equal(g1, g2)


def test_osqp_on_the_bounded_qp_matches_clarabel(inst):
    pytest.importorskip("osqp")
    from ipao.bench import bounded_problem, solve_bounded
    data, stack, obj, phases, x = inst
    sl = np.flatnonzero(data.spots.layer == 1)
    const = stack.dose(phases, np.where(data.spots.layer == 1, 0.0, x))
    p = bounded_problem(obj, const, stack, sl, phases[sl], x[sl], LOWER)
    out = solve_bounded([p])
    f_ref = out["clarabel_f"][0]
    exact = solve_layer(obj, const, stack, sl, phases[sl], x[sl], LOWER, rtol=1e-13)
    assert f_ref == pytest.approx(exact.objective, rel=1e-6)
    assert out["osqp_f"][0] == pytest.approx(f_ref, rel=1e-5)
