"""``ipao evaluate``: replay every plan (and run IPAO) on the same breathing scenarios.

docs/method.md §9. Scenarios come from the phantom's evaluation seed (common random numbers:
every method sees the same breathing); scenario -1 is the nominal scenario. Work is split into
fixed chunks of scenarios; each finished chunk is checkpointed to
``<out>/parts-<predictor>/`` atomically, so an interrupted run resumes where it stopped and
gives the same files as an uninterrupted one, whatever the number of workers. When all chunks
are done they are merged, in scenario order, into

    <out>/scenarios_<predictor>.csv   one row per scenario x method: metrics (Gy), delivery time
    <out>/dvh_<predictor>.h5          CTV DVH of every row on a fixed dose grid
    <out>/layers_<predictor>.csv      IPAO: per scenario x layer, objective, iterations, fraction
                                      of the layer's spots whose predicted phase was right (as
                                      delivered, and at the planned times)
    <out>/timings_<predictor>.csv     IPAO per-layer solve wall times (the one non-reproducible file)
    <out>/cycles.csv                  the breathing cycles of every scenario (A, n, tau per field)

Beyond the study (docs/method.md §3.7, §5.1): ``motion`` (``irregular``, ``recorded``) and
``timing`` (``uncertain``) select other breathing and delivery-time models; the run's files
then carry the models in their name (:attr:`RunSpec.run_tag`), the manifest and the CSV
headers record their parameters, and ``irregular`` writes its cycles (with pauses and drift)
to ``cycles-irregular.csv``. The defaults (``study``, ``nominal``) are the study, bit for bit.

Size: the stage's worker side (:func:`load_context`, :func:`evaluate_chunk`) and driver side
(chunks, checkpoints, manifest, lock, merge) share :class:`RunSpec` and the chunk format; they
split along the two ``----`` sections when either grows.
"""

from __future__ import annotations

import contextlib
import dataclasses
import fcntl
import hashlib
import json
import logging
import math
import os
import shutil
import zipfile
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np

from ..core.atomic import atomic_output, write_frame_atomic
from ..core.config import (
    MAX_SIGNAL_S,
    ExperimentConfig,
    IpaoVariant,
    config_hash,
    default_experiment_path,
    load_ablations,
    load_experiment_config,
)
from ..core.errors import IpaoError
from ..core.provenance import provenance, source_fingerprint
from ..core.store import SpotData, list_plans, read_plan, read_spot_data
from ..dose.products import PhaseStack
from ..model.motion import (
    CYCLE_COLUMNS,
    BreathingScenario,
    CycleSampler,
    cycles_table,
    nominal_scenario,
)
from ..model.prediction import PREDICTORS, Predictor
from ..optimize.objectives import ObjectiveSet
from .metrics import dvh, dvh_grid, metric_columns, scenario_metrics

log = logging.getLogger("ipao")

METHODS = ("4dro", "ipo", "ipro", "ipao")
#: Stored plans evaluate replays beside the methods when asked (``-m imported``) and IPAO may
#: start from (``--ipao-start``): a planning system's plan read by ``ipao import --plan``.
EXTRA_PLANS = ("imported", "4dro-robust")
#: Per re-optimization point columns of layers_<run>.csv (see ipao.optimize.ipao.run_ipao).
LAYER_COLUMNS = ("layer", "objective", "iterations", "predicted_correct", "signal_correct",
                 "weight_change", "phase_off_1", "phase_off_2", "phase_off_3plus", "wrong_half")
CHUNK = 5  # scenarios per task; fixed so that checkpoints do not depend on the worker count
#: Breathing models of ``ipao evaluate --motion`` (docs/method.md §3.7).
MOTIONS = ("study", "irregular", "recorded")
#: Delivery-time models of ``ipao evaluate --timing`` (docs/method.md §5.1).
TIMINGS = ("nominal", "uncertain")


def model_error_names(variant: IpaoVariant | None) -> tuple[str, ...]:
    """The canonical names of the error scenarios an IPAO variant's layer problem averages over
    (its ``model_errors``); ``()`` for the study's controller or no variant."""
    if variant is None or not variant.model_errors:
        return ()
    from ..dose.uncertainty import scenario_list
    return tuple(s.name for s in scenario_list(variant.model_errors))


@dataclass(frozen=True)
class RunSpec:
    """Everything a worker needs to evaluate scenarios (small and picklable)."""

    spot_file: str
    config_file: str
    methods: tuple[str, ...]
    predictor: str
    n_scenarios: int
    seed: int
    ipao_solver: str = "newton"
    ipao_budget: str = "study"
    variant: IpaoVariant | None = None   # an IPAO ablation (data/ablations.toml), or None
    tag: str = ""                        # name of the run's files; default: the predictor
    motion: str = "study"                # breathing model (MOTIONS)
    timing: str = "nominal"              # delivery-time model (TIMINGS)
    ipao_clock: str = "nominal"          # IPAO's timing under uncertain timing (CLOCKS)
    motion_trace: str = ""               # recorded motion: the CSV trace
    motion_cm: float = 0.0               # irregular motion: cm of motion at amplitude 1
    start_plan: str = "4dro"             # IPAO's start plan without a variant (--ipao-start)
    uncertainty: str = ""                # the setup / range error delivered (--uncertainty)

    @property
    def run_tag(self) -> str:
        start = "" if self.variant is not None or self.start_plan == "4dro" \
            else f"-from-{self.start_plan}"
        error = f"-{self.uncertainty}" if self.uncertainty else ""
        return ((self.tag or self.predictor) + start
                + model_suffix(self.motion, self.timing, self.ipao_clock) + error)

    @property
    def model_errors(self) -> tuple[str, ...]:
        """The error scenarios IPAO's controller averages its objective over (besides the
        nominal dose): its variant's ``model_errors``, canonical names."""
        return model_error_names(self.variant)

    @property
    def ipao_start(self) -> str:
        """The stored plan IPAO starts from."""
        return self.variant.start_plan if self.variant is not None else self.start_plan


def model_suffix(motion: str = "study", timing: str = "nominal", ipao_clock: str = "nominal") -> str:
    """What a run's file names add for models beyond the study: ``""`` for the study's,
    else e.g. ``-irregular``, ``-timing``, ``-irregular-timing-retime``."""
    out = "" if motion == "study" else f"-{motion}"
    if timing != "nominal":
        out += "-timing" + ("-retime" if ipao_clock == "retime" else "")
    return out


# ---- worker side ---------------------------------------------------------------------------

@dataclass
class WorkerContext:
    """What a worker process holds between chunks: one spot-data file with its plans.

    Attributes
    ----------
    cfg : ExperimentConfig
    data : SpotData
        Its ``dose_influence`` shares the memory of ``stack``.
    stack : PhaseStack
    plans : dict of (n_spots,) float64
        Weights by method (IPAO: its start plan), MU.
    plan_spots : dict of int arrays or None
        Each plan's spot set (None: every spot).
    cover_ms : (n_fields,) float
        Signal length every scenario is sampled to (:func:`ipao.model.delivery.scenario_cover_ms`).
    sampler : CycleSampler
    objset : ObjectiveSet
    dvh_grid_gy : (g,) float
    """

    cfg: ExperimentConfig
    data: SpotData
    stack: PhaseStack
    plans: dict[str, np.ndarray]
    plan_spots: dict[str, np.ndarray | None]
    cover_ms: np.ndarray
    sampler: CycleSampler
    objset: ObjectiveSet
    dvh_grid_gy: np.ndarray
    #: the stack of all 10 + k phases and the k extra amplitudes (loaded for motion other than
    #: the study's when the file has ``/dose_extra``; it shares ``stack``'s buffers), else None
    extended: tuple[PhaseStack, tuple[float, ...]] | None = None

    def scenario(self, index: int) -> BreathingScenario:
        """Scenario ``index`` (-1 = the nominal scenario)."""
        if index < 0:
            return nominal_scenario(self.data.mean_period_s, self.cover_ms, self.cfg.breathing)
        return self.sampler.scenario(index, self.cover_ms)


#: The context of the last spec this process evaluated, keyed by what determines it.
_LOADED: tuple[tuple, WorkerContext] | None = None


def load_context(spec: RunSpec) -> WorkerContext:
    """Load (once per process) the spot data, plans and objective for ``spec``."""
    global _LOADED
    with_extra = spec.motion != "study"  # only motion beyond the study's needs extra phases
    key = (spec.spot_file, spec.config_file, spec.methods, spec.ipao_start, with_extra)
    if _LOADED is not None and _LOADED[0] == key:
        return _LOADED[1]
    _LOADED = None  # free the previous file's matrices before loading the next
    from ..model.delivery import scenario_cover_ms

    cfg = load_experiment_config(spec.config_file)
    data = read_spot_data(spec.spot_file, extra_dose=with_extra)
    stack = PhaseStack(data.dose_influence)
    data.dose_influence = [stack.phase_matrix(p) for p in range(stack.n_phases)]
    extended = None
    if data.extra_dose is not None and data.extra_dose[0]:
        amps, mats = data.extra_dose
        # the extra matrices lie right after the phases in the same buffers: a view, no copy
        extended = (PhaseStack(data.dose_influence + list(mats)), tuple(amps))
    data.extra_dose = None
    plans, plan_spots = {}, {}
    for m in spec.methods:
        p = read_plan(spec.spot_file, spec.ipao_start if m == "ipao" else m, data.n_spots)
        plans[m] = p.weights
        plan_spots[m] = p.spots  # None: every spot; else the filtered plan's spot set
    # the signal length depends on every stored plan, not on the methods asked for, so that
    # every run on this file draws the very same scenarios
    # (not 4dro-robust, made after the study: a stored one must not change the study's draws;
    # the cover is twice the longest plan plus 30 s, which 4dro-robust fits, checked below)
    stored = [(p.weights, p.spots) for p in (read_plan(spec.spot_file, m, data.n_spots)
                                             for m in list_plans(spec.spot_file)
                                             if m in METHODS + ("imported",))]
    cover = scenario_cover_ms(data.spots, stored, cfg.timing)
    for m in spec.methods:
        need = scenario_cover_ms(data.spots, [(plans[m], plan_spots[m])], cfg.timing)
        if np.any((need - 30000.0) / 2.0 > cover - 30000.0):
            raise IpaoError(f"{spec.spot_file}: plan '{m}' takes longer to deliver than the "
                            "breathing signal the study's plans sample")
    sampler = CycleSampler(data.mean_period_s, data.sd_period_s, cfg.breathing, spec.seed, data.name)
    ctx = WorkerContext(cfg, data, stack, plans, plan_spots, cover, sampler,
                        ObjectiveSet.from_spot_data(cfg, data),
                        dvh_grid(cfg.evaluation.dvh_max_gy, cfg.evaluation.dvh_step_gy),
                        extended)
    _warm_up_layer_solver(ctx)
    _LOADED = (key, ctx)
    return ctx


#: The beyond-the-study models of the last spec this process evaluated.
_MODELS: tuple[tuple, tuple] | None = None


def _beyond_models(spec: RunSpec, ctx: WorkerContext) -> tuple:
    """``(scenarios, timing_sampler, stack, extra_amplitudes)`` of ``spec``: the motion source
    of sampled scenarios (None = the study's sampler), the true-timing sampler (None = nominal
    timing), and the phase stack with the file's extra-amplitude phases after the 10 (motion
    other than the study's only; else ``ctx.stack`` and ())."""
    global _MODELS
    from ..model.delivery import TimingSampler
    from ..model.motion import IrregularSampler, RecordedScenarios, read_motion_trace

    key = (spec.spot_file, spec.config_file, spec.motion, spec.timing, spec.motion_trace,
           spec.motion_cm, spec.seed)
    if _MODELS is not None and _MODELS[0] == key:
        return _MODELS[1]
    cfg, data = ctx.cfg, ctx.data
    source = None
    if spec.motion == "irregular":
        source = IrregularSampler(data.mean_period_s, data.sd_period_s, cfg.breathing, spec.seed,
                                  data.name, cfg.motion.irregular, spec.motion_cm)
    elif spec.motion == "recorded":
        source = RecordedScenarios(read_motion_trace(spec.motion_trace),
                                   cfg.motion.recorded.scenario_offset_s, spec.motion_trace,
                                   cfg.breathing.nominal_shape_n)
    timing = (TimingSampler(cfg.timing_uncertainty, cfg.timing.energy_switch_ms, data.name)
              if spec.timing == "uncertain" else None)
    stack, extra = ctx.stack, ()
    if spec.motion != "study" and ctx.extended is not None:
        stack, extra = ctx.extended
    _MODELS = (key, (source, timing, stack, tuple(extra)))
    return _MODELS[1]


#: The perturbed doses this process holds, by (spot file, scenario name): the run's truth and
#: the error scenarios of IPAO's model, one copy each even when the truth is one of them.
_ERROR_DOSE: dict[tuple[str, str], PhaseStack] = {}
#: IPAO's expectation model of the last variant with model errors: (stack, objective).
_MODEL: tuple[tuple, tuple] | None = None


def _error_doses(spec: RunSpec) -> dict[str, PhaseStack]:
    """The perturbed doses ``spec`` needs (its truth, and its IPAO model's error scenarios), by
    name; those the last run held and this one does not are freed before any is read (P114: 4.9
    GB each)."""
    from ..core.store import read_uncertainty_dose
    from ..dose.uncertainty import parse_scenario

    names = [parse_scenario(spec.uncertainty).name] if spec.uncertainty else []
    if "ipao" in spec.methods:
        names += [e for e in spec.model_errors if e not in names]
    keys = [(spec.spot_file, n) for n in names]
    for key in [k for k in _ERROR_DOSE if k not in keys]:
        del _ERROR_DOSE[key]
    for key in keys:
        if key not in _ERROR_DOSE:
            _ERROR_DOSE[key] = PhaseStack(read_uncertainty_dose(*key)[1])
    return {k[1]: _ERROR_DOSE[k] for k in keys}


def _truth_stack(spec: RunSpec) -> PhaseStack | None:
    """The dose the patient receives under ``spec.uncertainty`` (None: the nominal)."""
    if not spec.uncertainty:
        return None
    from ..dose.uncertainty import parse_scenario
    return _error_doses(spec)[parse_scenario(spec.uncertainty).name]


def _ipao_model(spec: RunSpec, ctx: WorkerContext):
    """IPAO's dose model and objective for a variant with ``model_errors``: the nominal and
    those scenarios' rows end to end (:class:`ipao.dose.scenario_stack.ScenarioStack`, sharing
    the run's nominal stack and truth), with the mean of the objective over them
    (docs/method.md §7.5.3)."""
    global _MODEL
    from ..dose.scenario_stack import ScenarioStack

    doses = _error_doses(spec)
    members = [ctx.stack] + [doses[e] for e in spec.model_errors]
    key = (spec.spot_file, tuple(id(m) for m in members))
    if _MODEL is None or _MODEL[0] != key:
        _MODEL = None
        _MODEL = (key, (ScenarioStack(members), ctx.objset.expectation(len(members))))
    return _MODEL[1]


def _warm_up_layer_solver(ctx: WorkerContext) -> None:
    """Compile the layer solver's numba kernels before any timed solve.

    On a fresh install (empty numba cache) the first layer solve of a process took 37 s of
    compilation (P101, measured); a treatment controller would be warmed up before the beam
    is on, and the per-layer solve times must measure the solve. A three-spot problem on the
    first layer of the spot table, discarded; it changes no state, so results are unchanged.
    """
    from ..optimize.layer import solve_layer

    first = np.flatnonzero(ctx.data.spots.layer == ctx.data.spots.layer[0])[:3]
    if first.size == 0:
        return
    solve_layer(ctx.objset, np.zeros(ctx.stack.n_vox), ctx.stack, first,
                np.zeros(first.size, dtype=np.int64), np.ones(first.size),
                ctx.cfg.min_spot_weight_mu, max_iter=2)


def evaluate_chunk(task: tuple[RunSpec, tuple[int, ...]]) -> dict[str, np.ndarray]:
    """Evaluate all methods on scenarios ``task[1]``; returns column arrays (see merge)."""
    from ..optimize.ipao import experiment_ipao_settings, run_ipao, variant_settings
    from .replay import replay

    spec, indices = task
    ctx = load_context(spec)
    data, stack, cfg = ctx.data, ctx.stack, ctx.cfg
    source, timing_sampler, stack, extra = _beyond_models(spec, ctx)
    # under a setup / range error every plan is delivered on the perturbed dose (the truth);
    # IPAO's controller keeps planning on its model (the nominal dose, or its expectation)
    truth = _truth_stack(spec)
    delivered_on = stack if truth is None else truth
    model_stack, model_objset = (_ipao_model(spec, ctx) if spec.model_errors and "ipao" in spec.methods
                                 else (stack, ctx.objset))
    ipao_truth = truth if truth is not None else (None if model_stack is stack else stack)
    if spec.variant is None:
        predictor = Predictor(spec.predictor, data.mean_period_s)
    else:
        predictor = Predictor(spec.variant.predictor, data.mean_period_s, spec.variant.future_cycles,
                              cfg.breathing.amplitude_mean, cfg.breathing.nominal_shape_n)
    if extra:
        predictor = dataclasses.replace(predictor, extra_amplitudes=extra)
    rows: dict[str, list] = {k: [] for k in ["scenario", "method", *metric_columns(),
                                             "delivery_time_s", "objective"]}
    dvhs, layers, timings, cycles = [], {}, {}, {}
    for index in indices:
        # the nominal scenario (-1) keeps the nominal breathing and timing under every model
        scen = ctx.scenario(index) if source is None or index < 0 else source.scenario(index, ctx.cover_ms)
        if extra:
            scen = dataclasses.replace(scen, extra_amplitudes=extra)
        true = None if timing_sampler is None or index < 0 else timing_sampler.draw(index, data.spots)
        for method in spec.methods:
            if method == "ipao":
                settings = experiment_ipao_settings(cfg, predictor, spec.ipao_solver, spec.ipao_budget)
                if spec.variant is not None:
                    settings = variant_settings(settings, spec.variant, cfg, data.mean_period_s)
                if spec.ipao_clock != "nominal":
                    settings = dataclasses.replace(settings, clock=spec.ipao_clock)
                dl = run_ipao(model_stack, data.spots, model_objset, ctx.plans[method], scen,
                              cfg.timing, settings, ctx.plan_spots[method], true, ipao_truth)
                lay = dl.layers
                for k in LAYER_COLUMNS:
                    layers.setdefault(k, []).append(lay[k])
                layers.setdefault("scenario", []).append(np.full(lay["layer"].size, index))
                timings.setdefault("scenario", []).append(np.full(lay["layer"].size, index))
                timings.setdefault("layer", []).append(lay["layer"])
                timings.setdefault("solve_ms", []).append(lay["solve_ms"])
            else:
                dl = replay(delivered_on, data.spots, ctx.plans[method], scen, cfg.timing,
                            ctx.plan_spots[method], true)
            met = scenario_metrics(dl.dose, data.rois, data.voxel_volume)
            rows["scenario"].append(index)
            rows["method"].append(method)
            for k, v in met.items():
                rows[k].append(v)
            rows["delivery_time_s"].append(dl.delivery_time_s)
            rows["objective"].append(ctx.objset.value(dl.dose))
            ctv = data.rois["CTV"]
            dvhs.append(dvh(dl.dose[ctv], data.voxel_volume[ctv], ctx.dvh_grid_gy))
        if index >= 0 and spec.motion != "recorded":
            for k, v in cycles_table([scen]).items():
                cycles.setdefault(k, []).append(v)
            if spec.motion == "irregular":
                for k, v in _irregular_columns(scen).items():
                    cycles.setdefault(k, []).append(v)
    out = {f"row_{k}": np.asarray(v) for k, v in rows.items()}
    out["row_method"] = np.asarray(rows["method"], dtype="U16")  # 4dro-robust: 11
    out["dvh"] = np.asarray(dvhs, dtype=np.float64)
    for prefix, table in (("layer_", layers), ("timing_", timings), ("cycle_", cycles)):
        for k, v in table.items():
            out[prefix + k] = np.concatenate(v)
    return out


def _irregular_columns(scen: BreathingScenario) -> dict[str, np.ndarray]:
    """Per cycle of an ``irregular`` scenario (the order of :func:`cycles_table`): its pause,
    s, and its field's baseline drift, amplitude units per minute."""
    pause, drift = [], []
    for fb in scen.fields:
        c = fb.amplitude.size
        pause.append(np.zeros(c) if fb.pause_ms is None else fb.pause_ms / 1000.0)
        drift.append(np.full(c, 60000.0 * fb.drift_per_ms))
    return {"pause_s": np.concatenate(pause), "drift_per_min": np.concatenate(drift)}


# ---- driver side ---------------------------------------------------------------------------


def _plan_digest(spot_file: str, methods: tuple[str, ...], n_spots: int,
                 min_weight: float, ipao_start: str = "4dro") -> dict[str, str]:
    """Hash of every plan the run uses (weights and spot set); refuses plans with weights below
    the minimum on their spot set, and warns about a plan made with another budget than the
    study's (its rows, and IPAO's when it is IPAO's start, are then not the study's)."""
    out = {}
    for m in sorted(set(ipao_start if x == "ipao" else x for x in methods)):
        plan = read_plan(spot_file, m, n_spots)
        budget = str(plan.attrs.get("budget", "study"))
        if budget != "study":
            role = " (IPAO starts from it)" if m == ipao_start and "ipao" in methods else ""
            log.warning("%s: plan '%s'%s was optimized with budget '%s', not the study's",
                        spot_file, m, role, budget)
        w = plan.weights[plan.spot_index]
        if w.min() < min_weight * (1.0 - 1e-9):
            raise IpaoError(f"{spot_file}: plan '{m}' has {int((w < min_weight).sum())} weights below "
                            f"the minimum spot weight {min_weight} MU (smallest {w.min():.4g} MU)")
        # the grid vector (0 outside the spot set) identifies weights and spot set together
        out[m] = hashlib.sha256(np.ascontiguousarray(plan.weights).tobytes()).hexdigest()[:16]
    return out


def _save_chunk(path: Path, result: dict[str, np.ndarray]) -> None:
    with atomic_output(path, "wb") as fh:
        np.savez(fh, **result)


def _load_chunk(path: Path) -> dict[str, np.ndarray]:
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def _chunk_problem(path: Path, indices: tuple[int, ...], methods: tuple[str, ...],
                   n_grid: int) -> str | None:
    """Why the checkpoint ``path`` cannot be trusted for scenarios ``indices``, or None.

    A chunk must be a readable npz whose rows are exactly ``indices`` x ``methods`` in order,
    with finite numeric metrics and one DVH of ``n_grid`` points per row.
    """
    if not path.is_file():
        return "not a regular file"
    try:
        r = _load_chunk(path)
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, KeyError) as exc:
        return f"unreadable ({str(exc).splitlines()[0][:60] if str(exc) else type(exc).__name__})"
    n_rows = len(indices) * len(methods)
    want_scen = np.repeat(np.asarray(indices), len(methods))
    want_meth = np.tile(np.asarray(methods), len(indices))
    need = ["row_scenario", "row_method", *(f"row_{k}" for k in metric_columns()),
            "row_delivery_time_s", "row_objective", "dvh"]
    missing = [k for k in need if k not in r]
    if missing:
        return f"missing {', '.join(missing[:3])}"
    if r["row_scenario"].shape != (n_rows,) or r["row_scenario"].dtype.kind not in "iu" \
            or not np.array_equal(r["row_scenario"], want_scen):
        return "scenario column does not match the chunk"
    if r["row_method"].dtype.kind != "U" or r["row_method"].shape != (n_rows,) \
            or not np.array_equal(r["row_method"], want_meth):
        return "method column does not match the run"
    for k in need[2:-1]:
        v = r[k]
        if v.shape != (n_rows,) or v.dtype.kind not in "iuf" or not np.all(np.isfinite(v)):
            return f"column {k[4:]} is not {n_rows} finite numbers"
    if r["dvh"].shape != (n_rows, n_grid) or r["dvh"].dtype.kind != "f":
        return f"DVH block has shape {r['dvh'].shape}, expected ({n_rows}, {n_grid})"
    if "ipao" in methods:
        for k in ("layer_scenario", "layer_layer", "layer_objective", "layer_iterations",
                  "layer_predicted_correct", "layer_signal_correct"):
            if k not in r or r[k].ndim != 1 or r[k].dtype.kind not in "iuf" \
                    or r[k].shape != r["layer_scenario"].shape:
                return f"IPAO layer table {k} missing or inconsistent"
    return None


def _discard(path: Path) -> None:
    """Remove a checkpoint entry (a file, or a directory someone put in its place)."""
    if path.is_dir() and not path.is_symlink():
        shutil.rmtree(path)
    else:
        path.unlink(missing_ok=True)


def _read_manifest(path: Path) -> dict | str:
    """The stored manifest, or a string saying why it is damaged."""
    if not path.is_file():
        return "is not a regular file"
    try:
        old = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        return f"is damaged ({str(exc).splitlines()[0][:60]})"
    if not isinstance(old, dict):
        return "is not a JSON object"
    return old


@contextlib.contextmanager
def output_lock(out_dir: Path):
    """Hold an advisory lock (``flock``) on the directory ``out_dir`` for one evaluate run.

    A second ``ipao evaluate`` into the same directory fails at once with a one-line error
    instead of interleaving its checkpoints with the first one's. The lock is taken on the
    directory itself, so no lock file is left behind; the kernel drops it when the process
    ends, however it ends.
    """
    try:
        fd = os.open(out_dir, os.O_RDONLY | os.O_DIRECTORY)
    except OSError as exc:
        raise IpaoError(f"{out_dir}: cannot open output directory ({exc.strerror})") from None
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            raise IpaoError(f"{out_dir}: another `ipao evaluate` is writing into this directory; "
                            "wait for it to finish or use another --out") from None
        except OSError:
            pass  # file systems without flock: run unlocked, as before
        yield
    finally:
        os.close(fd)


def named_ipao_method(methods: tuple[str, ...], ablation: str | None) -> tuple[tuple[str, ...], str | None]:
    """``-m ipao-NAME``: IPAO as the controller variant NAME of the ablation file (its files
    are named after NAME, and the report labels its rows ``ipao-NAME``), the same as
    ``-m ipao --ablation NAME``. The named field-horizon method of docs/method.md §7.5.2 is one
    of these. Such a method runs alone (one IPAO controller per run); other names pass through.
    """
    named = [m for m in methods if m.startswith("ipao-")]
    if not named:
        return methods, ablation
    if len(methods) > 1:
        raise IpaoError(f"{named[0]} runs alone: evaluate it with `-m {named[0]}` and the other "
                        f"methods in a run of their own (both see the same scenarios)")
    name = named[0][len("ipao-"):]
    if ablation is not None and ablation != name:
        raise IpaoError(f"-m {named[0]} and --ablation {ablation} name different IPAO variants")
    return ("ipao",), name


def evaluate_file(spot_file: str | Path, out_dir: str | Path, methods: tuple[str, ...] = METHODS,
                  n_scenarios: int | None = None, predictor: str = "study",
                  config_file: str | Path | None = None, executor=None, force: bool = False,
                  progress: bool = True, ipao_solver: str = "newton",
                  ipao_budget: str = "study", ablation: str | None = None,
                  ablations_file: str | Path | None = None, motion: str = "study",
                  timing: str = "nominal", ipao_clock: str = "nominal",
                  motion_trace: str | Path | None = None, ipao_start: str = "4dro",
                  uncertainty: str = "") -> dict:
    """Evaluate ``methods`` on the nominal and ``n_scenarios`` sampled scenarios.

    With ``ablation`` (a name in ``ablations_file``, default data/ablations.toml) only IPAO
    runs, with that variant of the controller, and the files are named after the ablation.
    ``motion``, ``timing``, ``ipao_clock`` and ``motion_trace``: the models beyond the study
    (docs/method.md §3.7, §5.1); the defaults are the study's. ``ipao_start``: the stored
    plan IPAO starts from (``4dro``, or e.g. ``imported``: a planning system's plan); the
    files of a start other than 4DRO carry ``-from-<plan>`` in their name. ``uncertainty``:
    one setup / range error scenario (:mod:`ipao.dose.uncertainty`; its perturbed dose stored
    by ``ipao generate --uncertainty``) every plan is delivered on while IPAO's controller
    plans on its model; the files carry ``-<scenario>`` in their name.

    Returns a summary dict (files written, scenarios per second, ...). Raises
    :class:`IpaoError` for bad options, a missing plan, or an existing run with other settings
    (unless ``force``), or another evaluate writing into ``out_dir`` at the same time. Damaged
    checkpoints are recomputed; a damaged manifest needs ``force``.
    """
    spot_file = str(spot_file)
    methods = tuple(dict.fromkeys(methods))  # -m 4dro,4dro: every row once
    methods, ablation = named_ipao_method(methods, ablation)
    config_file = str(config_file) if config_file else str(default_experiment_path())
    unknown = [m for m in methods if m not in METHODS + EXTRA_PLANS]
    if unknown or not methods:
        raise IpaoError(f"unknown method(s) {', '.join(unknown) or '(none)'}; known: "
                        f"{', '.join(METHODS + EXTRA_PLANS)}")
    if ipao_start != "4dro" and ablation is not None:
        raise IpaoError("--ipao-start and --ablation both choose IPAO's start plan: give one")
    if predictor not in PREDICTORS:
        raise IpaoError(f"unknown predictor '{predictor}' (known: {', '.join(PREDICTORS)})")
    variant = None
    if ablation is not None:
        variants = load_ablations(ablations_file)
        if ablation not in variants:
            raise IpaoError(f"unknown ablation '{ablation}' (known: {', '.join(variants)})")
        if tuple(methods) != ("ipao",):
            raise IpaoError("--ablation runs IPAO only: use --methods ipao")
        variant = variants[ablation]
        predictor = variant.predictor
    cfg: ExperimentConfig = load_experiment_config(config_file)
    n_scenarios = cfg.evaluation.scenarios if n_scenarios is None else int(n_scenarios)
    if n_scenarios < 1:
        raise IpaoError(f"--scenarios must be >= 1, got {n_scenarios}")
    meta = read_spot_data(spot_file, matrices=False)
    error_manifest = _uncertainty_manifest(spot_file, uncertainty, variant, motion)
    uncertainty = error_manifest.get("uncertainty", {}).get("scenario", "")
    beyond = _beyond_manifest(spot_file, meta, cfg, motion, timing, ipao_clock, motion_trace,
                              n_scenarios)
    spec = RunSpec(spot_file, config_file, tuple(methods), predictor, n_scenarios,
                   cfg.seeds.evaluation, ipao_solver, ipao_budget, variant, ablation or "",
                   motion, timing, ipao_clock, str(motion_trace or ""),
                   float(beyond.get("motion", {}).get("motion_cm", 0.0)), str(ipao_start),
                   str(uncertainty))
    digests = _plan_digest(spot_file, methods, meta.n_spots, cfg.min_spot_weight_mu, spec.ipao_start)
    _check_signal_length(spot_file, meta, cfg)
    out_dir = Path(out_dir)
    parts = out_dir / f"parts-{spec.run_tag}"
    manifest = {"phantom": meta.name, "spot_data_created": str(meta.provenance.get("created_utc", "")),
                "n_spots": meta.n_spots, "config_hash": config_hash(cfg), "plans": digests,
                "methods": list(methods), "predictor": predictor, "seed": cfg.seeds.evaluation,
                "chunk": CHUNK, "ipao_solver": ipao_solver, "ipao_budget": ipao_budget,
                "ipao_source": source_fingerprint()}
    if variant is not None:
        # a key at its default is left out, so a run made before the key existed stays valid
        manifest["ablation"] = {"name": ablation, **{
            k: v for k, v in dataclasses.asdict(variant).items()
            if not (k == "model_errors" and not v)}}
    manifest.update(error_manifest)
    manifest.update(beyond)  # nothing for the study's models: their manifest is unchanged
    if spec.start_plan != "4dro":
        manifest["ipao_start"] = spec.start_plan
    man_path = parts / "manifest.json"
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise IpaoError(f"{out_dir}: cannot create output directory ({exc.strerror})") from None
    with output_lock(out_dir):
        return _evaluate_locked(out_dir, parts, man_path, manifest, spec, cfg, meta, methods,
                                n_scenarios, predictor, executor, force, progress)


def _beyond_manifest(spot_file: str, meta, cfg: ExperimentConfig, motion: str, timing: str,
                     ipao_clock: str, motion_trace, n_scenarios: int) -> dict:
    """Check the beyond-the-study options; the manifest entries that record them (none for
    the study's models). One-line :class:`IpaoError` for bad options or a bad trace."""
    from ..model.delivery import scenario_cover_ms
    from ..model.motion import RecordedScenarios, read_motion_trace
    from ..optimize.ipao import CLOCKS

    if motion not in MOTIONS:
        raise IpaoError(f"unknown motion model '{motion}' (known: {', '.join(MOTIONS)})")
    if timing not in TIMINGS:
        raise IpaoError(f"unknown timing model '{timing}' (known: {', '.join(TIMINGS)})")
    if ipao_clock not in CLOCKS:
        raise IpaoError(f"unknown IPAO clock '{ipao_clock}' (known: {', '.join(CLOCKS)})")
    if ipao_clock != "nominal" and timing == "nominal":
        raise IpaoError("--ipao-timing retime needs --timing uncertain (with nominal timing the "
                        "controller's clock is already exact)")
    if (motion == "recorded") != bool(motion_trace):
        raise IpaoError("--motion recorded needs --motion-trace FILE, and --motion-trace needs "
                        "--motion recorded")
    out: dict = {}
    if motion != "study":
        from ..core.store import read_extra_dose
        extra = read_extra_dose(spot_file, matrices=False)[0]
    if motion == "irregular":
        irr = cfg.motion.irregular
        motion_cm = irr.motion_cm
        if motion_cm <= 0.0:
            from ..core.config import load_phantom_config
            from ..core.errors import ConfigError
            try:
                motion_cm = load_phantom_config(meta.name).patient.motion_cm
            except ConfigError:
                motion_cm = 0.0
        if irr.drift_cm_per_min > 0.0 and motion_cm <= 0.0:
            raise IpaoError(f"{spot_file}: phantom '{meta.name}' has no patient table with its motion; "
                            "set motion.irregular.motion_cm (cm at amplitude 1) for the drift")
        out["motion"] = {"model": "irregular", **dataclasses.asdict(irr), "motion_cm": motion_cm,
                         "extra_amplitudes": list(extra)}
    elif motion == "recorded":
        traces = read_motion_trace(motion_trace)
        source = RecordedScenarios(traces, cfg.motion.recorded.scenario_offset_s, str(motion_trace))
        stored = [(p.weights, p.spots) for p in (read_plan(spot_file, m, meta.n_spots)
                                                 for m in list_plans(spot_file) if m in METHODS)]
        if stored:
            source.check(n_scenarios, scenario_cover_ms(meta.spots, stored, cfg.timing))
        digest = hashlib.sha256(Path(motion_trace).read_bytes()).hexdigest()[:16]
        out["motion"] = {"model": "recorded", "trace": str(motion_trace), "trace_sha256": digest,
                         **dataclasses.asdict(cfg.motion.recorded), "extra_amplitudes": list(extra)}
    if timing == "uncertain":
        out["timing"] = {"model": "uncertain", **dataclasses.asdict(cfg.timing_uncertainty),
                         "nominal_energy_switch_ms": cfg.timing.energy_switch_ms,
                         "ipao_clock": ipao_clock}
    return out


def _uncertainty_manifest(spot_file: str, uncertainty: str, variant, motion: str) -> dict:
    """Check ``--uncertainty`` and a variant's ``model_errors`` against the stored perturbed
    dose; the manifest entries that record them (none without either). One-line errors."""
    from ..core.errors import ConfigError
    from ..core.store import read_uncertainty_dose, uncertainty_attrs
    from ..dose.uncertainty import parse_scenario, scenario_list

    out: dict = {}
    try:
        scen = parse_scenario(uncertainty) if uncertainty else None
        errors = scenario_list(variant.model_errors) if variant is not None and variant.model_errors else []
    except ConfigError as exc:
        raise IpaoError(str(exc)) from None
    if (scen is not None or errors) and motion != "study":
        raise IpaoError("--uncertainty and a controller with model errors run with the study's "
                        "breathing (--motion study)")

    def stored(name: str) -> dict:
        attrs = uncertainty_attrs(spot_file, name)
        if attrs is None:
            read_uncertainty_dose(spot_file, name)  # its one-line error names the fix
        return {"scenario": name, "created_utc": str(attrs.get("created_utc", "")),
                "setup_shift_cm": [float(v) for v in np.atleast_1d(attrs["setup_shift_cm"])],
                "range_error": float(attrs["range_error"])}

    if scen is not None and not scen.is_nominal:
        out["uncertainty"] = stored(scen.name)
    if errors:
        out["model_errors"] = [stored(e.name) for e in errors]
    return out


def _check_signal_length(spot_file: str, meta, cfg: ExperimentConfig) -> None:
    """Every field's planned delivery must fit the breathing signal the sampler can draw."""
    from ..model.delivery import scenario_cover_ms

    stored = [(p.weights, p.spots) for p in (read_plan(spot_file, m, meta.n_spots)
                                             for m in list_plans(spot_file) if m in METHODS)]
    if not stored:
        return
    with np.errstate(over="ignore", invalid="ignore"):
        cover = scenario_cover_ms(meta.spots, stored, cfg.timing)
    longest = float(np.max(cover)) if np.size(cover) else 0.0
    if not math.isfinite(longest) or longest > 1000.0 * MAX_SIGNAL_S:
        raise IpaoError(f"{spot_file}: a field of the stored plans would take {longest / 1000.0:.3g} s "
                        f"to deliver (with the breathing margin); more than {MAX_SIGNAL_S:g} s cannot "
                        "be replayed (check the plan weights and the [timing] model)")


def _evaluate_locked(out_dir: Path, parts: Path, man_path: Path, manifest: dict, spec: RunSpec,
                     cfg: ExperimentConfig, meta, methods: tuple[str, ...], n_scenarios: int,
                     predictor: str, executor, force: bool, progress: bool) -> dict:
    """The part of :func:`evaluate_file` that runs under the output-directory lock."""
    from .executors import SerialExecutor

    try:
        parts.mkdir(parents=True, exist_ok=True)
    except (OSError, FileExistsError) as exc:
        raise IpaoError(f"{parts}: cannot create checkpoint directory ({exc.strerror})") from None
    if not parts.is_dir():
        raise IpaoError(f"{parts}: exists and is not a directory")
    if man_path.exists() or man_path.is_symlink():
        old = _read_manifest(man_path)
        if isinstance(old, str) or old != manifest:
            if not force:
                if isinstance(old, str):
                    raise IpaoError(f"{man_path}: checkpoint manifest {old}; use --force to discard "
                                    "the checkpoints")
                diff = sorted(k for k in set(old) | set(manifest) if old.get(k) != manifest.get(k))
                raise IpaoError(f"{parts}: holds results of a different run (differs in: "
                                f"{', '.join(diff)}); use --force to discard them")
            for p in parts.glob("chunk_*.npz"):
                _discard(p)
            _discard(man_path)
    with atomic_output(man_path) as fh:
        fh.write(json.dumps(manifest, indent=1, sort_keys=True))

    indices = [-1, *range(n_scenarios)]
    chunks = [tuple(indices[i:i + CHUNK]) for i in range(0, len(indices), CHUNK)]

    def chunk_path(c):
        return parts / f"chunk_{c[0] + 1:06d}_{c[-1] + 1:06d}.npz"

    n_grid = dvh_grid(cfg.evaluation.dvh_max_gy, cfg.evaluation.dvh_step_gy).size
    todo = []
    for c in chunks:
        p = chunk_path(c)
        if not (p.exists() or p.is_symlink()):
            todo.append(c)
            continue
        problem = _chunk_problem(p, c, spec.methods, n_grid)
        if problem:  # a damaged checkpoint is recomputed, never trusted
            log.warning("recomputing %s: %s", p, problem)
            _discard(p)
            todo.append(c)
    executor = executor or SerialExecutor()
    import time

    from ..core.progress import progress_bar as tqdm
    t0 = time.perf_counter()
    done_before = len(indices) - sum(len(c) for c in todo)
    bar = tqdm(total=len(indices), initial=done_before, disable=not progress, unit="scen",
               desc=f"{meta.name} {'+'.join(methods)} [{spec.run_tag}]")
    try:
        for task, result in executor.run(evaluate_chunk, [(spec, c) for c in todo]):
            _save_chunk(chunk_path(task[1]), result)
            bar.update(len(task[1]))
    finally:
        bar.close()
    elapsed = time.perf_counter() - t0
    files = merge(out_dir, parts, chunks, chunk_path, spec, manifest, cfg)
    return {"files": files, "scenarios": len(indices), "evaluated_now": len(indices) - done_before,
            "seconds": elapsed, "methods": methods, "predictor": predictor, "tag": spec.run_tag}


def merge(out_dir: Path, parts: Path, chunks, chunk_path, spec: RunSpec, manifest: dict,
          cfg: ExperimentConfig) -> list[Path]:
    """Concatenate the chunk files in scenario order into the result tables."""
    import pandas as pd

    loaded = [_load_chunk(chunk_path(c)) for c in chunks]

    def cat(key):
        arrs = [r[key] for r in loaded if key in r]
        return np.concatenate(arrs) if arrs else np.empty(0)

    pred = spec.run_tag
    header = (f"ipao evaluate phantom={manifest['phantom']} predictor={pred} "
              f"seed={manifest['seed']} config_hash={manifest['config_hash']} "
              f"plans={json.dumps(manifest['plans'], sort_keys=True)} "
              f"ipao={provenance()['ipao_version']} git={provenance()['git_commit']}")
    for key in ("motion", "timing"):  # models beyond the study, with their parameters and seeds
        if key in manifest:
            header += f" {key}={json.dumps(manifest[key], sort_keys=True)}"
    cols = ["scenario", "method", *metric_columns(), "delivery_time_s", "objective"]
    frame = pd.DataFrame({c: cat(f"row_{c}") for c in cols})
    frame.insert(0, "phantom", manifest["phantom"])
    frame.insert(3, "predictor", np.where(frame["method"] == "ipao", pred, ""))
    files = []
    p = out_dir / f"scenarios_{pred}.csv"
    write_frame_atomic(p, frame, header)
    files.append(p)
    grid = dvh_grid(cfg.evaluation.dvh_max_gy, cfg.evaluation.dvh_step_gy)
    p = out_dir / f"dvh_{pred}.h5"
    with atomic_output(p, "wb") as fh, h5py.File(fh, "w", track_order=False) as h5:
        h5.attrs["phantom"] = manifest["phantom"]
        h5.attrs["predictor"] = pred
        h5.attrs["manifest"] = json.dumps(manifest, sort_keys=True)
        h5.create_dataset("dose_grid_gy", data=grid, track_times=False)
        h5.create_dataset("scenario", data=frame["scenario"].to_numpy(), track_times=False)
        h5.create_dataset("method", data=frame["method"].to_numpy().astype("S8"), track_times=False)
        h5.create_dataset("ctv_dvh", data=cat("dvh").astype(np.float32), track_times=False,
                          compression="gzip", compression_opts=4)
    files.append(p)
    if "ipao" in spec.methods:
        lay = pd.DataFrame({"scenario": cat("layer_scenario"),
                            **{k: cat(f"layer_{k}") for k in LAYER_COLUMNS}})
        p = out_dir / f"layers_{pred}.csv"
        write_frame_atomic(p, lay, header)
        files.append(p)
        tim = pd.DataFrame({"scenario": cat("timing_scenario"), "layer": cat("timing_layer"),
                            "solve_ms": cat("timing_solve_ms")})
        p = out_dir / f"timings_{pred}.csv"
        write_frame_atomic(p, tim, header + " (wall times: not reproducible)")
        files.append(p)
    if spec.motion == "recorded":  # the trace is the record of the breathing
        return files
    columns = CYCLE_COLUMNS + (("pause_s", "drift_per_min") if spec.motion == "irregular" else ())
    cyc = pd.DataFrame({k: cat(f"cycle_{k}") for k in columns})
    name = "cycles.csv" if spec.motion == "study" else f"cycles{model_suffix(spec.motion)}.csv"
    p = out_dir / name
    what = f"ipao evaluate breathing cycles phantom={manifest['phantom']} seed={manifest['seed']}"
    if "motion" in manifest:
        what += f" motion={json.dumps(manifest['motion'], sort_keys=True)}"
    write_frame_atomic(p, cyc, what)
    files.append(p)
    return files


def scenarios_per_second(summary: dict) -> float:
    s = summary["seconds"]
    return summary["evaluated_now"] / s if s > 0 and math.isfinite(s) else float("nan")
