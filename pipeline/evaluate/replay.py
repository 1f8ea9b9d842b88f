"""Delivery of a fixed plan in one breathing scenario (docs/method.md §4 and §5).

Spot k starts at ``t_k`` (delivery-time model, from the weights as they are delivered), is
delivered in the true phase ``s(t_k)`` of the scenario, and adds ``p_k^{s(t_k)} x_k`` to the dose
on the reference phase. The adaptive delivery (IPAO) is :func:`ipao.optimize.ipao.run_ipao`.
"""

from __future__ import annotations

import numpy as np

from ..core.config import DeliveryTimeModel
from ..core.store import SpotTable
from ..dose.products import PhaseStack
from ..model.delivery import Delivery, SpotTiming, field_end_ms, spot_start_times
from ..model.motion import BreathingScenario


def replay(stack: PhaseStack, spots: SpotTable, weights: np.ndarray, scenario: BreathingScenario,
           timing: DeliveryTimeModel, plan_spots: np.ndarray | None = None,
           true: SpotTiming | None = None) -> Delivery:
    """Deliver a fixed plan in a scenario; the 4D dose on the reference phase.

    ``plan_spots`` (sorted indices, spot filtering, docs/method.md §7.1.1): only these spots are
    delivered and timed (the others have weight 0, start time NaN and phase -1 in the record).
    Default: every spot. ``true``: the scenario's true delivery timing of every spot of
    ``spots`` (docs/method.md §5.1); default the nominal model.
    """
    w = np.asarray(weights, dtype=np.float64)
    if plan_spots is None:
        start = spot_start_times(w, spots.field, spots.layer, spots.y_cm, spots.z_cm, timing, true)
        phases = scenario.phase_at(spots.field, start)
        dose = stack.dose(phases, w)
        return Delivery(dose, w, start, phases, field_end_ms(start, w, spots.field, timing, true))
    g = np.asarray(plan_spots, dtype=np.int64)
    f = spots.field[g]
    true_g = None if true is None else true.take(g)
    t = spot_start_times(w[g], f, spots.layer[g], spots.y_cm[g], spots.z_cm[g], timing, true_g)
    ph = scenario.phase_at(f, t)
    dose = stack.dose(ph, w[g], spots=g)
    start = np.full(w.size, np.nan)
    start[g] = t
    phases = np.full(w.size, -1, dtype=np.int8)
    phases[g] = ph
    n_fields = int(spots.field.max()) + 1
    ends = np.zeros(n_fields)
    ends[: int(f.max()) + 1] = field_end_ms(t, w[g], f, timing, true_g)
    return Delivery(dose, w, start, phases, ends)
