"""Delivery of a plan in one breathing scenario: non-adaptive replay and the IPAO controller.

method.md sections 3, 4 and 6. Spot k starts at ``t_k`` (delivery-time model, from the weights as
they are delivered), is delivered in the true phase ``s(t_k)`` of the scenario, and adds
``p_k^{s(t_k)} x_k`` to the dose on the reference phase.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from ipao.config import ExperimentConfig, TimingModel
from ipao.delivery import (
    dose_rate_ms_per_mu,
    field_durations_ms,
    field_end_ms,
    layer_slices,
    spot_start_times,
)
from ipao.dose_products import PhaseStack
from ipao.motion import BreathingScenario, Predictor
from ipao.store import SpotTable


@dataclass
class Delivery:
    """What happened when a plan was delivered in one scenario.

    Attributes
    ----------
    dose : (n_vox,) float64
        Accumulated dose on the reference phase, Gy.
    weights : (n_spots,) float64
        Weights as delivered, MU.
    start_ms : (n_spots,) float64
        True spot start times, ms since the start of each spot's field.
    phases : (n_spots,) int8
        True phase of every spot.
    field_duration_ms : (n_fields,) float64
        Time from the first spot's start to the end of the last spot's irradiation, per field.
    layers : dict of arrays or None
        IPAO only: per re-optimization point, ``layer``, ``objective``, ``iterations``,
        ``predicted_correct`` (fraction of the layer's spots whose predicted phase is the phase
        they were delivered in, with the re-optimized weights' timing), ``signal_correct`` (the
        same at the times the controller planned with: the predictor's own accuracy),
        ``solve_ms`` (wall time; not reproducible, kept apart from the results).
    """

    dose: np.ndarray
    weights: np.ndarray
    start_ms: np.ndarray
    phases: np.ndarray
    field_duration_ms: np.ndarray
    layers: dict[str, np.ndarray] | None = None

    @property
    def delivery_time_s(self) -> float:
        """Total beam delivery time over all fields, s (fields' own durations added)."""
        return float(self.field_duration_ms.sum() / 1000.0)


def planned_field_durations(spots: SpotTable, weights: np.ndarray, timing: TimingModel) -> np.ndarray:
    """Field durations of a plan, ms (they do not depend on the breathing)."""
    return field_durations_ms(weights, spots.field, spots.layer, spots.y_cm, spots.z_cm, timing)


def scenario_cover_ms(spots: SpotTable, plans: list[np.ndarray], timing: TimingModel) -> np.ndarray:
    """Signal length to sample per field so that any of ``plans`` (and IPAO's re-optimized
    versions of them) fits: twice the longest planned duration plus 30 s."""
    longest = np.max([planned_field_durations(spots, w, timing) for w in plans], axis=0)
    return 2.0 * longest + 30000.0


def replay(stack: PhaseStack, spots: SpotTable, weights: np.ndarray, scenario: BreathingScenario,
           timing: TimingModel) -> Delivery:
    """Deliver a fixed plan in a scenario; the 4D dose on the reference phase."""
    w = np.asarray(weights, dtype=np.float64)
    start = spot_start_times(w, spots.field, spots.layer, spots.y_cm, spots.z_cm, timing)
    phases = scenario.phase_at(spots.field, start)
    dose = stack.dose(phases, w)
    return Delivery(dose, w, start, phases, field_end_ms(start, w, spots.field, timing))


@dataclass
class IpaoSettings:
    """How the IPAO controller solves each layer problem."""

    solver: str = "newton"
    max_iter: int | None = 20  # the source study's 20 iterations; None = to tolerance
    rtol: float = 1e-9
    lower: float = 0.02
    predictor: Predictor | None = None
    incremental: bool = True  # update the predicted rest dose, not recompute it (same result)
    record_problems: bool = False
    problems: list = field(default_factory=list)


def run_ipao(stack: PhaseStack, spots: SpotTable, objset, planned: np.ndarray,
             scenario: BreathingScenario, timing: TimingModel, settings: IpaoSettings) -> Delivery:
    """Deliver with per-layer re-optimization (the IPAO receding-horizon controller).

    At each re-optimization point (after the last spot of a layer, before the next) the
    controller: takes the current weights x0; computes spot times t(x0) from the true time now;
    predicts the phases of all remaining spots; forms the dose delivered so far (true phases,
    weights as delivered) plus the predicted dose of the spots beyond the next layer; minimizes
    the full objective over the next layer's weights, x >= l, from x0; then the layer is
    delivered with the new weights at true times and in true phases. The first layer is
    delivered as planned.

    Parameters
    ----------
    stack : PhaseStack
    spots : SpotTable
    objset : ObjectiveSet
        The plan's objective (all terms, on the total dose).
    planned : (n_spots,) float64
        Starting weights (4DRO), MU.
    scenario : BreathingScenario
        The true breathing.
    timing : TimingModel
    settings : IpaoSettings
        Solver, iteration budget, minimum weight and the predictor.
    """
    from ipao.optimize.layer import solve_layer

    predictor = settings.predictor
    x = np.array(planned, dtype=np.float64)
    n = x.size
    start = np.zeros(n)
    phases = np.zeros(n, dtype=np.int8)
    delivered = np.zeros(stack.n_vox)
    slices = layer_slices(spots.layer)
    field_end = np.zeros(spots.n_fields)
    rec = {k: [] for k in ("layer", "objective", "iterations", "predicted_correct",
                           "signal_correct", "solve_ms")}
    t_next = 0.0  # start time of the next layer's first spot in its field
    predicted_dose = None
    predicted_phase = None
    for li, sl in enumerate(slices):
        f = int(spots.field[sl.start])
        if li > 0 and spots.field[sl.start] != spots.field[sl.start - 1]:
            t_next = 0.0  # a new field starts at a fresh cycle
        if li > 0:
            # the controller's view: now = end of the last delivered spot's irradiation
            prev = sl.start - 1
            same_field = int(spots.field[prev]) == f
            now = (start[prev] + dose_rate_ms_per_mu(x[prev:prev + 1], timing)[0] * x[prev]) \
                if same_field else 0.0
            rest = np.arange(sl.start, n)
            t_pred = _times_from(spots, x, rest, t_next, timing)
            s_pred = predictor.predict(scenario, f, now, spots.field[rest], t_pred, field_end)
            m = sl.stop - sl.start
            layer_idx = np.arange(sl.start, sl.stop)
            if settings.incremental:
                # keep the predicted dose of all undelivered spots and update only the spots
                # whose predicted phase changed since the last re-optimization point
                if predicted_dose is None:
                    predicted_phase = np.full(n, -1, dtype=np.int8)
                    predicted_dose = stack.dose(s_pred, x[rest], spots=rest)
                else:
                    old = predicted_phase[rest]
                    moved = np.flatnonzero(old != s_pred)
                    if moved.size:
                        idx = rest[moved]
                        stack.dose(old[moved], -x[idx], spots=idx, out=predicted_dose)
                        stack.dose(s_pred[moved], x[idx], spots=idx, out=predicted_dose)
                predicted_phase[rest] = s_pred
                constant = delivered + predicted_dose
                stack.dose(s_pred[:m], -x[sl], spots=layer_idx, out=constant)
                # the layer leaves the prediction: it is delivered next
                stack.dose(s_pred[:m], -x[sl], spots=layer_idx, out=predicted_dose)
            else:
                constant = delivered.copy()  # dose delivered so far + predicted dose beyond the layer
                if rest.size > m:
                    stack.dose(s_pred[m:], x[rest[m:]], spots=rest[m:], out=constant)
            t0 = time.perf_counter()
            res = solve_layer(objset, constant, stack, layer_idx, s_pred[:m], x[sl], settings.lower,
                              method=settings.solver, max_iter=settings.max_iter, rtol=settings.rtol)
            wall = time.perf_counter() - t0
            if settings.record_problems:
                settings.problems.append((constant, layer_idx, s_pred[:m].copy(), x[sl].copy()))
            x[sl] = np.maximum(res.x, settings.lower)
            predicted_layer = s_pred[:m]
            # the predictor alone: its phases against the true ones at the same (planned) times
            signal_right = float(np.mean(scenario.phase_at(spots.field[sl], t_pred[:m]) == predicted_layer))
        # deliver layer li with the current weights at true times and true phases
        idx = np.arange(sl.start, sl.stop)
        start[sl] = _times_from(spots, x, idx, t_next, timing)
        phases[sl] = scenario.phase_at(spots.field[sl], start[sl])
        stack.dose(phases[sl], x[sl], spots=idx, out=delivered)
        if li > 0:
            rec["layer"].append(li)
            rec["objective"].append(res.objective)
            rec["iterations"].append(res.iterations)
            rec["predicted_correct"].append(float(np.mean(predicted_layer == phases[sl])))
            rec["signal_correct"].append(signal_right)
            rec["solve_ms"].append(1000.0 * wall)
        last = sl.stop - 1
        end_last = start[last] + dose_rate_ms_per_mu(x[last:last + 1], timing)[0] * x[last]
        field_end[f] = end_last
        t_next = end_last + timing.energy_switch_ms
    layers = {k: np.asarray(v) for k, v in rec.items()}
    return Delivery(delivered, x, start, phases, field_end_ms(start, x, spots.field, timing), layers)


def _times_from(spots: SpotTable, x: np.ndarray, idx: np.ndarray, t_first: float,
                timing: TimingModel) -> np.ndarray:
    """Start times of spots ``idx`` (contiguous, delivery order) from weights ``x``.

    The first spot of ``idx`` starts at ``t_first`` (ms in its field); spots of later fields
    start their own clock at 0.
    """
    field = spots.field[idx]
    t = spot_start_times(x[idx], field, spots.layer[idx], spots.y_cm[idx], spots.z_cm[idx], timing)
    t[field == field[0]] += t_first
    return t


def experiment_ipao_settings(cfg: ExperimentConfig, predictor: Predictor, solver: str = "newton",
                             budget: str = "study") -> IpaoSettings:
    """IPAO settings from the experiment configuration."""
    max_iter = cfg.budgets.ipao_layer_iterations if budget == "study" else None
    return IpaoSettings(solver=solver, max_iter=max_iter, lower=cfg.min_spot_weight_mu,
                        predictor=predictor)
