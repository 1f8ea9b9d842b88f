"""What the IPAO controller holds constant at a re-optimization point: the rest dose models.

The re-optimized spots (the horizon) see a constant dose: what was delivered plus a model of
what the spots beyond the horizon will deliver (docs/method.md §7.5, §7.5.1). One model per
class, each with the same two calls, so that the controller (:func:`ipao.optimize.ipao.run_ipao`)
composes them instead of branching:

* :class:`IncrementalPredictedRest` — the study's: every undelivered spot in its predicted
  phase, kept between points and updated only where a predicted phase changed; the constant it
  gives still includes the next layer (the layer solve takes it out on its own rows);
* :class:`PredictedRest` — the spots beyond the horizon in their predicted phases, recomputed;
* :class:`OccupancyRest` — their expected dose over the phases, weighted by the phase
  occupancy (far-ahead phase predictions are close to random), kept and updated as spots enter
  the horizon.
"""

from __future__ import annotations

import numpy as np

from ..dose.products import PhaseStack


def occupancy_dose(stack: PhaseStack, weights: np.ndarray, columns: np.ndarray,
                   occupancy: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """``out += sum_s occupancy_s sum_k p_k^s weights_k`` over the stack's ``columns``: the
    phase-averaged dose, Gy."""
    if out is None:
        out = np.zeros(stack.n_vox)
    for s, share in enumerate(occupancy):
        if share > 0.0:
            stack.dose(s, share * weights, spots=columns, out=out)
    return out


class PredictedRest:
    """The spots beyond the horizon in their predicted phases, at their current weights.

    Parameters
    ----------
    stack : PhaseStack
    g : (n,) int
        Stack column of each delivered spot.
    """

    layer_in_constant = False

    def __init__(self, stack: PhaseStack, g: np.ndarray):
        self.stack, self.g = stack, g

    def constant(self, delivered: np.ndarray, x: np.ndarray, rest: np.ndarray,
                 s_pred: np.ndarray, plan_idx: np.ndarray) -> np.ndarray:
        """Delivered dose plus the rest dose, (n_vox,) Gy. ``rest``: the undelivered spots
        (delivery order), ``s_pred`` their predicted phases, ``plan_idx`` the horizon (the
        first ``plan_idx.size`` of ``rest``)."""
        h = plan_idx.size
        beyond = rest[h:]
        constant = delivered.copy()
        if beyond.size:
            self.stack.dose(s_pred[h:], x[beyond], spots=self.g[beyond], out=constant)
        return constant

    def after_solve(self, res, x: np.ndarray, layer: slice, layer_phases: np.ndarray) -> None:
        """Called after the solve, before the new weights are stored (nothing to keep here)."""


class IncrementalPredictedRest(PredictedRest):
    """The study's rest dose: every undelivered spot in its predicted phase, updated only where
    a predicted phase changed since the last point (the same dose as recomputing it). The
    constant includes the next layer at its current weights (``layer_in_constant``)."""

    layer_in_constant = True

    def __init__(self, stack: PhaseStack, g: np.ndarray):
        super().__init__(stack, g)
        self.dose: np.ndarray | None = None
        self.phase: np.ndarray | None = None

    def constant(self, delivered, x, rest, s_pred, plan_idx):
        st, g = self.stack, self.g
        if self.dose is None:
            self.phase = np.full(x.size, -1, dtype=np.int8)
            self.dose = st.dose(s_pred, x[rest], spots=g[rest])
        else:
            old = self.phase[rest]
            moved = np.flatnonzero(old != s_pred)
            if moved.size:
                idx = rest[moved]
                st.dose(old[moved], -x[idx], spots=g[idx], out=self.dose)
                st.dose(s_pred[moved], x[idx], spots=g[idx], out=self.dose)
        self.phase[rest] = s_pred
        # still includes the layer at x[layer]: solve_layer takes it out on its own rows
        return delivered + self.dose

    def after_solve(self, res, x, layer, layer_phases):
        # the layer leaves the prediction: it is delivered next
        if res.layer_dose0 is not None:
            self.dose[res.rows] -= res.layer_dose0
        else:
            idx = np.arange(layer.start, layer.stop)
            self.stack.dose(layer_phases, -x[layer], spots=self.g[idx], out=self.dose)


class OccupancyRest(PredictedRest):
    """The spots beyond the horizon as their expected dose over the phases (``occupancy``,
    (n_phases,), the fraction of breathing time in each), kept and updated as spots enter the
    horizon (beyond it, weights never change)."""

    def __init__(self, stack: PhaseStack, g: np.ndarray, occupancy: np.ndarray):
        super().__init__(stack, g)
        self.occupancy = occupancy
        self.dose: np.ndarray | None = None
        self.counted_from = 0  # first spot still counted in the expected rest dose

    def constant(self, delivered, x, rest, s_pred, plan_idx):
        st, g = self.stack, self.g
        first, stop = int(rest[0]), int(plan_idx[-1]) + 1
        if self.dose is None:
            every = np.arange(first, x.size)
            self.dose = occupancy_dose(st, x[every], g[every], self.occupancy)
        # spots entering the horizon leave the expected rest dose, at the weights they were
        # added with
        entering = np.arange(max(first, self.counted_from), stop)
        if entering.size:
            occupancy_dose(st, -x[entering], g[entering], self.occupancy, out=self.dose)
            self.counted_from = stop
        return delivered + self.dose
