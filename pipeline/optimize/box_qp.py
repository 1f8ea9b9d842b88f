"""The exact box QP of the projected Newton methods: ``min 1/2 y^T H y + c^T y`` subject to
``y >= lower`` on a dense positive definite H.

:func:`box_qp` tries the primal-dual active-set method (compiled; fast when it settles) and
falls back to the primal active-set method with Cholesky updates (finite, never cycles). Used by
:func:`ipao.optimize.solvers.projected_newton` on a layer's spots and by
:func:`ipao.optimize.active_newton.reduced_newton_point` on a horizon's candidate spots.
"""

from __future__ import annotations

import numba
import numpy as np
import scipy.linalg as sla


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
    settled, y, _ = pdas_last(H, c, lower, active, max_iter)
    return y if settled else None


def pdas_last(H: np.ndarray, c: np.ndarray, lower: np.ndarray, active: np.ndarray,
              max_iter: int = 8) -> tuple[bool, np.ndarray, np.ndarray]:
    """:func:`_pdas`, also returning where it stopped: ``(settled, y, active)``; ``y`` is the
    solution when settled, else the last iterate (not projected) with its active set."""
    scale = max(float(np.max(np.abs(c), initial=0.0)), 1e-300)
    tol = 1e-14 * scale
    A = np.asarray(active, dtype=bool).copy()
    y = lower.copy()
    for _ in range(max_iter):
        free = ~A
        y = lower.copy()
        if free.any():
            rhs = -c[free] - H[np.ix_(free, A)] @ lower[A]
            y[free] = _chol_solve(H[np.ix_(free, free)], rhs)
        lam = H @ y + c
        new = np.where(A, lam > -tol, y < lower)
        if np.array_equal(new, A):
            return True, np.maximum(y, lower), A
        A = new
    return False, y, A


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
