"""The IPAO controller: per-layer re-optimization during delivery (docs/method.md §7.5).

At each re-optimization point (after the last spot of a layer, before the next) the controller
re-plans the next layer's weights from the dose delivered so far and a prediction of the
breathing, then the layer is delivered with the new weights at true times and true phases.

The loop (:func:`_run`) composes its choices instead of branching on them: the horizon
(:func:`_horizon_stop`), the dose held constant beyond it (:mod:`ipao.optimize.rest_dose`), the
phases the horizon is planned in (:class:`HorizonColumns`: predicted, or expected after the next
layer), the solver and its deadline (:attr:`IpaoSettings.plan_solver`,
:class:`ipao.optimize.active_newton.SolveBudget`) and the re-timing rounds of the next layer.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field

import numpy as np

from ..core.config import DeliveryTimeModel, ExperimentConfig
from ..core.errors import IpaoError
from ..core.store import SpotTable
from ..dose.products import PhaseStack, expected_stack
from ..model.delivery import (
    Delivery,
    SpotTiming,
    field_end_ms,
    layer_slices,
    spot_end_ms,
    spot_start_times,
    transition_ms,
)
from ..model.motion import N_PHASES, BreathingScenario, FieldBreathing
from ..model.prediction import Predictor
from .active_newton import SolveBudget
from .layer import solve_layer
from .layer_problem import merged_columns
from .rest_dose import IncrementalPredictedRest, OccupancyRest, PredictedRest, occupancy_dose

HORIZONS = ("layer", "two-layers", "field", "plan")
#: How the controller times the spots it plans for under delivery-time uncertainty
#: (docs/method.md §5.1): the nominal model from the end of the last delivered spot, or from the
#: true start of the next layer, measured when its energy switch ends.
CLOCKS = ("nominal", "retime")
REST_DOSE = ("predicted", "occupancy")
#: Phases of the horizon's later layers (after the next one): their predicted phases, or the
#: expectation over the phases (phase-occupancy weighted, docs/method.md §7.5.1).
IN_HORIZON = ("predicted", "expected")


@dataclass
class IpaoSettings:
    """How the IPAO controller re-plans at each re-optimization point.

    The defaults are the study's (docs/method.md §7.5); the other values exist for the ablation
    study (``ipao evaluate --ablation NAME``, data/ablations.toml).

    Attributes
    ----------
    solver : str
        Layer solver (:data:`ipao.optimize.layer.LAYER_METHODS`).
    max_iter : int or None
        Iterations per re-optimization (the source study's 20); None = to tolerance.
    rtol : float
        Relative objective decrease at which the layer solver stops.
    lower : float
        Minimum spot weight l, MU.
    predictor : Predictor
    clock : ``"nominal"`` | ``"retime"``
        Under delivery-time uncertainty (docs/method.md §5.1) the controller always knows the
        true time now (the end of the last delivered spot) and times every spot it plans for
        with the nominal model; ``nominal`` also assumes the nominal energy switch before the
        next layer, ``retime`` takes the true start of the next layer (a controller that
        re-times its prediction when the switch ends). No effect with nominal timing.
    horizon : ``"layer"`` | ``"two-layers"`` | ``"field"`` | ``"plan"``
        Weights re-optimized at each point: the next layer (the study's), the next two layers of
        the field, every remaining layer of the field, or every remaining spot of the plan (the
        later fields too, each in the phases predicted from its own start at a fresh cycle).
        Only the next layer is delivered before the next re-optimization (receding horizon).
    rest_dose : ``"predicted"`` | ``"occupancy"``
        Dose of the spots beyond the horizon: in the predicted phases (the study's), or the
        expected dose over the phases, weighted by ``phase_occupancy`` (far-ahead phase
        predictions are close to random, so the point prediction adds noise).
    phase_occupancy : (n_phases,) float or None
        Fraction of breathing time spent in each phase (``rest_dose = "occupancy"`` only).
    first_layer : ``"planned"`` | ``"reoptimized"``
        The first layer delivered as planned (the study's), or re-optimized at the start like
        every other layer (to measure what the planned first layer costs).
    incremental : bool
        Update the predicted rest dose instead of recomputing it (the same result, faster).
    phase_spread : float
        Robust next layer: the layer's objective is the expectation over its spots falling in
        the predicted phase (1 - 2q) or one phase earlier or later (q each); 0 = the study's
        point prediction (:func:`ipao.optimize.layer.solve_layer`).
    trust_weight : float
        Trust region around the layer's weights before the re-optimization (unitless kappa of
        :func:`ipao.optimize.layer.solve_layer`); 0 = none (the study's).
    horizon_solver : str
        Solver of the multi-layer horizons (``two-layers``, ``field``) when ``solver`` is
        ``"newton"``: ``"active-newton"`` (the same Newton iterates, each box QP on the spots
        that can still move; 2-3x faster on P101 field horizons) or ``"newton"``.
    deadline_ms : float or None
        Anytime deadline of each re-optimization, ms from the start of its bookkeeping
        (prediction, rest dose, solve): no Newton iteration starts after it and the last
        iterate is delivered. None = none (the study's; solve times are recorded instead, so
        that results do not depend on the machine's speed or load).
    in_horizon : ``"predicted"`` | ``"expected"``
        How the layers of a multi-layer horizon after the next one are planned: in their
        predicted phases (as the next layer), or on their expected dose over the phases,
        weighted by ``phase_occupancy`` (the next layer keeps its predicted phases), so that
        phase guesses many seconds ahead do not steer the layer about to be delivered.
    presolve : bool
        Multi-layer horizons: before beam on, plan the rest of the first field on the
        prediction that its first layer is delivered as planned, so that the first solve inside
        an energy switch starts from a near solution instead of 4DRO (the cold solve was the
        slowest of a field-horizon replay on P101: 1.0 s of CPU against a p50 of 0.16 s). The
        re-optimizations at the start of the later fields happen during the field change, not
        an energy switch. A controller choice, not only a warm start: the spot times the
        controller predicts come from the presolved weights. False: none (the runs so far).
    retime : int
        Re-timing rounds of the next layer (docs/method.md §7.5): after the solve, recompute the
        layer's spot times from the new weights, re-predict their phases and, if a phase
        changed, solve again from the new weights; at most this many rounds. 0 = none (the
        study's).
    """

    solver: str = "newton"
    max_iter: int | None = 20
    rtol: float = 1e-9
    lower: float = 0.02
    predictor: Predictor | None = None
    clock: str = "nominal"
    horizon: str = "layer"
    rest_dose: str = "predicted"
    phase_occupancy: np.ndarray | None = None
    first_layer: str = "planned"
    incremental: bool = True
    phase_spread: float = 0.0
    trust_weight: float = 0.0
    horizon_solver: str = "active-newton"
    deadline_ms: float | None = None
    retime: int = 0
    in_horizon: str = "predicted"
    presolve: bool = False
    record_problems: bool = False
    problems: list = field(default_factory=list)

    def __post_init__(self):
        if self.horizon not in HORIZONS:
            raise IpaoError(f"unknown IPAO horizon '{self.horizon}' (known: {', '.join(HORIZONS)})")
        if self.rest_dose not in REST_DOSE:
            raise IpaoError(f"unknown IPAO rest dose '{self.rest_dose}' (known: {', '.join(REST_DOSE)})")
        if self.first_layer not in ("planned", "reoptimized"):
            raise IpaoError(f"unknown first_layer '{self.first_layer}' (known: planned, reoptimized)")
        if self.clock not in CLOCKS:
            raise IpaoError(f"unknown IPAO clock '{self.clock}' (known: {', '.join(CLOCKS)})")
        if self.rest_dose == "occupancy" and self.phase_occupancy is None:
            raise IpaoError("rest_dose = 'occupancy' needs the phase occupancy")
        if self.in_horizon not in IN_HORIZON:
            raise IpaoError(f"unknown in_horizon '{self.in_horizon}' (known: {', '.join(IN_HORIZON)})")
        if self.in_horizon == "expected" and self.phase_occupancy is None:
            raise IpaoError("in_horizon = 'expected' needs the phase occupancy")
        if not 0 <= int(self.retime) <= 3:
            raise IpaoError(f"retime must be 0-3 rounds (got {self.retime})")
        if self.deadline_ms is not None and not self.deadline_ms > 0.0:
            raise IpaoError(f"deadline_ms must be > 0 (got {self.deadline_ms})")

    @property
    def study_controller(self) -> bool:
        """The study's controller: next layer only, rest dose in the predicted phases, the
        point prediction, no trust region."""
        return (self.horizon == "layer" and self.rest_dose == "predicted"
                and self.phase_spread == 0.0 and self.trust_weight == 0.0 and self.retime == 0)

    @property
    def plan_solver(self) -> str:
        """The solver of this controller's horizon."""
        if self.horizon != "layer" and self.solver == "newton":
            return self.horizon_solver
        return self.solver


def run_ipao(stack: PhaseStack, spots: SpotTable, objset, planned: np.ndarray,
             scenario: BreathingScenario, timing: DeliveryTimeModel, settings: IpaoSettings,
             plan_spots: np.ndarray | None = None, true: SpotTiming | None = None,
             truth: PhaseStack | None = None) -> Delivery:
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
    timing : DeliveryTimeModel
    settings : IpaoSettings
        Solver, iteration budget, minimum weight and the predictor.
    plan_spots : (m,) int, optional
        The plan's spot set (spot filtering, docs/method.md §7.1.1): only these spots are
        re-optimized, delivered and timed; every other spot keeps weight 0, start time NaN and
        phase -1 in the returned record. Default: every spot of ``spots``.
    true : SpotTiming, optional
        The scenario's true delivery timing of every spot of ``spots`` (docs/method.md §5.1):
        the layers are delivered at these times; the controller plans with the nominal model
        (``settings.clock``). Default: the nominal model is the truth.
    truth : PhaseStack, optional
        The dose the patient really receives (a setup or range error, :mod:`ipao.dose.
        uncertainty`; same spots and phases, ``truth.n_vox`` rows): the returned dose is the
        delivered weights in the true phases through it, while the controller plans and counts
        what it has delivered through ``stack``, its model, as it would in a clinic. ``stack``
        may then hold several scenarios' rows for an objective over them (:class:`ipao.dose.
        scenario_stack.ScenarioStack`). Default: the model is the truth (the study's controller, bit for bit).
    """
    if plan_spots is not None:
        # run on the plan's spots, then put the record back on the grid
        g = np.asarray(plan_spots, dtype=np.int64)
        sub = SpotTable(spots.field[g], spots.layer[g], spots.energy_mev[g], spots.y_cm[g],
                        spots.z_cm[g])
        dl = _run(stack, sub, objset, np.asarray(planned, dtype=np.float64)[g], scenario,
                  timing, settings, g, None if true is None else true.take(g), truth)
        n = spots.field.size
        w = np.zeros(n)
        w[g] = dl.weights
        start = np.full(n, np.nan)
        start[g] = dl.start_ms
        ph = np.full(n, -1, dtype=np.int8)
        ph[g] = dl.phases
        return Delivery(dl.dose, w, start, ph, dl.field_duration_ms, dl.layers)
    return _run(stack, spots, objset, planned, scenario, timing, settings,
                np.arange(spots.field.size), true, truth)


def _run(stack: PhaseStack, spots: SpotTable, objset, planned: np.ndarray,
         scenario: BreathingScenario, timing: DeliveryTimeModel, settings: IpaoSettings,
         g: np.ndarray, true: SpotTiming | None = None,
         truth: PhaseStack | None = None) -> Delivery:
    """:func:`run_ipao` on the delivered spots ``spots``; ``g`` maps their index to the
    stack's columns (the identity without spot filtering); ``true`` their true timing;
    ``truth`` the dose the patient receives (None: ``stack``)."""
    scale = None if true is None else true.alpha_scale
    predictor = settings.predictor
    x = np.array(planned, dtype=np.float64)
    n = x.size
    start = np.zeros(n)
    phases = np.zeros(n, dtype=np.int8)
    delivered = np.zeros(stack.n_vox)  # what the controller believes it has delivered
    received = None if truth is None else np.zeros(truth.n_vox)  # what the patient received
    slices = layer_slices(spots.layer)
    field_end = np.zeros(spots.n_fields)
    rec = {k: [] for k in ("layer", "objective", "iterations", "predicted_correct",
                           "signal_correct", "weight_change", "phase_off_1", "phase_off_2",
                           "phase_off_3plus", "wrong_half", "solve_ms", "deadline_hit",
                           "retime_rounds")}
    solver = settings.plan_solver
    expected = None
    if settings.in_horizon == "expected" and settings.horizon != "layer":
        if settings.record_problems:
            raise IpaoError("record_problems does not record the in-horizon expectation")
        expected = expected_stack(stack, settings.phase_occupancy)
    # the dose held constant at each point (delivered + a model of the spots beyond the horizon)
    if settings.study_controller and settings.incremental:
        rest_model = IncrementalPredictedRest(stack, g)
    elif settings.rest_dose == "predicted":
        rest_model = PredictedRest(stack, g)
    else:
        rest_model = OccupancyRest(stack, g, settings.phase_occupancy)
    t_next = 0.0  # start time of the next layer's first spot in its field
    t_next_planned = 0.0  # the same as the controller expects it (differs with true timing)
    for li, sl in enumerate(slices):
        f = int(spots.field[sl.start])
        if li > 0 and spots.field[sl.start] != spots.field[sl.start - 1]:
            t_next = t_next_planned = 0.0  # a new field starts at a fresh cycle
        replan = li > 0 or settings.first_layer == "reoptimized"
        if not replan and settings.presolve and settings.horizon != "layer" and len(slices) > 1 \
                and spots.field[slices[1].start] == f:
            # before beam on: plan the rest of the first field on the prediction that the first
            # layer is delivered as planned, so that the first solve inside an energy switch
            # starts warm (the solve itself is not timed against the window)
            t_pred = _times_from(spots, x, np.arange(n), 0.0, timing)
            observed = predictor.observe(scenario, f, 0.0, field_end)
            s_all = predictor.predict(observed, spots.field, t_pred)
            pre = np.arange(slices[1].start, _horizon_stop(slices, 1, spots.field, settings.horizon))
            pre_constant = delivered.copy()
            stack.dose(s_all[:sl.stop], x[:sl.stop], spots=g[:sl.stop], out=pre_constant)
            beyond = np.arange(pre[-1] + 1, n)
            if beyond.size and settings.rest_dose == "occupancy":
                occupancy_dose(stack, x[beyond], g[beyond], settings.phase_occupancy, out=pre_constant)
            elif beyond.size:
                stack.dose(s_all[beyond], x[beyond], spots=g[beyond], out=pre_constant)
            m1 = slices[1].stop - slices[1].start
            cols = HorizonColumns(stack, expected, g[pre], m1)
            res0 = solve_layer(objset, pre_constant, stack, g[pre], s_all[pre], x[pre],
                               settings.lower, method=solver, max_iter=settings.max_iter,
                               rtol=settings.rtol, columns=cols(s_all[pre][:m1]))
            x[pre] = np.maximum(res0.x, settings.lower)
        if replan:
            budget = None if settings.deadline_ms is None else SolveBudget.after_ms(settings.deadline_ms)
            # the controller's view: now = end of the last delivered spot's irradiation
            prev = sl.start - 1
            same_field = li > 0 and int(spots.field[prev]) == f
            now = (spot_end_ms(start[prev], x[prev], timing, None if scale is None else scale[prev])
                   if same_field else 0.0)
            rest = np.arange(sl.start, n)
            t_pred = _times_from(spots, x, rest, t_next_planned, timing)
            observed = predictor.observe(scenario, f, now, field_end)
            s_pred = predictor.predict(observed, spots.field[rest], t_pred)
            m = sl.stop - sl.start
            plan_idx = np.arange(sl.start, _horizon_stop(slices, li, spots.field, settings.horizon))
            constant = rest_model.constant(delivered, x, rest, s_pred, plan_idx)
            columns = HorizonColumns(stack, expected, g[plan_idx], m)
            x_before = x[plan_idx].copy()
            t0 = time.perf_counter()

            def solve(x_start, s_plan, plan_idx=plan_idx, constant=constant, columns=columns,
                      budget=budget, m=m):
                return solve_layer(objset, constant, stack, g[plan_idx], s_plan, x_start,
                                   settings.lower, method=solver, max_iter=settings.max_iter,
                                   rtol=settings.rtol, layer_in_constant=rest_model.layer_in_constant,
                                   phase_spread=settings.phase_spread,
                                   trust_weight=settings.trust_weight, budget=budget,
                                   columns=columns(s_plan[:m]))

            res = solve(x[plan_idx], s_pred[:plan_idx.size])
            rounds = 0
            while rounds < settings.retime and not (budget is not None and budget.expired()):
                # the new weights move the layer's own spot times: re-predict and, if a phase
                # changed, solve again from the new weights (only the next layer is re-timed)
                x_try = x.copy()
                x_try[plan_idx] = np.maximum(res.x, settings.lower)
                s_new = predictor.predict(observed, spots.field[rest],
                                          _times_from(spots, x_try, rest, t_next_planned, timing))
                if np.array_equal(s_new[:m], s_pred[:m]):
                    break
                rounds += 1
                s_pred[:m] = s_new[:m]
                res = solve(x_try[plan_idx], s_pred[:plan_idx.size])
            wall = time.perf_counter() - t0
            rest_model.after_solve(res, x, sl, s_pred[:m])
            if settings.record_problems:
                if rest_model.layer_in_constant:  # record the constant without the layer
                    constant = stack.dose(s_pred[:m], -x[sl], spots=g[sl.start:sl.stop],
                                          out=constant.copy())
                settings.problems.append((constant, g[plan_idx], s_pred[:plan_idx.size].copy(), x_before))
            x[plan_idx] = np.maximum(res.x, settings.lower)
            change = float(np.abs(x[sl] - x_before[:m]).sum() / max(x_before[:m].sum(), 1e-300))
            predicted_layer = s_pred[:m]
            # the predictor alone: its phases against the true ones at the same (planned) times
            signal_right = float(np.mean(scenario.phase_at(spots.field[sl], t_pred[:m]) == predicted_layer))
        # deliver layer li with the current weights at true times and true phases
        idx = np.arange(sl.start, sl.stop)
        start[sl] = _times_from(spots, x, idx, t_next, timing, true)
        phases[sl] = scenario.phase_at(spots.field[sl], start[sl])
        stack.dose(phases[sl], x[sl], spots=g[idx], out=delivered)
        if received is not None:
            truth.dose(phases[sl], x[sl], spots=g[idx], out=received)
        if replan:
            rec["layer"].append(int(spots.layer[sl.start]))  # the grid's layer index
            rec["objective"].append(res.objective)
            rec["iterations"].append(res.iterations)
            rec["predicted_correct"].append(float(np.mean(predicted_layer == phases[sl])))
            rec["signal_correct"].append(signal_right)
            rec["weight_change"].append(change)
            for k, v in phase_errors(predicted_layer, phases[sl]).items():
                rec[k].append(v)
            rec["solve_ms"].append(1000.0 * wall)
            rec["deadline_hit"].append(bool(budget is not None and budget.hit))
            rec["retime_rounds"].append(rounds)
        last = sl.stop - 1
        end_last = spot_end_ms(start[last], x[last], timing, None if scale is None else scale[last])
        field_end[f] = end_last
        if last + 1 < n:
            # beam off until the next layer's first spot: beta + gamma, the delivery model's
            # own formula (a new field resets the clock at the top of the loop)
            t_next = end_last + float(transition_ms(
                spots.y_cm[last:last + 2], spots.z_cm[last:last + 2], [True], timing,
                None if true is None else true.switch_ms[last:last + 1])[0])
            if true is None or settings.clock == "retime":
                t_next_planned = t_next
            else:  # the controller expects the nominal energy switch
                t_next_planned = end_last + float(transition_ms(
                    spots.y_cm[last:last + 2], spots.z_cm[last:last + 2], [True], timing)[0])
    layers = {k: np.asarray(v) for k, v in rec.items()}
    return Delivery(delivered if received is None else received, x, start, phases, field_end_ms(start, x, spots.field, timing, true),
                    layers)


def phase_errors(predicted: np.ndarray, true: np.ndarray) -> dict[str, float]:
    """How wrong a layer's phase predictions are: fractions of its spots.

    ``phase_off_k``: predicted phase k steps away from the true one along the breathing cycle
    (0 -> 1 -> ... -> 9 -> 0; cyclic distance, 3plus = 3 or more); ``wrong_half``: predicted
    on the other half of the cycle (inhale for exhale or back).
    """
    # an extra-amplitude phase (docs/method.md §3.7) lies beyond phase 0 on the cycle
    p = np.asarray(predicted, dtype=np.int64)
    s = np.asarray(true, dtype=np.int64)
    p, s = np.where(p >= N_PHASES, 0, p), np.where(s >= N_PHASES, 0, s)
    d = np.abs(p - s)
    d = np.minimum(d, N_PHASES - d)
    n = max(p.size, 1)
    return {"phase_off_1": float(np.sum(d == 1) / n), "phase_off_2": float(np.sum(d == 2) / n),
            "phase_off_3plus": float(np.sum(d >= 3) / n),
            "wrong_half": float(np.sum((p >= 5) != (s >= 5)) / n)}


def phase_occupancy(breathing, mean_period_s: float, samples: int = 20000) -> np.ndarray:
    """Fraction of a breathing cycle spent in each phase, (n_phases,), averaged over the shape
    exponents n the model draws (A = its mean): the controller's belief about a far-ahead spot."""
    t = (np.arange(samples) + 0.5) / samples * 1000.0 * mean_period_s
    occ = np.zeros(N_PHASES)
    for n in breathing.shape_n:
        fb = FieldBreathing(np.array([breathing.amplitude_mean]), np.array([1000.0 * mean_period_s]),
                            np.array([n]))
        occ += np.bincount(fb.phase_at(t), minlength=N_PHASES)
    return occ / occ.sum()


class HorizonColumns:
    """The horizon's columns for its solve: ``None`` (the solver extracts every spot in its
    predicted phase) or, with the in-horizon expectation, the next layer's ``m`` spots in their
    predicted phases and the later ones from the expected stack
    (:func:`ipao.optimize.layer_problem.merged_columns`)."""

    def __init__(self, stack: PhaseStack, expected: PhaseStack | None, columns: np.ndarray, m: int):
        self.stack, self.expected, self.columns, self.m = stack, expected, columns, m

    def __call__(self, layer_phases: np.ndarray) -> tuple | None:
        if self.expected is None or self.columns.size <= self.m:
            return None
        return merged_columns([(self.stack, self.columns[:self.m], layer_phases),
                               (self.expected, self.columns[self.m:], 0)])


def _horizon_stop(slices: list[slice], li: int, field: np.ndarray, horizon: str) -> int:
    """One past the last spot re-optimized at the point before layer ``li`` (same field only,
    except for ``plan``)."""
    if horizon == "layer":
        return slices[li].stop
    if horizon == "plan":
        return slices[-1].stop
    f = field[slices[li].start]
    last = li
    limit = min(li + 1, len(slices) - 1) if horizon == "two-layers" else len(slices) - 1
    while last < limit and field[slices[last + 1].start] == f:
        last += 1
    return slices[last].stop


def _times_from(spots: SpotTable, x: np.ndarray, idx: np.ndarray, t_first: float,
                timing: DeliveryTimeModel, true: SpotTiming | None = None) -> np.ndarray:
    """Start times of spots ``idx`` (contiguous, delivery order) from weights ``x``.

    The first spot of ``idx`` starts at ``t_first`` (ms in its field); spots of later fields
    start their own clock at 0. ``true``: the true timing of all of ``spots`` (else nominal).
    """
    field = spots.field[idx]
    t = spot_start_times(x[idx], field, spots.layer[idx], spots.y_cm[idx], spots.z_cm[idx], timing,
                         None if true is None else true.take(idx))
    t[field == field[0]] += t_first
    return t


def variant_settings(settings: IpaoSettings, variant, cfg: ExperimentConfig,
                     mean_period_s: float) -> IpaoSettings:
    """``settings`` with the controller choices of an ablation variant
    (:class:`ipao.core.config.IpaoVariant`; its start plan and predictor are the caller's)."""
    max_iter = settings.max_iter
    if variant.layer_iterations == 0:
        max_iter = None
    elif variant.layer_iterations > 0:
        max_iter = variant.layer_iterations
    occupancy = (phase_occupancy(cfg.breathing, mean_period_s)
                 if variant.rest_dose == "occupancy" or variant.in_horizon == "expected" else None)
    return dataclasses.replace(settings, max_iter=max_iter, horizon=variant.horizon,
                               rest_dose=variant.rest_dose, phase_occupancy=occupancy,
                               first_layer=variant.first_layer,
                               phase_spread=variant.layer_phase_spread,
                               trust_weight=variant.trust_region, retime=variant.retime,
                               in_horizon=variant.in_horizon)


def experiment_ipao_settings(cfg: ExperimentConfig, predictor: Predictor, solver: str = "newton",
                             budget: str = "study") -> IpaoSettings:
    """IPAO settings from the experiment configuration."""
    max_iter = cfg.budgets.ipao_layer_iterations if budget == "study" else None
    return IpaoSettings(solver=solver, max_iter=max_iter, lower=cfg.min_spot_weight_mu,
                        predictor=predictor)
