"""RayStation-style objective terms, in dose space (docs/method.md §6).

Every term is a one-sided quadratic penalty, a volume-weighted mean over its ROI:

    f_r(d) = w_r * sum_{i in V_r} c_i * max(0, s_r (d_i - D_r))^2,    c_i = v_i / sum_{j in V_r} v_j

with ``s_r = +1`` for a maximum-dose term and ``-1`` for a minimum-dose term, ``D_r`` the dose
level (Gy), ``w_r`` the weight and ``v_i`` the voxel volume. Its gradient in dose space is
``2 w_r c_i s_r max(0, s_r (d_i - D_r))`` and its (generalised) Hessian in dose space is diagonal
and piecewise constant, ``2 w_r c_i`` where the term is active and 0 elsewhere; both are exact
wherever the active set does not change, so a Newton model of a term is exact on a piece.

The chain rule through the dose-influence matrices is *not* here: it lives once, in
:mod:`ipao.optimize.problem`. Everything works on a dose vector ``d`` of shape (n_vox,) float64
(or, after :meth:`ObjectiveSet.restrict`, on the sub-vector of the rows a small problem touches).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ..core.config import Objective
from ..core.errors import IpaoError


@dataclass(frozen=True)
class _Term:
    """One objective term on rows ``rows`` of a dose vector.

    Attributes
    ----------
    name : str
        Display name, for example ``"CTV min 2.0"``.
    rows : (n,) int64
        Row indices into the dose vector this term sees.
    coef : (n,) float64
        ``w_r * c_i`` (weight times normalised voxel volume) of each row.
    level : float
        Dose level D_r, Gy.
    robust : bool
        Part of the robust (worst-case) objective in 4DRO / IPRO.
    """

    name: str
    rows: np.ndarray
    coef: np.ndarray
    level: float
    robust: bool

    sign = 0.0  # +1 max-dose, -1 min-dose (set by subclasses)

    def residual(self, d: np.ndarray) -> np.ndarray:
        """Signed violation ``s * max(0, s (d_i - D))`` on this term's rows."""
        r = d[self.rows] - self.level
        return np.maximum(r, 0.0) if self.sign > 0 else np.minimum(r, 0.0)

    def value(self, d: np.ndarray) -> float:
        r = self.residual(d)
        return float(np.dot(self.coef, r * r))

    def value_grad(self, d: np.ndarray, grad: np.ndarray) -> float:
        """Value; adds the gradient wrt dose into ``grad`` (same shape as ``d``)."""
        r = self.residual(d)
        cr = self.coef * r
        grad[self.rows] += 2.0 * cr
        return float(np.dot(cr, r))

    def hess_diag(self, d: np.ndarray, out: np.ndarray) -> None:
        """Adds the diagonal of the dose-space Hessian (piecewise constant) into ``out``.

        A row exactly at the dose level counts as active (the one-sided choice that makes the
        Newton model exact on the side the iterate is moving to when it enters the active set).
        """
        r = d[self.rows] - self.level
        active = r >= 0.0 if self.sign > 0 else r <= 0.0
        out[self.rows] += np.where(active, 2.0 * self.coef, 0.0)

    def restricted(self, local_of_global: np.ndarray) -> tuple[_Term, np.ndarray]:
        """The term on the rows present in a sub-vector, and the mask of rows left out.

        ``local_of_global[i]`` is the local index of global row i, or -1 when absent.
        """
        loc = local_of_global[self.rows]
        keep = loc >= 0
        sub = type(self)(self.name, loc[keep].astype(np.int64), self.coef[keep], self.level,
                         self.robust)
        return sub, ~keep


class MinDose(_Term):
    """Minimum-dose term: penalises ``d_i < D`` (underdose)."""

    sign = -1.0


class MaxDose(_Term):
    """Maximum-dose term: penalises ``d_i > D`` (overdose)."""

    sign = 1.0


NORMALIZATIONS = ("mean", "sum")


def make_term(obj: Objective, rows: np.ndarray, voxel_volume: np.ndarray,
              normalization: str = "mean") -> _Term:
    """Build the term of one configured objective on ROI rows ``rows``.

    ``normalization``: ``"mean"`` (docs/method.md §6: a volume-weighted mean over the ROI,
    coefficients ``w v_i / sum_ROI v``) or ``"sum"`` (the source's words, a sum over the ROI's
    voxels, each weighted by its volume relative to a whole voxel: ``w v_i / v_voxel``), which
    weights large ROIs up by their voxel count.
    """
    rows = np.asarray(rows, dtype=np.int64)
    if rows.size == 0:
        raise IpaoError(f"objective on ROI '{obj.roi}': the ROI is empty")
    if normalization not in NORMALIZATIONS:
        raise IpaoError(f"unknown objective normalization '{normalization}' "
                        f"(known: {', '.join(NORMALIZATIONS)})")
    volume = np.asarray(voxel_volume, dtype=np.float64)
    v = volume[rows]
    coef = obj.weight * v / (v.sum() if normalization == "mean" else float(volume.max()))
    cls = MinDose if obj.kind == "min" else MaxDose
    name = f"{obj.roi} {obj.kind} {obj.dose_gy:g}"
    return cls(name, rows, coef, float(obj.dose_gy), bool(obj.robust))


class ObjectiveSet:
    """A sum of objective terms on one dose vector.

    Parameters
    ----------
    terms : sequence of terms (:class:`MinDose`, :class:`MaxDose`)
    n_vox : int
        Length of the dose vectors it is evaluated on.
    offsets : (n_terms,) float, optional
        Constant value added to each term (the contribution of rows cut away by
        :meth:`restrict`); zero by default.
    """

    def __init__(self, terms: Sequence[_Term], n_vox: int, offsets: np.ndarray | None = None):
        self.terms = list(terms)
        self.n_vox = int(n_vox)
        self.offsets = (np.zeros(len(self.terms)) if offsets is None
                        else np.asarray(offsets, dtype=np.float64))

    # ---- construction ----------------------------------------------------------------------

    @classmethod
    def from_config(cls, objectives: Sequence[Objective], rois: dict[str, np.ndarray],
                    voxel_volume: np.ndarray, normalization: str = "mean") -> ObjectiveSet:
        """Terms of ``ExperimentConfig.objectives`` on ``SpotData.rois`` (v_i = voxel volume)."""
        terms = []
        for obj in objectives:
            if obj.roi not in rois:
                raise IpaoError(f"objective on ROI '{obj.roi}': the spot data have no such ROI "
                                f"(have: {', '.join(sorted(rois))})")
            terms.append(make_term(obj, rois[obj.roi], voxel_volume, normalization))
        return cls(terms, np.asarray(voxel_volume).size)

    @classmethod
    def from_spot_data(cls, cfg, data) -> ObjectiveSet:
        """Shortcut: ``from_config(cfg.objectives, data.rois, data.voxel_volume, normalization)``."""
        return cls.from_config(cfg.objectives, data.rois, data.voxel_volume,
                               cfg.objective_normalization)

    def subset(self, robust: bool | None) -> ObjectiveSet:
        """Only the robust (``True``) or the non-robust (``False``) terms; ``None``: all."""
        keep = [i for i, t in enumerate(self.terms) if robust is None or t.robust == robust]
        return ObjectiveSet([self.terms[i] for i in keep], self.n_vox, self.offsets[keep])

    def expectation(self, n_scenarios: int) -> ObjectiveSet:
        """The mean of this objective over ``n_scenarios`` dose vectors laid end to end
        (rows ``k * n_vox ..`` are scenario k's, as :class:`ipao.dose.scenario_stack.
        ScenarioStack` gives them): every term repeated once per scenario on that
        scenario's rows with its coefficients divided by the count. Its value, gradient and
        Hessian on the stacked dose are those of ``mean_k f(d_k)``; with one scenario it is this
        objective."""
        k_all = int(n_scenarios)
        if k_all < 1:
            raise ValueError("n_scenarios must be >= 1")
        if k_all == 1:
            return self
        terms = [dataclasses.replace(t, rows=t.rows + k * self.n_vox, coef=t.coef / k_all)
                 for k in range(k_all) for t in self.terms]
        offsets = np.concatenate([self.offsets / k_all] * k_all)
        return ObjectiveSet(terms, k_all * self.n_vox, offsets)

    def restrict(self, rows: np.ndarray, d_full: np.ndarray) -> ObjectiveSet:
        """The same objective on the sub-vector ``d_full[rows]`` with the rest held fixed.

        Rows outside ``rows`` contribute a constant (computed from ``d_full``) that is kept as
        the term offsets, so values stay those of the full objective; gradients and Hessians
        are those of the full objective restricted to ``rows``.
        """
        rows = np.asarray(rows, dtype=np.int64)
        local = np.full(self.n_vox, -1, dtype=np.int64)
        local[rows] = np.arange(rows.size)
        terms, offsets = [], []
        for t, off in zip(self.terms, self.offsets, strict=True):
            sub, left_out = t.restricted(local)
            r = t.residual(d_full)[left_out]
            offsets.append(off + float(np.dot(t.coef[left_out], r * r)))
            terms.append(sub)
        return ObjectiveSet(terms, rows.size, np.array(offsets))

    # ---- evaluation ------------------------------------------------------------------------

    @property
    def names(self) -> list[str]:
        return [t.name for t in self.terms]

    @property
    def robust_mask(self) -> np.ndarray:
        return np.array([t.robust for t in self.terms], dtype=bool)

    def __len__(self) -> int:
        return len(self.terms)

    def term_values(self, d: np.ndarray) -> np.ndarray:
        """Value of every term, (n_terms,) float64."""
        d = np.asarray(d, dtype=np.float64)
        return np.array([t.value(d) for t in self.terms]) + self.offsets

    def value(self, d: np.ndarray) -> float:
        return float(self.term_values(d).sum())

    def evaluate(self, d: np.ndarray, grad: bool = True
                 ) -> tuple[float, np.ndarray, np.ndarray | None]:
        """Total, per-term values and the gradient wrt dose.

        Returns
        -------
        total : float
        per_term : (n_terms,) float64
        grad : (n_vox,) float64 or None
        """
        d = np.asarray(d, dtype=np.float64)
        if not grad:
            vals = self.term_values(d)
            return float(vals.sum()), vals, None
        g = np.zeros(d.shape)
        vals = np.array([t.value_grad(d, g) for t in self.terms]) + self.offsets
        return float(vals.sum()), vals, g

    def hess_diag(self, d: np.ndarray) -> np.ndarray:
        """Diagonal of the (generalised) Hessian wrt dose, (n_vox,) float64, piecewise constant."""
        d = np.asarray(d, dtype=np.float64)
        h = np.zeros(d.shape)
        for t in self.terms:
            t.hess_diag(d, h)
        return h
