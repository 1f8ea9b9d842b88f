"""Spot delivery order and the Pfeiler et al. (2018) delivery-time model (docs/method.md §5).

Spots are delivered field by field; within a field energy layer by energy layer from the highest
energy down; within a layer along a serpentine raster whose rows run along the fast scanning
direction y. Times between spot starts:

    t_{k+1} = t_k + alpha(x_k) x_k + beta_k + gamma_k

beta_k (lateral scanning from spot k to spot k+1) applies between all consecutive spots of a
field, at layer ends too (the magnets move to the next layer's first spot); gamma_k (energy
switch) is added on top after the last spot of a layer (docs/method.md §5). Only the spots a plan
delivers are in the sequence: a spot that spot filtering removed takes no time, and beta is the
move from one delivered spot to the next (:func:`ipao.optimize.common.restrict_to_spots`).

Each field starts at t = 0 of its own breathing signal (a fresh cycle start), so start times are
returned relative to the start of the spot's field.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..core.config import DeliveryTimeModel, stream_key
from .motion import truncated_normal

#: Spots whose z differ by less than this (cm) are one raster row.
ROW_TOLERANCE_CM = 1e-3


def delivery_order(field: np.ndarray, energy_mev: np.ndarray, y_cm: np.ndarray,
                   z_cm: np.ndarray) -> np.ndarray:
    """Permutation that puts spots in delivery order.

    Parameters
    ----------
    field : (n,) int
        Field (beam) index of each spot; fields are delivered in increasing index.
    energy_mev : (n,) float
        Spot energy; layers are delivered from the highest energy down.
    y_cm, z_cm : (n,) float
        Beam's-eye-view position; rows of constant z are scanned along y, in increasing z,
        alternating direction from row to row (serpentine), starting with increasing y in every
        layer.

    Returns
    -------
    order : (n,) int64
        ``spots[order]`` is in delivery order.
    """
    field = np.asarray(field)
    energy = np.asarray(energy_mev, dtype=float)
    y = np.asarray(y_cm, dtype=float)
    z = np.asarray(z_cm, dtype=float)
    row = np.round(z / ROW_TOLERANCE_CM).astype(np.int64)
    # rank rows within each (field, energy) layer so the serpentine direction alternates per row
    layer_key = np.lexsort((-energy, field))
    order = np.empty(0, dtype=np.int64)
    pieces = []
    fe = np.stack([field[layer_key], energy[layer_key]], axis=1)
    boundaries = np.flatnonzero(np.any(np.diff(fe, axis=0) != 0, axis=1)) + 1
    for members in np.split(layer_key, boundaries):
        rows = row[members]
        unique_rows = np.unique(rows)
        rank = np.searchsorted(unique_rows, rows)
        direction = np.where(rank % 2 == 0, 1.0, -1.0)
        sub = np.lexsort((direction * y[members], rank))
        pieces.append(members[sub])
    if pieces:
        order = np.concatenate(pieces)
    return order


def layer_ends(layer: np.ndarray) -> np.ndarray:
    """Boolean (n,) mask of spots that are the last of their energy layer."""
    layer = np.asarray(layer)
    end = np.ones(layer.shape, dtype=bool)
    end[:-1] = layer[1:] != layer[:-1]
    return end


def layer_slices(layer: np.ndarray) -> list[slice]:
    """Contiguous ``slice`` of spot indices of every energy layer, in delivery order."""
    layer = np.asarray(layer)
    starts = np.flatnonzero(np.r_[True, layer[1:] != layer[:-1]])
    stops = np.r_[starts[1:], layer.size]
    return [slice(int(a), int(b)) for a, b in zip(starts, stops, strict=True)]


def dose_rate_ms_per_mu(weights: np.ndarray, timing: DeliveryTimeModel) -> np.ndarray:
    """alpha(x) = a / (x + b)^c + d, ms per MU, for weights x in MU."""
    x = np.asarray(weights, dtype=float)
    return timing.dose_rate_a / (x + timing.dose_rate_b) ** timing.dose_rate_c + timing.dose_rate_d


def scan_times_ms(y_cm: np.ndarray, z_cm: np.ndarray, timing: DeliveryTimeModel) -> np.ndarray:
    """beta_k for moving from spot k to k+1 within a layer, ms, shape (n-1,).

    beta = max(beta_y(|dy|), beta_z(|dz|)) with beta_y = slope_y |dy| + offset_y and beta_z likewise.
    """
    dy = np.abs(np.diff(np.asarray(y_cm, dtype=float)))
    dz = np.abs(np.diff(np.asarray(z_cm, dtype=float)))
    return np.maximum(timing.scan_y_slope * dy + timing.scan_y_offset,
                      timing.scan_z_slope * dz + timing.scan_z_offset)


def transition_ms(y_cm: np.ndarray, z_cm: np.ndarray, layer_end: np.ndarray,
                  timing: DeliveryTimeModel, switch_ms: np.ndarray | None = None) -> np.ndarray:
    """Beam-off time from the end of spot k to the start of spot k+1, ms, shape (n-1,).

    ``beta_k + gamma_k``: the scanning time beta from spot k's position to spot k+1's, plus the
    energy switch gamma when spot k is the last of its layer (``layer_end[k]``, shape (n-1,) or
    (n,)). The one formula of docs/method.md §5, used by the delivery-time model and by the IPAO
    controller for the start of the next layer. ``switch_ms`` (shape (n,) or (n-1,)): the true
    energy-switch time after each spot's layer (:class:`SpotTiming`, docs/method.md §5.1)
    instead of the nominal ``timing.energy_switch_ms``.
    """
    beta = scan_times_ms(y_cm, z_cm, timing)
    ends = np.asarray(layer_end, dtype=bool)[:beta.size]
    gamma = timing.energy_switch_ms if switch_ms is None else np.asarray(switch_ms)[:beta.size]
    return beta + np.where(ends, gamma, 0.0)


def spot_intervals_ms(weights: np.ndarray, field: np.ndarray, layer: np.ndarray, y_cm: np.ndarray,
                      z_cm: np.ndarray, timing: DeliveryTimeModel,
                      true: SpotTiming | None = None) -> np.ndarray:
    """Time from the start of spot k to the start of spot k+1, ms, shape (n,).

    ``alpha(x_k) x_k + beta_k + gamma_k`` (:func:`transition_ms`): beta between every two
    consecutive spots, gamma (energy switch) on top after the last spot of a layer. The entry of
    a field's last spot is its irradiation time plus gamma (the field ends there; the next field
    restarts at t = 0, so that entry never enters a start time). ``true``: the scenario's true
    timing of these spots (docs/method.md §5.1; aligned with ``weights``), else the nominal model.
    """
    if true is not None:
        return _true_intervals_ms(weights, field, layer, y_cm, z_cm, timing, true)
    x = np.asarray(weights, dtype=float)
    n = x.size
    interval = dose_rate_ms_per_mu(x, timing) * x
    ends = layer_ends(layer)
    if n > 1:
        interval[:-1] += transition_ms(y_cm, z_cm, ends, timing)
        f = np.asarray(field)
        last_of_field = np.r_[f[1:] != f[:-1], True]
        interval[last_of_field] = (dose_rate_ms_per_mu(x[last_of_field], timing) * x[last_of_field]
                                   + timing.energy_switch_ms)
    elif n == 1:
        interval[0] += timing.energy_switch_ms
    return interval


def _true_intervals_ms(weights, field, layer, y_cm, z_cm, timing: DeliveryTimeModel,
                       true: SpotTiming) -> np.ndarray:
    """:func:`spot_intervals_ms` with the scenario's dose-rate factors and switch times; the
    same operations in the same order, so factors of exactly 1 and switch times equal to the
    nominal one give the nominal intervals bit for bit."""
    x = np.asarray(weights, dtype=float)
    n = x.size
    scale = np.asarray(true.alpha_scale, dtype=float)
    switch = np.asarray(true.switch_ms, dtype=float)
    interval = (dose_rate_ms_per_mu(x, timing) * scale) * x
    ends = layer_ends(layer)
    if n > 1:
        interval[:-1] += transition_ms(y_cm, z_cm, ends, timing, switch)
        f = np.asarray(field)
        last_of_field = np.r_[f[1:] != f[:-1], True]
        interval[last_of_field] = ((dose_rate_ms_per_mu(x[last_of_field], timing)
                                    * scale[last_of_field]) * x[last_of_field]
                                   + switch[last_of_field])
    elif n == 1:
        interval[0] += switch[0]
    return interval


def spot_start_times(weights: np.ndarray, field: np.ndarray, layer: np.ndarray,
                     y_cm: np.ndarray, z_cm: np.ndarray, timing: DeliveryTimeModel,
                     true: SpotTiming | None = None) -> np.ndarray:
    """Start time of every spot relative to the start of its field, ms, shape (n,).

    Parameters
    ----------
    weights : (n,) float
        Spot weights, MU, in delivery order.
    field, layer : (n,) int
        Field index and global energy-layer index of each spot (delivery order).
    y_cm, z_cm : (n,) float
        Beam's-eye-view spot positions, cm.
    timing : DeliveryTimeModel
        Delivery-time model parameters.
    true : SpotTiming, optional
        The scenario's true dose-rate factors and switch times of these spots (docs/method.md
        §5.1); default the nominal model.
    """
    interval = spot_intervals_ms(weights, field, layer, y_cm, z_cm, timing, true)
    field = np.asarray(field)
    starts = np.zeros(interval.size)
    if interval.size == 0:
        return starts
    cum = np.concatenate([[0.0], np.cumsum(interval[:-1])])
    first = np.flatnonzero(np.r_[True, field[1:] != field[:-1]])
    offset = np.repeat(cum[first], np.diff(np.r_[first, field.size]))
    return cum - offset


def field_durations_ms(weights: np.ndarray, field: np.ndarray, layer: np.ndarray,
                       y_cm: np.ndarray, z_cm: np.ndarray, timing: DeliveryTimeModel) -> np.ndarray:
    """Beam-on-to-last-spot-end duration of each field, ms, shape (n_fields,).

    The end of a field is the end of its last spot's irradiation (no trailing energy switch).
    """
    x = np.asarray(weights, dtype=float)
    start = spot_start_times(x, field, layer, y_cm, z_cm, timing)
    return field_end_ms(start, x, field, timing)


def spot_end_ms(start_ms: np.ndarray | float, weights: np.ndarray | float,
                timing: DeliveryTimeModel,
                alpha_scale: np.ndarray | float | None = None) -> np.ndarray | float:
    """End of each spot's irradiation, ``t_k + alpha(x_k) x_k``, ms (same shape as the inputs).

    ``alpha_scale``: the true dose-rate factor of each spot (docs/method.md §5.1), default 1.
    """
    x = np.asarray(weights, dtype=float)
    rate = dose_rate_ms_per_mu(x, timing)
    if alpha_scale is not None:
        rate = rate * np.asarray(alpha_scale, dtype=float)
    end = np.asarray(start_ms) + rate * x
    return end if end.ndim else float(end)


def field_end_ms(start_ms: np.ndarray, weights: np.ndarray, field: np.ndarray,
                 timing: DeliveryTimeModel, true: SpotTiming | None = None) -> np.ndarray:
    """End of each field's last spot irradiation given the spot start times, ms, (n_fields,)."""
    end = spot_end_ms(start_ms, weights, timing, None if true is None else true.alpha_scale)
    field = np.asarray(field)
    out = np.zeros(int(field.max()) + 1 if field.size else 0)
    np.maximum.at(out, field, end)
    return out


@dataclass(frozen=True)
class SpotTiming:
    """The true delivery-time parameters of some spots in one scenario (docs/method.md §5.1).

    Arrays are aligned with the spot arrays they are passed with (take a subset with
    :meth:`take`).

    Attributes
    ----------
    switch_ms : (n,) float
        Energy-switch time gamma after the layer of each spot, ms (used where the spot is the
        last of its layer).
    alpha_scale : (n,) float
        Factor on the dose rate alpha(x) of each spot (> 0).
    """

    switch_ms: np.ndarray
    alpha_scale: np.ndarray

    def take(self, idx: np.ndarray | slice) -> SpotTiming:
        """The timing of spots ``idx`` (an index array or slice into these arrays)."""
        return SpotTiming(self.switch_ms[idx], self.alpha_scale[idx])


class TimingSampler:
    """Draws the true delivery-time parameters of a scenario (docs/method.md §5.1).

    Per energy layer of the spot grid the energy switch that follows it, gamma ~ normal(
    nominal, sd) truncated at +- k sd; per layer or per spot a dose-rate factor ~ normal(1, sd)
    truncated at +- k sd. Drawn per grid layer and grid spot, not per plan, so every method
    meets the same delivery machine in a scenario (common random numbers). Scenario i has its
    own stream (the ``seed``, a stable key of the phantom name and i), independent of the
    breathing streams.

    Parameters
    ----------
    uncertainty : TimingUncertainty
    nominal_switch_ms : float
        The nominal energy-switch time (``[timing] energy_switch_ms``), ms.
    phantom : str
        Phantom name, mixed into the stream.
    """

    def __init__(self, uncertainty, nominal_switch_ms: float, phantom: str):
        self.u = uncertainty
        self.nominal_switch_ms = float(nominal_switch_ms)
        self.phantom_key = stream_key(phantom)

    def draw(self, scenario: int, spots) -> SpotTiming:
        """The true timing of every spot of ``spots`` (a SpotTable) in scenario ``scenario``."""
        u = self.u
        ss = np.random.SeedSequence(u.seed, spawn_key=(self.phantom_key, int(scenario)))
        rng = np.random.default_rng(ss)
        layer = np.asarray(spots.layer, dtype=np.int64)
        n_layers = int(layer.max()) + 1 if layer.size else 0
        gamma = truncated_normal(rng.random(n_layers), self.nominal_switch_ms,
                                 u.energy_switch_sd_ms, u.energy_switch_truncation_sd)
        n_factors = n_layers if u.dose_rate_per == "layer" else layer.size
        factor = truncated_normal(rng.random(n_factors), 1.0, u.dose_rate_sd,
                                  u.dose_rate_truncation_sd)
        scale = factor[layer] if u.dose_rate_per == "layer" else factor
        return SpotTiming(gamma[layer], scale)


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


def planned_field_durations(spots, weights: np.ndarray, timing: DeliveryTimeModel) -> np.ndarray:
    """Field durations of a plan, ms (they do not depend on the breathing)."""
    return field_durations_ms(weights, spots.field, spots.layer, spots.y_cm, spots.z_cm, timing)


def scenario_cover_ms(spots, plans: list, timing: DeliveryTimeModel) -> np.ndarray:
    """Signal length to sample per field so that any of ``plans`` (and IPAO's re-optimized
    versions of them) fits: twice the longest planned duration plus 30 s.

    ``plans``: weight vectors (n_spots,), or ``(weights, plan_spots)`` pairs for plans that
    deliver only some spots (spot filtering); only the delivered spots are timed.
    """
    durations = []
    for p in plans:
        if isinstance(p, tuple):
            w, g = p
            w = np.asarray(w, dtype=float)
            if g is not None:
                g = np.asarray(g, dtype=np.int64)
                d = np.zeros(int(spots.field.max()) + 1)
                fd = field_durations_ms(w[g], spots.field[g], spots.layer[g], spots.y_cm[g],
                                        spots.z_cm[g], timing)
                d[:fd.size] = fd
                durations.append(d)
                continue
            p = w
        durations.append(planned_field_durations(spots, p, timing))
    return 2.0 * np.max(durations, axis=0) + 30000.0
