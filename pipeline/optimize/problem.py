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
non-robust terms on one designated nominal scenario. The IPAO re-optimization problem (some
spots' weights, the rest of the dose constant, the spots' columns extracted once on the rows they
touch) is :class:`ipao.optimize.layer_problem.LayerProblem`.

All products go through :class:`ipao.dose_products.PhaseStack` (float32 storage, float64
accumulation). Gradients are ``g = P_mixed^T grad_d`` with ``P_mixed`` never built.
"""

from __future__ import annotations

import os

import numba
import numpy as np

from ..dose.products import PhaseStack
from .objectives import ObjectiveSet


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

