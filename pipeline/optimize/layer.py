"""The per-layer IPAO subproblem (docs/method.md §7).

At a re-optimisation point the controller minimises

    f(d_const + sum_{k in next layer} p_k^{s_k} x_k),   x >= l,

over the next layer's weights, with ``d_const`` the dose already delivered plus the predicted
dose of the spots beyond the next layer, and ``s_k`` the predicted phases. It must run inside
the beam-off time of an energy switch (1230 ms).

Methods (:func:`solve_layer`):

* ``"newton"`` (default, the fast exact one): :func:`ipao.optimize.solvers.projected_newton` on
  the layer's voxel footprint (its columns extracted once on the rows they touch, the objective
  on those rows with a constant for the rest, :class:`ipao.optimize.layer_problem.LayerProblem`);
  each iteration solves the box QP on the small dense generalised Hessian exactly;
* ``"active-newton"``: the same Newton iterates with each box QP solved on the spots that can
  still move (:func:`ipao.optimize.active_newton.active_newton`), for horizons of many layers
  (hundreds to thousands of spots, where the dense QP costs seconds); anytime under a
  :class:`ipao.optimize.active_newton.SolveBudget`;
* ``"lbfgs"``: L-BFGS-B (own relative stopping test) on the same restricted problem;
* ``"clarabel"``: the exact cvxpy + Clarabel model (:func:`ipao.optimize.reference.solve_layer_exact`),
  slow, for reference.

All four use the same objective code (:class:`ipao.objectives.ObjectiveSet`, restricted).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from ..core.errors import IpaoError
from ..dose.products import PhaseStack
from ..model.motion import N_PHASES
from .active_newton import SolveBudget, active_newton
from .layer_problem import LayerProblem, LayerProblemSum, ProximalTerm
from .objectives import ObjectiveSet
from .solvers import lbfgsb, projected_newton

LAYER_METHODS = ("newton", "active-newton", "lbfgs", "clarabel")


@dataclass
class LayerResult:
    """Solution of one layer subproblem.

    Attributes
    ----------
    x : (m,) float64
        The layer's weights (MU), all >= the lower bound.
    objective : float
        Full objective f at the solution (all voxels, the constant dose included).
    iterations : int
    wall_s : float
        Wall time including the extraction of the layer's columns.
    solver : str
    budget_hit : bool
        A :class:`SolveBudget` stopped the solve before its tolerance.
    rows : (n_rows,) int64 or None
        The rows the layer touches (``"newton"`` and ``"lbfgs"``).
    layer_dose0 : (n_rows,) float64 or None
        With ``layer_in_constant``: the layer's dose at ``x0`` on ``rows``, which was part of
        the given constant (the caller can take it out of its own dose vectors without another
        pass over the dose-influence matrices).
    """

    x: np.ndarray
    objective: float
    iterations: int
    wall_s: float
    solver: str
    rows: np.ndarray | None = None
    layer_dose0: np.ndarray | None = None
    budget_hit: bool = False


def solve_layer(objset: ObjectiveSet, constant_dose: np.ndarray, stack: PhaseStack,
                layer_spots: np.ndarray, layer_phases: np.ndarray, x0: np.ndarray,
                lower: float, method: str = "newton", max_iter: int | None = None,
                rtol: float | None = 1e-10, layer_in_constant: bool = False,
                phase_spread: float = 0.0, trust_weight: float = 0.0,
                budget: SolveBudget | None = None, columns: tuple | None = None) -> LayerResult:
    """Minimise the objective over one layer's weights with the rest of the dose fixed.

    Parameters
    ----------
    objset : ObjectiveSet
        The whole objective (all terms) on the full dose vector.
    constant_dose : (n_vox,) float64
        Dose that does not depend on the layer's weights, Gy.
    stack : PhaseStack
    layer_spots : (m,) int
        Spot indices of the layer.
    layer_phases : (m,) int
        (Predicted) phase of every layer spot.
    x0 : (m,) float
        Start (current planned weights of the layer).
    lower : float
        Minimum spot weight l, MU.
    method : ``"newton"`` | ``"active-newton"`` | ``"lbfgs"`` | ``"clarabel"``
    max_iter : int, optional
        Iteration budget (the study's is ``budgets.ipao_layer_iterations``); ``None``: to tolerance.
    rtol : float
        Relative objective decrease at which the iterative methods stop.
    layer_in_constant : bool
        ``constant_dose`` includes the layer's own dose at ``x0`` (in ``layer_phases``); it is
        taken out on the layer's rows (from the layer's extracted columns).
    phase_spread : float, in [0, 0.5)
        Robust next layer (ablation): minimise the expected objective over the layer's spots
        falling in their predicted phase (probability 1 - 2q) or, all together, one phase
        earlier or later along the cycle (q each). 0: the point prediction (the study's).
    trust_weight : float, >= 0
        Trust region (ablation): add ``(kappa / 2) * hbar * ||x - x0||^2``, with ``hbar`` the
        mean diagonal of the layer's Hessian at ``x0``, so that kappa is unitless (kappa = 1:
        moving one spot by 1 MU costs about what its own dose term curves by). 0: none.
    budget : SolveBudget, optional
        Deadline of the ``"newton"`` and ``"active-newton"`` solves (the extraction of the
        columns counts towards it): no Newton iteration starts after it, the last iterate is
        returned.
    columns : tuple, optional
        The spots' columns already extracted (:func:`ipao.optimize.layer_problem.merged_columns`:
        the in-horizon expectation); ``layer_phases`` then only labels them.
    """
    if method not in LAYER_METHODS:
        raise IpaoError(f"unknown layer solver '{method}' (known: {', '.join(LAYER_METHODS)})")
    t0 = time.perf_counter()
    rtol = 1e-10 if rtol is None else rtol
    x0 = np.asarray(x0, dtype=np.float64)
    if method == "clarabel" and (phase_spread > 0.0 or trust_weight > 0.0 or columns is not None):
        raise IpaoError("the clarabel layer solver has no robust-layer or trust-region form")
    if method == "clarabel":
        from .reference import solve_layer_exact
        if layer_in_constant:
            constant_dose = stack.dose(layer_phases, -x0, spots=layer_spots,
                                       out=np.array(constant_dose, dtype=np.float64))
        x, f = solve_layer_exact(objset, constant_dose, stack, layer_spots, layer_phases, lower)
        return LayerResult(x, f, 0, time.perf_counter() - t0, "clarabel")
    prob = LayerProblem(objset, constant_dose, stack, layer_spots, layer_phases,
                        layer_in_constant=x0 if layer_in_constant else None, columns=columns)
    if phase_spread > 0.0 or trust_weight > 0.0:
        if method == "active-newton":
            raise IpaoError("the active-newton layer solver has no robust-layer or trust-region form")
        prob = _ablation_problem(prob, objset, constant_dose, stack, layer_spots, layer_phases,
                                 x0, lower, phase_spread, trust_weight, layer_in_constant)
    if method == "newton":
        res = projected_newton(prob, x0, lower, max_iter=max_iter, rtol=rtol,
                               expired=None if budget is None else budget.expired)
    elif method == "active-newton":
        res = active_newton(prob, x0, lower, max_iter=max_iter, rtol=rtol, budget=budget)
    else:
        res = lbfgsb(prob.value_grad, x0, lower, max_iter=max_iter or 10000, rtol=rtol)
    return LayerResult(res.x, res.fun, res.iterations, time.perf_counter() - t0, method,
                       prob.rows, prob.layer_dose0, res.message == "budget")


def _ablation_problem(base: LayerProblem, objset: ObjectiveSet, constant_dose: np.ndarray,
                      stack: PhaseStack, layer_spots: np.ndarray, layer_phases: np.ndarray,
                      x0: np.ndarray, lower: float, phase_spread: float, trust_weight: float,
                      layer_in_constant: bool) -> LayerProblemSum:
    """The layer problem of the robust-layer and trust-region ablations (see :func:`solve_layer`)."""
    if not 0.0 <= phase_spread < 0.5 or not trust_weight >= 0.0:
        raise IpaoError(f"phase_spread must be in [0, 0.5) and trust_weight >= 0 (got "
                        f"{phase_spread}, {trust_weight})")
    if layer_in_constant:
        raise IpaoError("the robust-layer and trust-region ablations need the constant dose "
                        "without the layer (layer_in_constant=False)")
    parts = [(1.0 - 2.0 * phase_spread, base)]
    if phase_spread > 0.0:
        ph = np.asarray(layer_phases, dtype=np.int64)
        for shift in (-1, 1):
            parts.append((phase_spread, LayerProblem(objset, constant_dose, stack, layer_spots,
                                                     (ph + shift) % N_PHASES)))
    if trust_weight > 0.0:
        x_start = np.maximum(np.asarray(x0, dtype=np.float64), lower)
        H = LayerProblemSum(parts).hessian(x_start)
        hbar = float(np.mean(np.diag(H))) if H.size else 0.0
        if hbar > 0.0:
            parts.append((1.0, ProximalTerm(x0, trust_weight * hbar)))
    return LayerProblemSum(parts)
