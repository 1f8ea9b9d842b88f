"""Exact reference models in cvxpy, solved by Clarabel (small instances only).

Each one-sided quadratic term ``w sum_i c_i max(0, s (d_i - D))^2`` becomes an auxiliary
variable ``t >= 0`` with ``t >= s (d - D)`` on the term's rows and the objective
``w sum_i c_i t_i^2`` (a sum of squares, a second-order cone for Clarabel). Models:

* :func:`solve_fixed_timing_exact`: fixed phases per spot, ``min F(c + P_mixed x), x >= l``;
* :func:`solve_layer_exact`: the same on one layer's spots (the IPAO subproblem);
  :func:`solve_local_exact` the same on a layer problem already restricted to its rows;
* :func:`solve_fourdro_exact`: the 4DRO epigraph minimax
  ``min t + N(P^ref x)  s.t.  t >= R(P^s x) for every phase s, x >= l``.

The design notes measured Clarabel on a full 9k-spot problem not finishing set-up in 7 minutes;
these are for tests and small instances. Objectives are scaled to order one before solving and
tolerances tightened so the optimum is good to about 1e-8 relative. ``scale`` (an estimate of
the optimal value, e.g. from a fast solver; it does not bias the optimum) saves the second solve
that is otherwise made after scaling by the first solve's value.
"""

from __future__ import annotations

import warnings

import cvxpy as cp
import numpy as np
import scipy.sparse as sp

from ..dose.products import PhaseStack
from .objectives import ObjectiveSet

_CLARABEL = {"tol_gap_abs": 1e-10, "tol_gap_rel": 1e-10, "tol_feas": 1e-10, "max_iter": 500}


def _terms_expr(objset: ObjectiveSet, dose: cp.Expression, constraints: list) -> cp.Expression:
    """cvxpy expression of ``objset`` on the affine dose expression, with auxiliary variables."""
    total = 0.0
    for term, off in zip(objset.terms, objset.offsets, strict=True):
        if term.rows.size:
            t = cp.Variable(term.rows.size, nonneg=True)
            di = dose[term.rows]
            constraints.append(t >= term.sign * (di - term.level))
            total = total + cp.sum_squares(cp.multiply(np.sqrt(term.coef), t))
        total = total + float(off)
    return total


def _solve(build, value_of, scale: float) -> np.ndarray:
    """Solve ``min build(scale)`` by Clarabel, re-solving once with the scale set to the optimum
    found (interior-point tolerances are relative to order-one objectives; ours can be 1e-3 of
    the starting value). ``build(scale) -> (objective, constraints, x)``; returns x's value."""
    for _ in range(3):
        objective, constraints, x = build(scale)
        prob = cp.Problem(cp.Minimize(objective), constraints)
        with warnings.catch_warnings():  # an inaccurate status is handled below (re-solve)
            warnings.simplefilter("ignore", UserWarning)
            prob.solve(solver=cp.CLARABEL, **_CLARABEL)
        if prob.status not in ("optimal", "optimal_inaccurate") or x.value is None:
            raise RuntimeError(f"Clarabel did not solve the reference problem: {prob.status}")
        xv = np.asarray(x.value, dtype=np.float64)
        f = value_of(xv)
        if 0.3 <= f / scale <= 3.0 and prob.status == "optimal":
            break
        scale = max(f, 1e-300)
    return xv


def _matrix(stack: PhaseStack, spots: np.ndarray, phases) -> sp.csr_array:
    return sp.csr_array(stack.submatrix(spots, phases))


def solve_fixed_timing_exact(objset: ObjectiveSet, stack: PhaseStack, phases, lower: float,
                             spots: np.ndarray | None = None,
                             constant: np.ndarray | None = None, scale: float | None = None
                             ) -> tuple[np.ndarray, float]:
    """Exact optimum of the fixed-timing problem; returns (x, f(x)) with f from ``objset``."""
    spots = np.arange(stack.n_spots) if spots is None else np.asarray(spots, np.int64)
    phases = np.broadcast_to(np.asarray(phases), spots.shape)
    A = _matrix(stack, spots, phases)
    c = np.zeros(stack.n_vox) if constant is None else np.asarray(constant, np.float64)
    value_of = lambda xv: objset.value(c + A @ np.maximum(xv, lower))  # noqa: E731

    def build(s):
        x = cp.Variable(spots.size)
        cons = [x >= lower]
        return _terms_expr(objset, c + A @ x, cons) / s, cons, x

    if scale is None:
        scale = max(value_of(np.full(spots.size, lower)), 1e-12)
    xv = np.maximum(_solve(build, value_of, scale), lower)
    return xv, value_of(xv)


def solve_layer_exact(objset: ObjectiveSet, constant_dose: np.ndarray, stack: PhaseStack,
                      layer_spots: np.ndarray, layer_phases: np.ndarray, lower: float,
                      scale: float | None = None) -> tuple[np.ndarray, float]:
    """Exact optimum of the per-layer subproblem (rows the layer touches only)."""
    from .layer_problem import LayerProblem
    prob = LayerProblem(objset, constant_dose, stack, layer_spots, layer_phases)
    return solve_local_exact(prob.local_objset, prob.c, prob.A, lower, scale)


def solve_local_exact(local: ObjectiveSet, c: np.ndarray, A: sp.csr_array, lower: float,
                      scale: float | None = None) -> tuple[np.ndarray, float]:
    """Exact optimum of ``min local(c + A x), x >= l`` on a bounded problem (a layer's rows:
    ``local`` with its constant offsets, ``c`` (n_rows,), ``A`` (n_rows, m)); needs neither the
    full matrices nor the full dose, so it can run in a small separate process."""
    A = sp.csr_array(A, dtype=np.float64)
    value_of = lambda xv: local.value(c + A @ np.maximum(xv, lower))  # noqa: E731

    def build(s):
        x = cp.Variable(A.shape[1])
        cons = [x >= lower]
        return _terms_expr(local, c + A @ x, cons) / s, cons, x

    if scale is None:
        scale = max(value_of(np.full(A.shape[1], lower)), 1e-12)
    xv = np.maximum(_solve(build, value_of, scale), lower)
    return xv, value_of(xv)


def solve_fourdro_exact(objset: ObjectiveSet, stack: PhaseStack, reference_phase: int,
                        lower: float, scale: float | None = None) -> tuple[np.ndarray, float]:
    """Exact 4DRO epigraph minimax; returns (x, max_s R(P^s x) + N(P^ref x))."""
    robust, nonrobust = objset.subset(True), objset.subset(False)
    n = stack.n_spots
    mats = [sp.csr_array(stack.phase_matrix(s).astype(np.float64)) for s in range(stack.n_phases)]

    def value_of(xv):
        xv = np.maximum(xv, lower)
        return (max(robust.value(m @ xv) for m in mats)
                + nonrobust.value(mats[reference_phase] @ xv))

    def build(s):
        x = cp.Variable(n)
        t = cp.Variable()
        cons = [x >= lower]
        for m in mats:
            cons.append(t >= _terms_expr(robust, m @ x, cons) / s)
        return t + _terms_expr(nonrobust, mats[reference_phase] @ x, cons) / s, cons, x

    if scale is None:
        scale = max(value_of(np.full(n, lower)), 1e-12)
    xv = np.maximum(_solve(build, value_of, scale), lower)
    return xv, value_of(xv)


def solve_layer_sum_exact(objset: ObjectiveSet, constant_dose: np.ndarray, stack: PhaseStack,
                          layer_spots: np.ndarray, assignments: list[tuple[float, np.ndarray]],
                          lower: float, center: np.ndarray | None = None,
                          proximal_weight: float = 0.0) -> tuple[np.ndarray, float]:
    """Exact optimum of ``sum_j w_j F(c + P_j x) + (rho / 2) ||x - center||^2``, x >= l.

    The reference for the robust-layer and trust-region ablations
    (:func:`ipao.optimize.layer.solve_layer` with ``phase_spread`` / ``trust_weight``), on
    the full dose vector (small problems only). ``assignments``: (w_j, phases_j) pairs.
    """
    spots = np.asarray(layer_spots, dtype=np.int64)
    c = np.asarray(constant_dose, dtype=np.float64)
    mats = [(float(w), _matrix(stack, spots, ph)) for w, ph in assignments if w > 0.0]
    x_c = np.zeros(spots.size) if center is None else np.asarray(center, np.float64)
    rho = float(proximal_weight)

    def value_of(xv):
        xv = np.maximum(xv, lower)
        f = sum(w * objset.value(c + A @ xv) for w, A in mats)
        return f + 0.5 * rho * float((xv - x_c) @ (xv - x_c))

    def build(s):
        x = cp.Variable(spots.size)
        cons = [x >= lower]
        total = sum(w * _terms_expr(objset, c + A @ x, cons) for w, A in mats)
        if rho > 0.0:
            total = total + 0.5 * rho * cp.sum_squares(x - x_c)
        return total / s, cons, x

    scale = max(value_of(np.full(spots.size, lower)), 1e-12)
    xv = np.maximum(_solve(build, value_of, scale), lower)
    return xv, value_of(xv)
