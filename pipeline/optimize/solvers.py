"""Bound-constrained solvers: L-BFGS-B with a relative stopping test, projected Newton.

Both minimise a convex, piecewise-quadratic, C^1 function of the weights subject to x >= l.

* :func:`lbfgsb` wraps scipy's L-BFGS-B. scipy's ``ftol`` test divides by ``max(|f|, 1)``, an
  *absolute* test for objectives below 1 (ours are), and its ``gtol`` is absolute too: both are
  switched off and replaced by our own relative test on the objective decrease,
  ``f_{k-w} - f_k <= rtol * |f_k|`` over a window of w = 10 iterations (L-BFGS-B's progress on
  these ill-conditioned problems is uneven: a one-iteration test stopped 1-6% short on the
  synthetic test problem), or an iteration budget.
* :func:`projected_newton` is for small dense problems (an IPAO energy layer): at x the
  generalised Hessian H gives a quadratic model that is exact on the current piece; the box QP
  ``min_y q(y), y >= l`` is solved exactly by :func:`box_qp` on the dense H, then the step
  ``y - x`` is taken in full when it decreases f enough, else with an exact line search on the
  (convex piecewise quadratic) segment. Spots land exactly on the bound (a projected plain Newton
  step would not, and stalls).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numba
import numpy as np
import scipy.linalg as sla
from scipy.optimize import minimize

from ..core.blas import pin_blas_threads


@dataclass
class SolveResult:
    x: np.ndarray
    fun: float
    iterations: int
    evaluations: int
    wall_s: float
    history: list[float] = field(default_factory=list)
    message: str = ""


def lbfgsb(fun_grad: Callable[[np.ndarray], tuple[float, np.ndarray]], x0: np.ndarray,
           lower: float | np.ndarray, max_iter: int, rtol: float | None = None,
           memory: int = 10, window: int = 10, on_iter: Callable[[np.ndarray, float], None] | None = None,
           upper: np.ndarray | None = None) -> SolveResult:
    """L-BFGS-B with our own relative stopping test.

    Parameters
    ----------
    fun_grad : x -> (f, grad)
    x0 : (n,) start (clipped to the bound)
    lower : bound l (scalar or (n,))
    max_iter : iteration budget (the study's budgets count these iterations)
    rtol : stop when the objective decreased by at most ``rtol * |f|`` over the last ``window``
        iterations; ``None`` runs the whole budget (unless the line search cannot progress).
    on_iter : called with (x, f) after every iteration.
    upper : (n,) optional upper bounds (``inf`` = none); spot filtering fixes removed spots by
        ``lower = upper = 0``. ``None``: no upper bounds (the bounds passed to scipy are then
        exactly those of a lower-bounded problem).
    """
    t0 = time.perf_counter()
    lower_arr = np.broadcast_to(np.asarray(lower, dtype=np.float64), np.shape(x0))
    x0 = np.maximum(np.asarray(x0, dtype=np.float64), lower_arr)
    if upper is not None:
        upper = np.asarray(upper, dtype=np.float64)
        x0 = np.minimum(x0, upper)
    history: list[float] = []
    state = {"evals": 0, "best": (np.inf, x0)}

    def fg(x):
        state["evals"] += 1
        f, g = fun_grad(x)
        if f < state["best"][0]:
            state["best"] = (f, x.copy())
        return f, g

    f0, _ = fg(x0)
    history.append(f0)

    def callback(intermediate_result):
        f = float(intermediate_result.fun)
        history.append(f)
        if on_iter is not None:
            on_iter(intermediate_result.x, f)
        if rtol is not None and len(history) > window:
            if history[-1 - window] - f <= rtol * abs(f):
                raise StopIteration

    if upper is None:
        bounds = [(float(b), None) for b in lower_arr]
    else:
        bounds = [(float(b), float(u) if np.isfinite(u) else None)
                  for b, u in zip(lower_arr, upper, strict=True)]
    pin_blas_threads()
    res = minimize(fg, x0, jac=True, method="L-BFGS-B", bounds=bounds, callback=callback,
                   options={"maxiter": int(max_iter), "maxfun": 50 * int(max_iter) + 100,
                            "ftol": 0.0, "gtol": 0.0, "maxcor": memory})
    fbest, xbest = state["best"]
    x = np.maximum(np.asarray(res.x, dtype=np.float64), lower_arr)
    f = float(res.fun)
    if fbest < f:  # never return worse than the best point evaluated
        x, f = np.maximum(xbest, lower_arr), fbest
    if upper is not None:
        x = np.minimum(x, upper)
    return SolveResult(x, f, len(history) - 1, state["evals"], time.perf_counter() - t0,
                       history, str(res.message))


# --------------------------------------------------------------------------------------------
# dense box QP and projected Newton
# --------------------------------------------------------------------------------------------


def _chol_solve(H: np.ndarray, g: np.ndarray) -> np.ndarray:
    """Solve ``(H + delta I) d = g`` for PSD H, with the smallest delta that factorises."""
    n = H.shape[0]
    if n == 0:
        return np.zeros(0)
    scale = max(float(np.max(np.diag(H))), 1e-300)
    delta = 0.0
    for _ in range(12):
        try:
            c = sla.cho_factor(H + delta * np.eye(n), lower=False, check_finite=False)
            return sla.cho_solve(c, g, check_finite=False)
        except np.linalg.LinAlgError:
            delta = scale * (1e-12 if delta == 0.0 else 100.0 * delta / scale)
    return g / np.maximum(np.diag(H), scale * 1e-8)


def _pdas(H: np.ndarray, c: np.ndarray, lower: np.ndarray, active: np.ndarray,
          max_iter: int = 8) -> np.ndarray | None:
    """Primal-dual active-set method (Hintermueller, Ito & Kunisch 2002) for the box QP.

    Each iteration solves the free block exactly and moves every variable whose multiplier or
    bound is violated; when the active set repeats the point satisfies the KKT conditions.
    Usually 2-4 iterations from a warm start, but it can cycle when H is not an M-matrix:
    returns None if it has not settled in ``max_iter`` iterations.
    """
    scale = max(float(np.max(np.abs(c), initial=0.0)), 1e-300)
    tol = 1e-14 * scale
    A = active.copy()
    for _ in range(max_iter):
        free = ~A
        y = lower.copy()
        if free.any():
            rhs = -c[free] - H[np.ix_(free, A)] @ lower[A]
            y[free] = _chol_solve(H[np.ix_(free, free)], rhs)
        lam = H @ y + c
        new = np.where(A, lam > -tol, y < lower)
        if np.array_equal(new, A):
            return np.maximum(y, lower)
        A = new
    return None


@numba.njit(cache=True, nogil=True)
def _chol_inplace(M, n):
    """Lower Cholesky factor of ``M[:n, :n]`` in place (upper part untouched); False when a
    pivot is not positive."""
    for j in range(n):
        d = M[j, j]
        for q in range(j):
            d -= M[j, q] * M[j, q]
        if not d > 0.0:
            return False
        d = np.sqrt(d)
        M[j, j] = d
        for i in range(j + 1, n):
            acc = M[i, j]
            for q in range(j):
                acc -= M[i, q] * M[j, q]
            M[i, j] = acc / d
    return True


@numba.njit(cache=True, nogil=True)
def _free_solve(H, free, nf, rhs, M, out):
    """``out[:nf] = (H_ff + delta I)^{-1} rhs[:nf]`` with the smallest delta of the sequence
    0, 1e-12 s, 1e-10 s, ... (s = the largest diagonal entry) that factorises, as
    :func:`_chol_solve`; a diagonal solve when none does."""
    scale = 1e-300
    for i in range(nf):
        scale = max(scale, H[free[i], free[i]])
    delta = 0.0
    for _ in range(12):
        for i in range(nf):
            for j in range(i + 1):
                M[i, j] = H[free[i], free[j]]
            M[i, i] += delta
        if _chol_inplace(M, nf):
            for i in range(nf):
                acc = rhs[i]
                for q in range(i):
                    acc -= M[i, q] * out[q]
                out[i] = acc / M[i, i]
            for i in range(nf - 1, -1, -1):
                acc = out[i]
                for q in range(i + 1, nf):
                    acc -= M[q, i] * out[q]
                out[i] = acc / M[i, i]
            return
        delta = scale * (1e-12 if delta == 0.0 else 100.0 * delta / scale)
    for i in range(nf):
        out[i] = rhs[i] / max(H[free[i], free[i]], scale * 1e-8)


@numba.njit(cache=True, nogil=True)
def _pdas_kernel(H, c, lower, active, max_iter, y):
    """:func:`_pdas` in one compiled loop (no per-iteration array allocation in Python): the
    free block is gathered and factorised in place; returns True when the active set settled
    (then ``y`` holds the solution), False otherwise."""
    n = c.size
    scale = 1e-300
    for i in range(n):
        scale = max(scale, abs(c[i]))
    tol = 1e-14 * scale
    A = active.copy()
    new = np.empty(n, dtype=np.bool_)
    free = np.empty(n, dtype=np.int64)
    rhs = np.empty(n)
    sol = np.empty(n)
    M = np.empty((n, n))
    for _ in range(max_iter):
        nf = 0
        for i in range(n):
            y[i] = lower[i]
            if not A[i]:
                free[nf] = i
                nf += 1
        if nf:
            for k in range(nf):
                i = free[k]
                acc = 0.0
                for j in range(n):
                    if A[j]:
                        acc += H[i, j] * lower[j]
                rhs[k] = -c[i] - acc
            _free_solve(H, free, nf, rhs, M, sol)
            for k in range(nf):
                y[free[k]] = sol[k]
        same = True
        for i in range(n):
            lam = c[i]
            for j in range(n):
                lam += H[i, j] * y[j]
            new[i] = (lam > -tol) if A[i] else (y[i] < lower[i])
            if new[i] != A[i]:
                same = False
        if same:
            for i in range(n):
                y[i] = max(y[i], lower[i])
            return True
        A[:] = new
    return False


@numba.njit(cache=True, nogil=True)
def _chol_delete(L, nf, k):
    """Cholesky factor of the free block with its k-th variable removed (in place, O(nf^2)).

    Rows k+1.. move up one; the superdiagonal they bring is rotated away with Givens rotations
    on column pairs (``L L^T`` is invariant under column rotations)."""
    for i in range(k, nf - 1):
        for j in range(i + 2):
            L[i, j] = L[i + 1, j]
    for j in range(nf):
        L[nf - 1, j] = 0.0
    for j in range(k, nf - 1):
        a = L[j, j]
        b = L[j, j + 1]
        if b == 0.0:
            continue
        r = np.hypot(a, b)
        cs = a / r
        sn = b / r
        for i in range(j, nf - 1):
            u = L[i, j]
            v = L[i, j + 1]
            L[i, j] = cs * u + sn * v
            L[i, j + 1] = cs * v - sn * u
        L[j, j + 1] = 0.0
        if L[j, j] < 0.0:
            for i in range(j, nf - 1):
                L[i, j] = -L[i, j]


@numba.njit(cache=True, nogil=True)
def _chol_append(L, nf, H, free, j):
    """Append variable j to the free block's Cholesky factor (O(nf^2)); returns False when the
    new pivot is not safely positive (the caller refactorises)."""
    for i in range(nf):
        acc = H[free[i], j]
        for q in range(i):
            acc -= L[i, q] * L[nf, q]
        L[nf, i] = acc / L[i, i]
    d = H[j, j]
    for q in range(nf):
        d -= L[nf, q] * L[nf, q]
    if not d > 1e-13 * H[j, j]:
        return False
    L[nf, nf] = np.sqrt(d)
    return True


@numba.njit(cache=True, nogil=True)
def _chol_step(L, nf, free, g, p):
    """``p[free] = -(L L^T)^{-1} g[free]``, p zero elsewhere."""
    p[:] = 0.0
    z = np.empty(nf)
    for i in range(nf):
        acc = -g[free[i]]
        for q in range(i):
            acc -= L[i, q] * z[q]
        z[i] = acc / L[i, i]
    for i in range(nf - 1, -1, -1):
        acc = z[i]
        for q in range(i + 1, nf):
            acc -= L[q, i] * z[q]
        z[i] = acc / L[i, i]
    for i in range(nf):
        p[free[i]] = z[i]


@numba.njit(cache=True, nogil=True)
def _grad(H, y, c, g):
    n = c.size
    for i in range(n):
        acc = c[i]
        for j in range(n):
            acc += H[i, j] * y[j]
        g[i] = acc


@numba.njit(cache=True, nogil=True)
def _pas_kernel(H, c, lower, y, W, L, free, nf, max_iter, tol):
    """The primal active-set iteration of :func:`_primal_active_set` with the free block's
    Cholesky factor updated (one row/column added or deleted, O(n^2)) instead of recomputed.
    Returns the number of iterations, or -1 when a factorisation failed (caller falls back)."""
    n = c.size
    hits = np.empty(n, dtype=np.int64)
    g = np.empty(n)
    p = np.empty(n)
    _grad(H, y, c, g)
    single = False
    refine = 0
    for it in range(max_iter):
        if nf:
            _chol_step(L, nf, free, g, p)
        else:
            p[:] = 0.0
        alpha = np.inf
        for k in range(nf):
            i = free[k]
            if p[i] < 0.0:
                r = (lower[i] - y[i]) / p[i]
                if r < alpha:
                    alpha = r
        if alpha < 1.0:  # blocked: move to the bound(s) and fix them
            thr = alpha * (1.0 + 1e-12) + 1e-300
            nh = 0
            for k in range(nf):
                i = free[k]
                hit = p[i] < 0.0 and (lower[i] - y[i]) / p[i] <= thr
                y[i] += alpha * p[i]
                if hit:
                    y[i] = lower[i]
                    W[i] = True
                    hits[nh] = k
                    nh += 1
            for t in range(nh - 1, -1, -1):  # delete from the end: earlier positions stay
                k = hits[t]
                _chol_delete(L, nf, k)
                for q in range(k, nf - 1):
                    free[q] = free[q + 1]
                nf -= 1
            _grad(H, y, c, g)
            if alpha == 0.0 and not single:
                single = True  # a multiple release stepped nowhere: release one at a time
            continue
        for k in range(nf):
            i = free[k]
            y[i] = max(y[i] + p[i], lower[i])
        _grad(H, y, c, g)
        any_neg = False
        best = 0
        gbest = np.inf
        for i in range(n):
            if W[i] and g[i] < -tol:
                any_neg = True
                if g[i] < gbest:
                    gbest = g[i]
                    best = i
        if not any_neg:
            # iterative refinement of the free block (the factor was updated many times)
            res = 0.0
            for k in range(nf):
                res = max(res, abs(g[free[k]]))
            if res > tol and refine < 2:
                refine += 1
                continue
            return it + 1
        refine = 0
        for i in range(n):
            if W[i] and g[i] < -tol and (not single or i == best):
                W[i] = False
                if not _chol_append(L, nf, H, free, i):
                    return -1
                free[nf] = i
                nf += 1
        single = False
    return max_iter


def _primal_active_set_dense(H: np.ndarray, c: np.ndarray, lower: np.ndarray, y0: np.ndarray,
           active: np.ndarray | None = None, max_iter: int | None = None) -> np.ndarray:
    """Minimise ``1/2 y^T H y + c^T y`` subject to ``y >= lower`` exactly (H dense, pos. def.).

    A primal active-set method from the feasible point ``y0`` with the working set ``active``
    (default: the variables of ``y0`` at the bound with a positive gradient). Each iteration
    takes the Newton step of the free block; if it leaves the box it stops at the first bound(s)
    met and fixes them; if it stays inside, the variables whose multipliers (gradients) are
    negative are released — all at once, or only the most negative one right after a release
    that produced a zero step (which rules out cycling). The model decreases at every non-zero
    step and the working set never repeats, so it ends in finitely many iterations with the
    exact solution (up to rounding in the Cholesky solves).
    """
    n = c.size
    y = np.maximum(np.asarray(y0, dtype=np.float64), lower)
    g = H @ y + c
    W = (y <= lower) & (g > 0.0) if active is None else (active & (y <= lower))
    scale = max(float(np.max(np.abs(c), initial=0.0)), float(np.max(np.abs(H @ y), initial=0.0)),
                1e-300)
    tol = 1e-14 * scale
    single = False
    max_iter = 10 * n + 20 if max_iter is None else max_iter
    for _ in range(max_iter):
        free = ~W
        p = np.zeros(n)
        if free.any():
            p[free] = -_chol_solve(H[np.ix_(free, free)], g[free])
        dec = p < 0.0
        with np.errstate(divide="ignore", invalid="ignore"):
            ratio = np.where(dec & free, (lower - y) / np.where(dec, p, -1.0), np.inf)
        alpha = float(np.min(ratio, initial=np.inf))
        if alpha < 1.0:  # blocked: move to the bound(s) and fix them
            y = y + alpha * p
            hit = free & (ratio <= alpha * (1.0 + 1e-12) + 1e-300)
            y[hit] = lower[hit]
            W = W | hit
            g = H @ y + c
            if alpha == 0.0 and not single:
                single = True  # a multiple release stepped nowhere: release one at a time
            continue
        y = np.maximum(y + p, lower)
        g = H @ y + c
        neg = W & (g < -tol)
        if not neg.any():
            break
        if single:
            i = int(np.argmin(np.where(neg, g, np.inf)))
            W[i] = False
            single = False
        else:
            W = W & ~neg
    return y


def _primal_active_set(H: np.ndarray, c: np.ndarray, lower: np.ndarray, y0: np.ndarray,
                       active: np.ndarray | None = None, max_iter: int | None = None) -> np.ndarray:
    """Minimise ``1/2 y^T H y + c^T y`` subject to ``y >= lower`` exactly (H dense, pos. def.).

    The primal active-set method of :func:`_primal_active_set_dense` (same iterates) with the
    free block's Cholesky factor updated by one row/column per working-set change (numba,
    O(n^2) per iteration) instead of refactorised; the free block is refined at the end. Falls
    back to the dense version when an update loses positive definiteness.
    """
    n = c.size
    lower = np.ascontiguousarray(np.broadcast_to(np.asarray(lower, dtype=np.float64), (n,)))
    H = np.ascontiguousarray(H, dtype=np.float64)
    c = np.ascontiguousarray(c, dtype=np.float64)
    y = np.maximum(np.asarray(y0, dtype=np.float64), lower)
    g = H @ y + c
    W = (y <= lower) & (g > 0.0) if active is None else (np.asarray(active, bool) & (y <= lower))
    W = np.ascontiguousarray(W)
    scale = max(float(np.max(np.abs(c), initial=0.0)), float(np.max(np.abs(H @ y), initial=0.0)),
                1e-300)
    tol = 1e-14 * scale
    max_iter = 10 * n + 20 if max_iter is None else max_iter
    free = np.flatnonzero(~W).astype(np.int64)
    L = np.zeros((n, n))
    if free.size:
        try:
            L[:free.size, :free.size] = sla.cholesky(H[np.ix_(free, free)], lower=True,
                                                     check_finite=False)
        except np.linalg.LinAlgError:
            return _primal_active_set_dense(H, c, lower, y0, active, max_iter)
    free = np.concatenate([free, np.zeros(n - free.size, dtype=np.int64)])
    it = _pas_kernel(H, c, lower, y, W, L, free, int(np.count_nonzero(~W)), int(max_iter), tol)
    if it < 0:
        return _primal_active_set_dense(H, c, lower, y0, active, max_iter)
    return y


def box_qp(H: np.ndarray, c: np.ndarray, lower: np.ndarray, y0: np.ndarray,
           active: np.ndarray | None = None) -> np.ndarray:
    """Minimise ``1/2 y^T H y + c^T y`` subject to ``y >= lower`` exactly (H dense, pos. def.).

    The primal-dual active-set method from the guess ``active`` first (fast when it settles;
    compiled, :func:`_pdas_kernel`, the same iteration as :func:`_pdas`),
    else the primal active-set method from the feasible ``y0`` (finite, never cycles; its
    Cholesky factor is updated per working-set change, :func:`_primal_active_set`).
    """
    lower = np.asarray(lower, dtype=np.float64)
    y0 = np.maximum(np.asarray(y0, dtype=np.float64), lower)
    guess = (y0 <= lower) & ((H @ y0 + c) > 0.0) if active is None else active
    n = c.size
    y = np.empty(n)
    if _pdas_kernel(np.ascontiguousarray(H, dtype=np.float64),
                    np.ascontiguousarray(c, dtype=np.float64),
                    np.ascontiguousarray(np.broadcast_to(lower, (n,))),
                    np.ascontiguousarray(guess, dtype=np.bool_), 8, y):
        return y
    return _primal_active_set(H, c, lower, y0, guess)


def dense_newton_point(problem, x: np.ndarray, d: np.ndarray, g: np.ndarray,
                       lower: np.ndarray) -> np.ndarray:
    """The Newton point of :func:`projected_newton`: the exact minimiser over y >= l of the
    quadratic model at x on the dense generalised Hessian of all m spots (:func:`box_qp`)."""
    H = problem.hessian(x, d)
    # proximal regularisation keeps flat directions (spots touching no active voxel)
    # where they are and makes the QP strictly convex; it vanishes at a fixed point
    H[np.diag_indices_from(H)] += 1e-9 * max(float(np.max(np.diag(H), initial=0.0)),
                                             1e-300)
    active = (x <= lower) & (g > 0.0)
    return box_qp(H, g - H @ x, lower, x, active)


def projected_newton(problem, x0: np.ndarray, lower: float | np.ndarray,
                     max_iter: int | None = None, rtol: float = 1e-10,
                     on_iter: Callable[[np.ndarray, float], None] | None = None,
                     newton_point: Callable | None = None,
                     expired: Callable[[], bool] | None = None) -> SolveResult:
    """Exact Newton / active-set method for a small dense problem (see module docstring).

    ``problem`` needs ``dose(x)``, ``A`` (rows x m, sparse), ``local`` (its ObjectiveSet on the
    rows), ``hessian(x, d)`` and ``line(d, u, alpha)`` (:class:`ipao.optimize.layer_problem.LayerProblem`).
    Stops when an iteration decreases f by at most ``rtol * |f|`` (on a piecewise quadratic,
    once the active pattern settles the next step is exact and the one after it is zero),
    or after ``max_iter`` iterations (default 100).

    ``newton_point(problem, x, d, g, lower)`` gives the minimiser of the quadratic model over the
    box (default :func:`dense_newton_point`; :func:`ipao.optimize.active_newton.reduced_newton_point`
    solves the same QP on the spots that can still move). ``expired()``, checked before every
    iteration, ends the solve early with the current (feasible, best so far) iterate; the
    result's ``message`` is then ``"budget"``.
    """
    t0 = time.perf_counter()
    max_iter = 100 if max_iter is None else int(max_iter)
    lower_arr = np.broadcast_to(np.asarray(lower, dtype=np.float64), np.shape(x0)).copy()
    x = np.maximum(np.asarray(x0, dtype=np.float64), lower_arr)
    history: list[float] = []
    evals = 0
    it = 0
    pin_blas_threads()
    d = problem.dose(x)
    f, _, gd = problem.local.evaluate(d)
    evals += 1
    history.append(f)
    newton_point = dense_newton_point if newton_point is None else newton_point
    message = ""
    for it in range(1, max_iter + 1):  # noqa: B007
        if expired is not None and expired():
            message = "budget"
            break
        g = problem.rmatvec(gd) if hasattr(problem, "rmatvec") else problem.AT @ gd
        y = newton_point(problem, x, d, g, lower_arr)
        dx = y - x
        if not np.any(dx):
            break
        u = problem.matvec(dx) if hasattr(problem, "matvec") else problem.A @ dx
        fy, _, gdy = problem.local.evaluate(d + u)
        evals += 1
        slope = float(g @ dx)
        if slope >= 0.0:  # no descent direction left: x is optimal to rounding
            break
        if fy <= f + 1e-4 * slope:
            xn, dn, fn, gdn = y, d + u, fy, gdy
        else:
            alpha = _line_min(problem, d, u, slope)
            evals += 1
            xn = np.maximum(x + alpha * dx, lower_arr)
            dn = problem.dose(xn)
            fn, _, gdn = problem.local.evaluate(dn)
        if fn > f:
            break
        decrease = f - fn
        x, d, f, gd = xn, dn, fn, gdn
        history.append(f)
        if on_iter is not None:
            on_iter(x, f)
        if decrease <= rtol * abs(f):
            break
    return SolveResult(x, f, len(history) - 1, evals, time.perf_counter() - t0, history, message)


def _line_min(problem, d: np.ndarray, u: np.ndarray, slope0: float) -> float:
    """Exact minimiser on [0, 1] of the convex piecewise quadratic ``alpha -> F(d + alpha u)``:
    safeguarded Newton on the (piecewise linear, increasing) derivative."""
    lo, hi = 0.0, 1.0
    _, s1, _ = problem.line(d, u, 1.0)
    if s1 <= 0.0:
        return 1.0
    _, s0, c0 = problem.line(d, u, 0.0)
    alpha = -s0 / c0 if c0 > 0.0 and 0.0 < -s0 / c0 < 1.0 else 0.5
    for _ in range(60):
        _, s, c = problem.line(d, u, alpha)
        if abs(s) <= 1e-14 * abs(slope0):
            return alpha
        if s > 0.0:
            hi = alpha
        else:
            lo = alpha
        if hi - lo < 1e-12:
            break
        nxt = alpha - s / c if c > 0.0 else 0.5 * (lo + hi)
        alpha = nxt if lo < nxt < hi else 0.5 * (lo + hi)
    return lo if lo > 0.0 else alpha
