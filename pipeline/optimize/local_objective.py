"""An objective restricted to a problem's rows, for the fused numba kernels of small problems.

The terms of :mod:`ipao.optimize.objectives` are separable per voxel, so a problem that moves
the dose on a few rows only needs those rows' (term, coefficient) entries plus a per-term
constant for every other row. :class:`VoxelTerms` stores an objective per voxel (built once);
:class:`LocalObjective` is its restriction to one problem's rows, evaluated (value, gradient and
Hessian diagonal in dose space) in one fused pass.
"""

from __future__ import annotations

import numba
import numpy as np

from .objectives import ObjectiveSet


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

