"""The chain rule through the dose-influence matrices, in one place.

An objective of :mod:`ipao.optimize.objectives` is a function of a dose vector; the optimizers need it as a
function of the spot weights x (MU). Three kinds of dose appear:

* **fixed timing** (IPO, one IPRO scenario, the IPAO layer problem): every spot k has a fixed
  phase s_k, ``d(x) = c + sum_k p_k^{s_k} x_k`` (c: a constant dose, e.g. already delivered);
* **static phase doses** (4DRO): ``d_s(x) = P^s x`` for every phase s, as if the whole plan were
  delivered in phase s;
* **scenario sets** (IPRO): one fixed-timing dose per breathing scenario.

:class:`FixedPhaseProblem` is the first; :class:`ScenarioSet` is the other two: the robust terms are
evaluated on every scenario's dose and aggregated (maximum, log-sum-exp, power mean), the
non-robust terms on one designated nominal scenario. :class:`LayerProblem` is a fixed-timing
problem on one energy layer's spots with the rest of the dose constant, with the layer's columns
extracted once and restricted to the rows they touch (for the dense Newton methods).

All products go through :class:`ipao.dose_products.PhaseStack` (float32 storage, float64
accumulation). Gradients are ``g = P_mixed^T grad_d`` with ``P_mixed`` never built.
"""

from __future__ import annotations

import os

import numba
import numpy as np
import scipy.sparse as sp

from ..dose.products import PhaseStack, layer_matrix
from .objectives import ObjectiveSet


@numba.njit(cache=True, nogil=True)
def _gram_upper(indptr, indices, data, rows, weights, U):
    """``U += sum_r weights_r a_r a_r^T`` over CSR rows ``rows``, upper triangle only (columns
    sorted within a row); float32 data, float64 accumulation."""
    for t in range(rows.size):
        r = rows[t]
        w = weights[t]
        a, b = indptr[r], indptr[r + 1]
        for p in range(a, b):
            j = indices[p]
            wj = w * np.float64(data[p])
            for q in range(p, b):
                U[j, indices[q]] += wj * np.float64(data[q])


@numba.njit(cache=True, nogil=True)
def _csr_matvec(indptr, indices, data, x, base, out):
    """``out = base + M x`` for CSR M (float32 data, float64 accumulation)."""
    for r in range(indptr.size - 1):
        acc = 0.0
        for p in range(indptr[r], indptr[r + 1]):
            acc += np.float64(data[p]) * x[indices[p]]
        out[r] = base[r] + acc


@numba.njit(cache=True, nogil=True)
def _csr_rmatvec(indptr, indices, data, y, out):
    """``out = M^T y`` for CSR M, skipping the rows where y is zero."""
    out[:] = 0.0
    for r in range(indptr.size - 1):
        yr = y[r]
        if yr == 0.0:
            continue
        for p in range(indptr[r], indptr[r + 1]):
            out[indices[p]] += np.float64(data[p]) * yr


class VoxelTerms:
    """An :class:`ObjectiveSet` stored per voxel, for the fused numba kernels of small problems.

    The terms are separable per voxel, so a problem that moves the dose on a few rows only needs
    those rows' (term, coefficient) entries plus a constant for the rest. Built once per
    objective (:meth:`of` caches it on the ObjectiveSet).

    Attributes
    ----------
    vptr : (n_vox + 1,) int64
        Entries of voxel v are ``vptr[v]:vptr[v+1]`` (in term order).
    vterm : (n_entries,) int64
        Term index of each entry.
    vcoef : (n_entries,) float64
        ``w_r c_i`` of each entry.
    level, sign : (n_terms,) float64
        Dose level D_r (Gy) and +1 (max-dose) / -1 (min-dose) of each term.
    """

    def __init__(self, objset: ObjectiveSet):
        n_vox = objset.n_vox
        n_terms = len(objset.terms)
        rows = [np.asarray(t.rows, dtype=np.int64) for t in objset.terms]
        count = np.zeros(n_vox + 1, dtype=np.int64)
        for r in rows:
            np.add.at(count, r + 1, 1)
        self.vptr = np.cumsum(count)
        term_of = np.concatenate([np.full(r.size, k, dtype=np.int64) for k, r in enumerate(rows)]) \
            if n_terms else np.zeros(0, dtype=np.int64)
        row_of = np.concatenate(rows) if n_terms else np.zeros(0, dtype=np.int64)
        coef = np.concatenate([np.asarray(t.coef, np.float64) for t in objset.terms]) \
            if n_terms else np.zeros(0)
        order = np.lexsort((term_of, row_of))  # by voxel, then term
        self.vterm = np.ascontiguousarray(term_of[order])
        self.vcoef = np.ascontiguousarray(coef[order])
        self.level = np.array([t.level for t in objset.terms], dtype=np.float64)
        self.sign = np.array([t.sign for t in objset.terms], dtype=np.float64)
        self.offsets = np.asarray(objset.offsets, dtype=np.float64)
        self.n_vox = n_vox

    @classmethod
    def of(cls, objset: ObjectiveSet) -> VoxelTerms:
        vt = getattr(objset, "_voxel_terms", None)
        if vt is None:
            vt = cls(objset)
            objset._voxel_terms = vt
        return vt


@numba.njit(cache=True, nogil=True)
def _restrict_voxel_terms(rows, vptr, vterm, vcoef, level, sign, offsets, d_full):
    """Entries of the rows ``rows`` (local CSR ``lptr, lterm, lcoef``) and the per-term value of
    every other row on ``d_full`` added to ``offsets`` (one pass over all voxels' entries)."""
    n_vox = vptr.size - 1
    n_terms = level.size
    touched = np.zeros(n_vox, dtype=np.bool_)
    for k in range(rows.size):
        touched[rows[k]] = True
    lptr = np.empty(rows.size + 1, dtype=np.int64)
    lptr[0] = 0
    total = 0
    for k in range(rows.size):
        total += vptr[rows[k] + 1] - vptr[rows[k]]
        lptr[k + 1] = total
    lterm = np.empty(total, dtype=np.int64)
    lcoef = np.empty(total)
    q = 0
    for k in range(rows.size):
        for e in range(vptr[rows[k]], vptr[rows[k] + 1]):
            lterm[q] = vterm[e]
            lcoef[q] = vcoef[e]
            q += 1
    off = np.zeros(n_terms)
    for v in range(n_vox):
        if touched[v]:
            continue
        dv = d_full[v]
        for e in range(vptr[v], vptr[v + 1]):
            t = vterm[e]
            r = dv - level[t]
            if (sign[t] > 0.0 and r > 0.0) or (sign[t] < 0.0 and r < 0.0):
                off[t] += vcoef[e] * r * r
    for t in range(n_terms):
        off[t] += offsets[t]
    return lptr, lterm, lcoef, off


@numba.njit(cache=True, nogil=True)
def _local_evaluate(d, lptr, lterm, lcoef, level, sign, off, vals, g, h):
    """Per-term values (into ``vals``), gradient ``g`` and Hessian diagonal ``h`` wrt the local
    dose in one pass; returns the total. A row exactly at the level counts as active in ``h``
    (as :meth:`ObjectiveSet.hess_diag`)."""
    for t in range(vals.size):
        vals[t] = 0.0
    for k in range(d.size):
        gk = 0.0
        hk = 0.0
        dk = d[k]
        for e in range(lptr[k], lptr[k + 1]):
            t = lterm[e]
            r = dk - level[t]
            c = lcoef[e]
            if sign[t] > 0.0:
                if r >= 0.0:
                    hk += 2.0 * c
                    vals[t] += c * r * r
                    gk += 2.0 * (c * r)
            else:
                if r <= 0.0:
                    hk += 2.0 * c
                    vals[t] += c * r * r
                    gk += 2.0 * (c * r)
        g[k] = gk
        h[k] = hk
    total = 0.0
    for t in range(vals.size):
        vals[t] += off[t]
        total += vals[t]
    return total


class LocalObjective:
    """The objective on a problem's touched rows with a constant for all other rows.

    Values are those of the full objective (the untouched rows' contribution is the per-term
    constant ``offsets``); gradients and Hessian diagonals are those of the full objective on
    the touched rows. Evaluated by one fused numba pass (:func:`_local_evaluate`); the last
    evaluation's Hessian diagonal is kept, so ``evaluate(d)`` then ``hess_diag(d)`` costs one
    pass. Same interface as :class:`ObjectiveSet` for ``evaluate``, ``value``, ``term_values``
    and ``hess_diag``.
    """

    def __init__(self, vt: VoxelTerms, rows: np.ndarray, d_full: np.ndarray):
        self.lptr, self.lterm, self.lcoef, self.offsets = _restrict_voxel_terms(
            rows, vt.vptr, vt.vterm, vt.vcoef, vt.level, vt.sign, vt.offsets, d_full)
        self.level, self.sign = vt.level, vt.sign
        self.n_vox = rows.size
        self._last: tuple | None = None

    def __len__(self) -> int:
        return self.level.size

    def _run(self, d: np.ndarray):
        last = self._last
        if last is not None and last[0] is d:
            return last
        d = np.ascontiguousarray(d, dtype=np.float64)
        vals = np.empty(self.level.size)
        g = np.empty(d.size)
        h = np.empty(d.size)
        f = _local_evaluate(d, self.lptr, self.lterm, self.lcoef, self.level, self.sign,
                            self.offsets, vals, g, h)
        self._last = (d, f, vals, g, h)
        return self._last

    def evaluate(self, d: np.ndarray, grad: bool = True):
        _, f, vals, g, _ = self._run(d)
        return f, vals.copy(), (g if grad else None)

    def value(self, d: np.ndarray) -> float:
        return self._run(d)[1]

    def term_values(self, d: np.ndarray) -> np.ndarray:
        return self._run(d)[2].copy()

    def hess_diag(self, d: np.ndarray) -> np.ndarray:
        return self._run(d)[4]


@numba.njit(cache=True, nogil=True)
def _shared_dose(data, indices, indptr, n_spots, S, perm, x, D):
    """``D[j] += sum_k p_k^{S[j, k]} x_k`` for all scenarios j at once.

    ``perm[k]`` lists the scenarios sorted by spot k's phase, so the scenarios that see spot k
    in the same phase form runs: each (spot, phase) column is fetched from memory once per run
    and re-read from cache for the run's other scenarios. ``D`` is (n_scenarios, n_rows). For
    every scenario the additions into a row come in spot order with the same products as
    :func:`ipao.dose.products._accumulate` (the same floating-point sums).
    """
    J = S.shape[0]
    for k in range(n_spots):
        xk = np.float64(x[k])
        if xk == 0.0:
            continue
        i = 0
        while i < J:
            s = S[perm[k, i], k]
            e = i + 1
            while e < J and S[perm[k, e], k] == s:
                e += 1
            c = s * n_spots + k
            a, b = indptr[c], indptr[c + 1]
            for t in range(i, e):
                Dj = D[perm[k, t]]
                for p in range(a, b):
                    Dj[indices[p]] += np.float64(data[p]) * xk
            i = e


@numba.njit(cache=True, nogil=True)
def _shared_project(data, indices, indptr, n_spots, S, perm, R, G):
    """``G[j, k] = p_k^{S[j, k]} . R[j]`` for all scenarios j at once (runs as in
    :func:`_shared_dose`; each product summed in the column's order, as
    :func:`ipao.dose.products._project`). ``R`` is (n_scenarios, n_rows), ``G`` (n_scenarios,
    n_spots)."""
    J = S.shape[0]
    for k in range(n_spots):
        i = 0
        while i < J:
            s = S[perm[k, i], k]
            e = i + 1
            while e < J and S[perm[k, e], k] == s:
                e += 1
            c = s * n_spots + k
            a, b = indptr[c], indptr[c + 1]
            for t in range(i, e):
                j = perm[k, t]
                Rj = R[j]
                acc = 0.0
                for p in range(a, b):
                    acc += np.float64(data[p]) * Rj[indices[p]]
                G[j, k] = acc
            i = e


# --------------------------------------------------------------------------------------------
# aggregation of per-scenario robust values
# --------------------------------------------------------------------------------------------


class Max:
    """The true worst case ``max_j f_j`` (non-smooth; for evaluation and the exact reference)."""

    name = "max"

    def value(self, f: np.ndarray) -> float:
        return float(np.max(f))

    def weights(self, f: np.ndarray) -> np.ndarray:
        w = np.zeros(f.size)
        w[int(np.argmax(f))] = 1.0
        return w


class LogSumExp:
    """Smooth maximum ``mu log sum_j exp(f_j / mu)``; ``max <= LSE <= max + mu log S``."""

    name = "logsumexp"

    def __init__(self, mu: float):
        if not mu > 0:
            raise ValueError("log-sum-exp temperature must be > 0")
        self.mu = float(mu)

    def value(self, f: np.ndarray) -> float:
        m = float(np.max(f))
        return m + self.mu * float(np.log(np.sum(np.exp((f - m) / self.mu))))

    def weights(self, f: np.ndarray) -> np.ndarray:
        e = np.exp((f - np.max(f)) / self.mu)
        return e / e.sum()


class PowerMean:
    """Power mean ``(sum_j f_j^p / S)^(1/p)`` of non-negative values (IPRO, docs/method.md §7).

    ``S^(-1/p) max <= M_p <= max``.
    """

    name = "powermean"

    def __init__(self, p: float):
        if not p >= 1:
            raise ValueError("power-mean exponent must be >= 1")
        self.p = float(p)

    def value(self, f: np.ndarray) -> float:
        m = float(np.max(f))
        if m <= 0.0:
            return 0.0
        return m * float(np.mean((f / m) ** self.p)) ** (1.0 / self.p)

    def weights(self, f: np.ndarray) -> np.ndarray:
        m = self.value(f)
        if m <= 0.0:
            return np.zeros(f.size)
        return (f / m) ** (self.p - 1.0) / f.size


# --------------------------------------------------------------------------------------------
# problems
# --------------------------------------------------------------------------------------------


class FixedPhaseProblem:
    """f(c + sum_k p_k^{s_k} x_k) for fixed phases s_k.

    Parameters
    ----------
    stack : PhaseStack
    objset : ObjectiveSet
        On the full dose vector (n_vox,).
    phases : (m,) int or int
        Phase of every spot in ``spots`` (a scalar: all in that phase).
    spots : (m,) int, optional
        Spot indices that are variables (default all spots of the stack).
    constant : (n_vox,) float, optional
        Dose that does not depend on the variables (default 0).
    """

    def __init__(self, stack: PhaseStack, objset: ObjectiveSet, phases, spots=None,
                 constant: np.ndarray | None = None):
        self.stack = stack
        self.objset = objset
        self.spots = np.arange(stack.n_spots) if spots is None else np.asarray(spots, np.int64)
        self.phases = np.broadcast_to(np.asarray(phases, dtype=np.int64), self.spots.shape).copy()
        self.constant = None if constant is None else np.asarray(constant, dtype=np.float64)
        self.n = self.spots.size

    def dose(self, x: np.ndarray) -> np.ndarray:
        out = np.zeros(self.stack.n_vox) if self.constant is None else self.constant.copy()
        return self.stack.dose(self.phases, x, self.spots, out=out)

    def terms(self, x: np.ndarray) -> np.ndarray:
        return self.objset.term_values(self.dose(x))

    def value(self, x: np.ndarray) -> float:
        return self.objset.value(self.dose(x))

    def value_grad(self, x: np.ndarray) -> tuple[float, np.ndarray]:
        f, _, gd = self.objset.evaluate(self.dose(x))
        return f, self.stack.project(self.phases, gd, self.spots)

    def hessp(self, x: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Generalised Hessian-vector product ``P^T diag(h(d(x))) P v``."""
        h = self.objset.hess_diag(self.dose(x))
        pv = self.stack.dose(self.phases, v, self.spots)
        return self.stack.project(self.phases, h * pv, self.spots)


class RobustRows:
    """The dose-influence stack restricted to the rows the robust terms see.

    In 4DRO and IPRO only one scenario needs the full dose (the non-robust terms are evaluated
    on the nominal one); every other scenario needs the dose on the CTV+1cm rows only. Products
    with this restricted stack skip the entrance and exit paths (on the P101 phantom about a
    third of the nonzeros remain). Build it once per run: it copies those rows of every phase.

    Attributes
    ----------
    rows : (n_rows,) int64
        Union of the robust terms' rows.
    stack : PhaseStack
        The stack on those rows (n_rows, n_spots) per phase.
    robust : ObjectiveSet
        The robust terms on the restricted dose vector (values identical to the full ones).
    """

    def __init__(self, stack: PhaseStack, objset: ObjectiveSet):
        robust = objset.subset(True)
        rows = (np.unique(np.concatenate([t.rows for t in robust.terms]))
                if len(robust) else np.zeros(0, dtype=np.int64))
        self.rows = rows
        self.stack = stack.row_restricted(rows)
        self.robust = robust.restrict(rows, np.zeros(stack.n_vox))
        self.n_vox = stack.n_vox


class ScenarioSet:
    """Robust terms aggregated over scenarios plus non-robust terms on the nominal one.

        F(x) = A_j( R(d_j(x)) ) + N(d_{nominal}(x))

    with ``R`` the robust terms, ``N`` the non-robust terms, ``A`` an aggregator
    (:class:`Max`, :class:`LogSumExp`, :class:`PowerMean`) and ``d_j`` the fixed-timing dose of
    scenario j. The gradient is ``sum_j a_j P_j^T grad R(d_j) + P_nom^T grad N(d_nom)`` with
    ``a = dA/df``, one projection per scenario.

    Parameters
    ----------
    stack : PhaseStack
    objset : ObjectiveSet
        All terms; the ``robust`` flag of each term splits it.
    scenario_phases : list of (n_spots,) int arrays or ints
        Phase of every spot per scenario (an int: the static dose of that phase, 4DRO).
    nominal : int
        Index into ``scenario_phases`` of the scenario the non-robust terms are evaluated on.
    aggregate : aggregator
    robust_rows : RobustRows, optional
        When given, the scenarios other than the nominal one are computed on the robust rows
        only (same values and gradients, fewer nonzeros visited), and all of them together:
        the scenarios see most spots in few distinct phases, so each (spot, phase) column is
        read once for all the scenarios that see the spot in that phase
        (:func:`_shared_dose`, :func:`_shared_project`; the same sums, in the same order, as
        one scenario at a time).
    """

    def __init__(self, stack: PhaseStack, objset: ObjectiveSet, scenario_phases, nominal: int,
                 aggregate, robust_rows: RobustRows | None = None):
        self.stack = stack
        self.robust = objset.subset(True)
        self.nonrobust = objset.subset(False)
        self.objset = objset
        n = stack.n_spots
        self.phases = [np.broadcast_to(np.asarray(p, dtype=np.int64), (n,))
                       for p in scenario_phases]
        self.nominal = int(nominal)
        self.aggregate = aggregate
        self.view = robust_rows
        self.n = n
        self._cache: tuple[np.ndarray, dict] | None = None
        # the scenarios other than the nominal one, on the robust rows, are computed together
        # (_shared_dose/_shared_project): their phases per spot, and per spot the scenarios
        # sorted by phase (runs of scenarios that see the spot in the same phase)
        self._others = [j for j in range(len(self.phases)) if j != self.nominal]
        if robust_rows is not None and self._others:
            # split into (at most) two scenario groups, one per core: the kernels release the
            # GIL and every scenario's sums stay the same whatever the split
            n_groups = min(2, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity")
                           else (os.cpu_count() or 1), len(self._others))
            self._groups = []
            for cols in np.array_split(np.arange(len(self._others)), n_groups):
                S = np.ascontiguousarray(np.stack([self.phases[self._others[c]] for c in cols]))
                perm = np.ascontiguousarray(np.argsort(S.T, axis=1, kind="stable"))
                self._groups.append((cols[0], cols[-1] + 1, S, perm))

    def _run_groups(self, kernel, vector, out):
        """``kernel`` on every scenario group (rows ``lo:hi`` of ``out``), in parallel threads."""
        st = self.view.stack
        # the shared kernels address column s * n_spots + k directly (RobustRows builds a
        # compact stack of its own rows, also from a restricted stack)
        assert st.is_compact

        def one(group):
            lo, hi, S, perm = group
            kernel(st.data, st.indices, st.indptr, st.n_spots, S, perm,
                   vector if vector.ndim == 1 else vector[lo:hi], out[lo:hi])

        if len(self._groups) == 1:
            one(self._groups[0])
            return
        from concurrent.futures import ThreadPoolExecutor
        with ThreadPoolExecutor(len(self._groups)) as pool:
            list(pool.map(one, self._groups))

    @property
    def n_scenarios(self) -> int:
        return len(self.phases)

    def dose(self, x: np.ndarray, j: int) -> np.ndarray:
        """Full dose (n_vox,) of scenario j."""
        return self.stack.dose(self.phases[j], x)

    def _robust_eval(self, x: np.ndarray, j: int, grad: bool):
        if self.view is None:
            return self.robust.evaluate(self.dose(x, j), grad)
        return self.view.robust.evaluate(self.view.stack.dose(self.phases[j], x), grad)

    def _evaluate(self, x: np.ndarray, grad: bool) -> dict:
        if self._cache is not None and np.array_equal(self._cache[0], x) \
                and (not grad or self._cache[1]["grad_d"] is not None):
            return self._cache[1]
        rob = []
        shared = None
        if self.view is not None and self._others:
            st = self.view.stack
            shared = np.zeros((len(self._others), st.n_vox))
            self._run_groups(_shared_dose, np.ascontiguousarray(x, dtype=np.float64), shared)
        col = 0
        for j in range(self.n_scenarios):
            if j == self.nominal:
                d_nom = self.dose(x, j)
                rob.append(self.robust.evaluate(d_nom, grad))
            elif shared is not None:
                rob.append(self.view.robust.evaluate(shared[col], grad))
                col += 1
            else:
                rob.append(self._robust_eval(x, j, grad))
        nom = self.nonrobust.evaluate(d_nom, grad)
        out = {"robust": np.array([r[0] for r in rob]),
               "robust_terms": np.array([r[1] for r in rob]).reshape(len(rob), -1),
               "nonrobust": nom[0], "nonrobust_terms": nom[1],
               "grad_d": [r[2] for r in rob] if grad else None, "grad_nom": nom[2]}
        self._cache = (x.copy(), out)
        return out

    def value(self, x: np.ndarray) -> float:
        e = self._evaluate(np.asarray(x, dtype=np.float64), False)
        return self.aggregate.value(e["robust"]) + e["nonrobust"]

    def value_grad(self, x: np.ndarray) -> tuple[float, np.ndarray]:
        x = np.asarray(x, dtype=np.float64)
        e = self._evaluate(x, True)
        a = self.aggregate.weights(e["robust"])
        g = np.zeros(self.n)
        G = None
        if self.view is not None and self._others:
            st = self.view.stack
            R = np.zeros((len(self._others), st.n_vox))
            for col, j in enumerate(self._others):
                if a[j] != 0.0:
                    R[col] = a[j] * e["grad_d"][j]
            G = np.empty((len(self._others), self.n))
            self._run_groups(_shared_project, R, G)
        col = 0
        for j in range(self.n_scenarios):  # summed in scenario order, as one at a time
            if j == self.nominal:
                g += self.stack.project(self.phases[j], a[j] * e["grad_d"][j] + e["grad_nom"])
                continue
            if a[j] != 0.0:
                if G is not None:
                    g += G[col]
                else:
                    g += self.stack.project(self.phases[j], a[j] * e["grad_d"][j])
            col += 1
        return self.aggregate.value(e["robust"]) + e["nonrobust"], g

    def robust_values(self, x: np.ndarray) -> np.ndarray:
        """Robust objective (sum of robust terms) of every scenario, (S,)."""
        return self._evaluate(np.asarray(x, dtype=np.float64), False)["robust"].copy()

    def worst_case(self, x: np.ndarray) -> float:
        """The true objective ``max_j R(d_j) + N(d_nom)``."""
        e = self._evaluate(np.asarray(x, dtype=np.float64), False)
        return float(np.max(e["robust"])) + e["nonrobust"]

    def worst_terms(self, x: np.ndarray) -> tuple[int, np.ndarray]:
        """Index of the worst scenario and all terms there (robust: worst; non-robust: nominal),
        in the order of ``objset``."""
        e = self._evaluate(np.asarray(x, dtype=np.float64), False)
        j = int(np.argmax(e["robust"]))
        out = np.zeros(len(self.objset))
        mask = self.objset.robust_mask
        out[mask] = e["robust_terms"][j]
        out[~mask] = e["nonrobust_terms"]
        return j, out


class LayerProblem:
    """One energy layer's weights with the rest of the dose held constant (IPAO subproblem).

        f(x) = F(c + sum_{k in layer} p_k^{s_k} x_k)

    Everything lives on the layer's voxel footprint: the layer's columns are extracted once
    (:func:`ipao.dose.products.layer_matrix`, O(the layer's nonzeros)) on the rows they touch,
    and the objective is kept on those rows only (:class:`LocalObjective`, one fused numba pass
    per evaluation) with the untouched rows' contribution as a per-term constant, so values are
    those of the full problem.

    Attributes
    ----------
    rows : (n_rows,) int64
        The touched rows (indices into the full dose vector).
    local : LocalObjective
        The objective on the touched rows (with constant offsets).
    local_objset : ObjectiveSet
        The same as an :class:`ObjectiveSet` of terms (built on first use; for the cvxpy model).
    c : (n_rows,) float64
        The constant dose on the touched rows.
    A, AT : CSR float64
        The layer's columns on the touched rows and its transpose (built on first use; the
        solvers use the float32 kernels).
    layer_dose0 : (n_rows,) float64 or None
        With ``layer_in_constant=x0``: the layer's dose ``A x0`` that was taken out of the
        constant (the caller's ``constant_dose`` included it).
    """

    def __init__(self, objset: ObjectiveSet, constant_dose: np.ndarray, stack: PhaseStack,
                 spots: np.ndarray, phases: np.ndarray, layer_in_constant: np.ndarray | None = None):
        self.spots = np.asarray(spots, dtype=np.int64)
        self.phases = np.broadcast_to(np.asarray(phases, dtype=np.int64), self.spots.shape)
        rows, *arrays = layer_matrix(stack, self.spots, self.phases)
        self._csr = tuple(arrays)
        self.rows = rows
        self.n = self.spots.size
        constant_dose = np.ascontiguousarray(constant_dose, dtype=np.float64)
        self.c = constant_dose[rows]
        # the layer's own dose at the given weights, on its rows (zero when not asked for)
        self.layer_dose0: np.ndarray | None = None
        self._x0: np.ndarray | None = None
        if layer_in_constant is not None:
            # the caller's constant includes the layer at these weights: take it out here, on
            # the cached local columns, instead of another pass over the full matrices
            self._x0 = np.array(layer_in_constant, dtype=np.float64)
            self.layer_dose0 = self.matvec(self._x0)
            self.c = self.c - self.layer_dose0
        self.objset = objset
        self._constant_full = constant_dose
        self.local = LocalObjective(VoxelTerms.of(objset), rows, constant_dose)
        self._local_objset = None
        self._A = None
        self._AT = None
        self._h: np.ndarray | None = None  # hess_diag of the last Hessian (incremental update)
        self._H: np.ndarray | None = None  # upper triangle of the last Hessian

    @property
    def local_objset(self) -> ObjectiveSet:
        if self._local_objset is None:
            self._local_objset = self.objset.restrict(self.rows, self._constant_full)
        return self._local_objset

    @property
    def A(self) -> sp.csr_array:
        """(n_rows, m) CSR float64 (built on first use; the solvers use the float32 kernels)."""
        if self._A is None:
            ptr, idx, data = self._csr
            self._A = sp.csr_array((data.astype(np.float64), idx, ptr),
                                   shape=(self.rows.size, self.n))
        return self._A

    @property
    def AT(self) -> sp.csr_array:
        """(m, n_rows) CSR float64, the transpose of :attr:`A`."""
        if self._AT is None:
            self._AT = sp.csr_array(self.A.T)
        return self._AT

    def matvec(self, v: np.ndarray, base: np.ndarray | None = None) -> np.ndarray:
        """``base + A v`` (n_rows,), base default 0."""
        out = np.empty(self.rows.size)
        ptr, idx, data = self._csr
        _csr_matvec(ptr, idx, data, np.ascontiguousarray(v, dtype=np.float64),
                    np.zeros(self.rows.size) if base is None else base, out)
        return out

    def rmatvec(self, r: np.ndarray) -> np.ndarray:
        """``A^T r`` (m,) (rows where r is zero are skipped)."""
        out = np.empty(self.n)
        ptr, idx, data = self._csr
        _csr_rmatvec(ptr, idx, data, np.ascontiguousarray(r, dtype=np.float64), out)
        return out

    def dose(self, x: np.ndarray) -> np.ndarray:
        """Dose on the touched rows, (n_rows,)."""
        if self._x0 is not None and np.array_equal(x, self._x0):
            # the solver's start: c + A x0 with A x0 already known; the same float64 sums as
            # the kernel's ``base + acc`` (acc is never -0.0), one pass over the layer saved
            return self.c + self.layer_dose0
        return self.matvec(x, self.c)

    def value(self, x: np.ndarray) -> float:
        return self.local.value(self.dose(x))

    def terms(self, x: np.ndarray) -> np.ndarray:
        return self.local.term_values(self.dose(x))

    def value_grad(self, x: np.ndarray) -> tuple[float, np.ndarray]:
        f, _, gd = self.local.evaluate(self.dose(x))
        return f, self.rmatvec(gd)

    def hessp(self, x: np.ndarray, v: np.ndarray) -> np.ndarray:
        h = self.local.hess_diag(self.dose(x))
        return self.rmatvec(h * self.matvec(v))

    def hessian(self, x: np.ndarray, d: np.ndarray | None = None) -> np.ndarray:
        """Dense generalised Hessian ``A^T diag(h) A`` (m, m), from the active rows only.

        The last Hessian is kept with its ``h``; the next call adds only the rows whose ``h``
        changed (near convergence a handful), ``H += A_c^T diag(dh) A_c``. Returns a copy.
        """
        d = self.dose(x) if d is None else d
        h = self.local.hess_diag(d)
        if self._h is None:
            rows = np.flatnonzero(h != 0.0)
            dh = h[rows]
            self._H = np.zeros((self.n, self.n))
        else:
            rows = np.flatnonzero(h != self._h)
            dh = h[rows] - self._h[rows]
        if rows.size:
            ptr, idx, data = self._csr
            _gram_upper(ptr, idx, data, rows, dh, self._H)
        self._h = h
        H = np.triu(self._H)
        H += H.T
        H[np.diag_indices_from(H)] *= 0.5
        return H

    def line(self, d: np.ndarray, u: np.ndarray, alpha: float) -> tuple[float, float, float]:
        """Value, first and second derivative of ``alpha -> F(d + alpha u)`` at ``alpha``."""
        da = d + alpha * u
        f, _, gd = self.local.evaluate(da)
        h = self.local.hess_diag(da)
        return f, float(gd @ u), float(u @ (h * u))


class ProximalTerm:
    """``(weight / 2) ||x - center||^2``: a trust region around the layer's planned weights,
    in the interface of :class:`LayerProblem` (its "dose" is the weight vector itself).

    Parameters
    ----------
    center : (m,) float64
        The weights the layer had before the re-optimization, MU.
    weight : float
        Curvature of the penalty, objective units per MU^2.
    """

    def __init__(self, center: np.ndarray, weight: float):
        self.center = np.asarray(center, dtype=np.float64).copy()
        self.weight = float(weight)
        self.n = self.center.size
        self.local = self  # the solvers call ``problem.local.evaluate``

    def evaluate(self, d: np.ndarray, grad: bool = True):
        r = d - self.center
        f = 0.5 * self.weight * float(r @ r)
        return f, np.array([f]), self.weight * r

    def dose(self, x: np.ndarray) -> np.ndarray:
        return np.array(x, dtype=np.float64)

    def matvec(self, v: np.ndarray) -> np.ndarray:
        return np.array(v, dtype=np.float64)

    def rmatvec(self, r: np.ndarray) -> np.ndarray:
        return np.array(r, dtype=np.float64)

    def hessian(self, x: np.ndarray, d: np.ndarray | None = None) -> np.ndarray:
        return self.weight * np.eye(self.n)

    def line(self, d: np.ndarray, u: np.ndarray, alpha: float) -> tuple[float, float, float]:
        r = d + alpha * u - self.center
        return (0.5 * self.weight * float(r @ r), self.weight * float(u @ r),
                self.weight * float(u @ u))

    def value_grad(self, x: np.ndarray) -> tuple[float, np.ndarray]:
        f, _, g = self.evaluate(self.dose(x))
        return f, g


class LayerProblemSum:
    """``sum_j w_j f_j(x)`` over problems in the interface of :class:`LayerProblem`, for the
    IPAO ablations (issue 15): the next layer robust to its spots falling one phase early or
    late (one :class:`LayerProblem` per phase assignment), and a trust region around the
    planned weights (:class:`ProximalTerm`). The chain rule stays in each part; the parts'
    "doses" are concatenated.

    Parameters
    ----------
    parts : list of (weight, problem)
        Weights > 0; every problem over the same m weights.
    """

    def __init__(self, parts: list):
        self.parts = [(float(w), p) for w, p in parts if w > 0.0]
        if not self.parts:
            raise ValueError("LayerProblemSum needs at least one part with weight > 0")
        self.n = self.parts[0][1].n
        if any(p.n != self.n for _, p in self.parts):
            raise ValueError("every part of a LayerProblemSum must have the same weights")
        self.rows = None
        self.layer_dose0 = None
        self.local = self
        sizes = [p.matvec(np.zeros(self.n)).size for _, p in self.parts]
        self._cuts = np.cumsum(sizes)[:-1]

    def _split(self, d: np.ndarray) -> list[np.ndarray]:
        return np.split(d, self._cuts) if len(self.parts) > 1 else [d]

    def dose(self, x: np.ndarray) -> np.ndarray:
        return np.concatenate([p.dose(x) for _, p in self.parts])

    def matvec(self, v: np.ndarray) -> np.ndarray:
        return np.concatenate([p.matvec(v) for _, p in self.parts])

    def evaluate(self, d: np.ndarray, grad: bool = True):
        f, terms, grads = 0.0, [], []
        for (w, p), dj in zip(self.parts, self._split(d), strict=True):
            fj, tj, gj = p.local.evaluate(dj)
            f += w * fj
            terms.append(w * np.atleast_1d(tj))
            grads.append(w * gj)
        return f, np.concatenate(terms), np.concatenate(grads)

    def rmatvec(self, r: np.ndarray) -> np.ndarray:
        out = np.zeros(self.n)
        for (_, p), rj in zip(self.parts, self._split(r), strict=True):
            out += p.rmatvec(rj)
        return out

    def hessian(self, x: np.ndarray, d: np.ndarray | None = None) -> np.ndarray:
        d = self.dose(x) if d is None else d
        H = np.zeros((self.n, self.n))
        for (w, p), dj in zip(self.parts, self._split(d), strict=True):
            H += w * p.hessian(x, dj)
        return H

    def line(self, d: np.ndarray, u: np.ndarray, alpha: float) -> tuple[float, float, float]:
        f = s = c = 0.0
        for (w, p), dj, uj in zip(self.parts, self._split(d), self._split(u), strict=True):
            fj, sj, cj = p.line(dj, uj, alpha)
            f, s, c = f + w * fj, s + w * sj, c + w * cj
        return f, s, c

    def value(self, x: np.ndarray) -> float:
        return self.evaluate(self.dose(x))[0]

    def value_grad(self, x: np.ndarray) -> tuple[float, np.ndarray]:
        f, _, gd = self.evaluate(self.dose(x))
        return f, self.rmatvec(gd)
