"""Pieces shared by the plan optimizers: budgets, the uniform start, scenario timing."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from ..core.config import ExperimentConfig
from ..core.errors import IpaoError
from ..core.store import SpotData, SpotTable
from ..dose.products import PhaseStack
from ..model.delivery import field_durations_ms, spot_start_times
from ..model.motion import BreathingScenario, CycleSampler, nominal_scenario

BUDGETS = ("study", "converge")


@dataclass(frozen=True)
class Budget:
    """How long an optimizer runs.

    ``study``: the source study's iteration counts (4DRO 40; IPO/IPRO N = 20 time-structure
    updates x 10 iterations). ``converge``: every solve runs until the objective decreases by at
    most ``rtol`` (relative) over 10 iterations, capped at ``max_iterations``; IPO/IPRO repeat
    time-structure updates until the phase assignment stops changing (at most ``updates``).
    """

    kind: str
    fourdro_iterations: int
    updates: int
    iterations_per_update: int
    rtol: float | None
    max_iterations: int

    @classmethod
    def from_config(cls, kind: str, cfg: ExperimentConfig) -> Budget:
        if kind == "default":
            kind = cfg.budgets.default
        if kind not in BUDGETS:
            raise IpaoError(f"unknown budget '{kind}' (known: {', '.join(BUDGETS)}, default)")
        b = cfg.budgets
        if kind == "study":
            return cls("study", b.fourdro_iterations, b.time_structure_updates,
                       b.iterations_per_update, None, b.fourdro_iterations)
        return cls("converge", b.converge_max_iterations, b.time_structure_updates,
                   b.converge_max_iterations, b.converge_rtol, b.converge_max_iterations)

    @property
    def converge(self) -> bool:
        return self.kind == "converge"

    def as_attrs(self) -> dict:
        return {"budget": self.kind, "budget_fourdro_iterations": self.fourdro_iterations,
                "budget_updates": self.updates,
                "budget_iterations_per_update": self.iterations_per_update,
                "budget_rtol": -1.0 if self.rtol is None else self.rtol}


def restrict_to_spots(data: SpotData, spots: np.ndarray, matrices: list | None = None) -> SpotData:
    """The spot data of a plan's spot set only (docs/method.md §6, §7.1.1).

    Parameters
    ----------
    data : SpotData
    spots : (m,) int
        Sorted indices into ``data.spots`` (the spots a filtered plan kept).
    matrices : list of (n_vox, n_spots) sparse arrays, optional
        The phases' matrices to take the columns from (default ``data.dose_influence``); an
        empty list gives a SpotData without matrices, for callers that work through
        :meth:`ipao.dose.products.PhaseStack.restricted` instead.

    Returns
    -------
    SpotData with the m spots in their delivery order and the matrices' m columns (copied).
    Layer and field indices keep their values (a layer whose spots were all removed is simply
    absent, so it takes no energy switch). Optimizers and the delivery-time model run on this
    object unchanged: the serpentine raster visits the kept spots in their grid order and the
    scanning time beta is that from one kept spot to the next.
    """
    idx = np.asarray(spots, dtype=np.int64)
    s = data.spots
    table = SpotTable(s.field[idx], s.layer[idx], s.energy_mev[idx], s.y_cm[idx], s.z_cm[idx])
    mats = data.dose_influence if matrices is None else matrices
    return dataclasses.replace(data, spots=table, dose_influence=[m[:, idx] for m in mats])


def scatter_weights(x_plan: np.ndarray, spots: np.ndarray, n_spots: int) -> np.ndarray:
    """Weights of the plan's spots -> (n_spots,) grid vector, 0 on the spots outside the plan."""
    out = np.zeros(n_spots)
    out[np.asarray(spots, dtype=np.int64)] = x_plan
    return out


def uniform_start(stack: PhaseStack, data: SpotData, cfg: ExperimentConfig) -> np.ndarray:
    """Every spot the same weight, chosen so the volume-weighted mean CTV dose of the reference
    phase equals the prescription (at least the minimum spot weight)."""
    ctv = data.rois["CTV"]
    d1 = stack.dose(data.reference_phase, np.ones(stack.n_spots))
    v = data.voxel_volume[ctv]
    mean = float(np.dot(v, d1[ctv]) / v.sum())
    if not mean > 0:
        raise IpaoError(f"{data.name}: no spot deposits dose in the CTV; cannot plan")
    return np.full(stack.n_spots, max(cfg.prescription_gy / mean, cfg.min_spot_weight_mu))


class ScenarioPhases:
    """Spot phases in a fixed list of breathing scenarios, for any weights.

    The scenarios are built by ``make(cover_ms)`` to cover every field's delivery; when the
    weights lengthen a field beyond the covered time they are rebuilt with a longer cover
    (scenario prefixes do not depend on the cover, see :class:`ipao.motion.CycleSampler`).
    """

    def __init__(self, data: SpotData, cfg: ExperimentConfig,
                 make: Callable[[np.ndarray], list[BreathingScenario]]):
        self.spots = data.spots
        self.timing = cfg.timing
        self.make = make
        self.margin_ms = 2000.0 * data.mean_period_s
        self.cover = None
        self.scenarios: list[BreathingScenario] = []

    def start_times(self, x: np.ndarray) -> np.ndarray:
        s = self.spots
        return spot_start_times(x, s.field, s.layer, s.y_cm, s.z_cm, self.timing)

    def _ensure(self, x: np.ndarray) -> None:
        s = self.spots
        need = field_durations_ms(x, s.field, s.layer, s.y_cm, s.z_cm, self.timing)
        if self.cover is None or np.any(need + self.margin_ms > self.cover):
            self.cover = 1.5 * need + 2.0 * self.margin_ms
            self.scenarios = self.make(self.cover)

    def phases(self, x: np.ndarray) -> list[np.ndarray]:
        """Phase of every spot in every scenario, list of (n_spots,) int64."""
        self._ensure(x)
        t = self.start_times(x)
        return [sc.phase_at(self.spots.field, t).astype(np.int64) for sc in self.scenarios]


def nominal_timing(data: SpotData, cfg: ExperimentConfig) -> ScenarioPhases:
    """The nominal scenario (A = 1, n = 2, tau = mu_tau), docs/method.md §3."""
    return ScenarioPhases(data, cfg, lambda cover: [
        nominal_scenario(data.mean_period_s, cover, cfg.breathing)])


def ipro_timing(data: SpotData, cfg: ExperimentConfig) -> ScenarioPhases:
    """IPRO's scenarios: nominal first, then ``robust.ipro_sampled_scenarios`` sampled with the
    IPRO seed (never the evaluation seed)."""
    sampler = CycleSampler(data.mean_period_s, data.sd_period_s, cfg.breathing,
                           seed=cfg.seeds.ipro, phantom=data.name)
    n = cfg.robust.ipro_sampled_scenarios

    def make(cover):
        return ([nominal_scenario(data.mean_period_s, cover, cfg.breathing)]
                + sampler.scenarios(range(n), cover))
    return ScenarioPhases(data, cfg, make)
