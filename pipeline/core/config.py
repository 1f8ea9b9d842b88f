"""Typed, validated configuration read from TOML.

Two kinds of file live in ``data/``:

* ``data/phantoms/<name>.toml`` — one per phantom: the patient-table values of the study
  (motion, breathing period statistics, CTV volume, target spot count), the anatomy and the
  plan geometry;
* ``data/experiment.toml`` — the study: objectives, delivery-time model, minimum spot weight,
  prescription, optimizer budgets, scenario count and seeds.

Every value is checked on load. An unknown key, a missing required key, a wrong type or an
out-of-range value raises :class:`ipao.errors.ConfigError` whose one-line message names the file,
the dotted key and the allowed range.

Size: one schema: the dataclass of every TOML table beside the builder that reads and checks
them (``check``, ``build``, ``read_toml``), so that each key's type, range and meaning is in one
file; the builder becomes its own room when a second file format needs it.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import re
import tomllib
import types
import typing
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .errors import ConfigError
from .schema import REQUIRED_ROIS


def _packaged_data() -> Path:
    """The default configuration shipped with ipao: the package data ``ipao/defaults`` of an
    installed wheel, or, in a source checkout (editable install), the repository's ``data/``,
    which that package data is built from."""
    installed = Path(__file__).resolve().parents[1] / "defaults"
    return installed if installed.is_dir() else Path(__file__).resolve().parents[2] / "data"


PACKAGED_DATA = _packaged_data()
PHANTOM_NAMES = ("P101", "P111", "P114", "tiny")

# ---- limits of what the code can allocate and compute (one place; see each use) -------------
# Breathing signal sampled per field and scenario, s: the cycle sampler draws cover / period
# cycles per field, so the signal must be bounded; an hour is ~60 times a real field.
MAX_SIGNAL_S = 3600.0
# Sampled scenarios of one evaluation: every row keeps a DVH of up to MAX_DVH_POINTS floats.
MAX_SCENARIOS = 100_000
# Points of the fixed DVH dose grid: (scenarios + 1) x methods rows of this many float64 are
# merged in memory, 10^4 points keep 500 scenarios x 4 methods below 200 MB.
MAX_DVH_POINTS = 10_001
# Shortest breathing period the sampler may draw (mu - 2 sd), s: it draws cycles until the
# signal covers the delivery, so a period near 0 never ends. Human breathing is 2-10 s.
MIN_PERIOD_S = 0.5
# Worst-case dose rate of the delivery-time model alpha(0) = a / b^c + d, ms per MU.
MAX_MS_PER_MU = 1.0e4


def user_data_dir() -> Path | None:
    """The user's data directory, ``$IPAO_DATA`` (also set by ``ipao --data DIR``), or None."""
    env = os.environ.get("IPAO_DATA", "").strip()
    return Path(env) if env else None


def data_file(relative: str) -> Path:
    """A configuration file: the user's copy in ``$IPAO_DATA`` if it has one, else the packaged.

    ``relative`` is a path inside the data directory, e.g. ``"experiment.toml"`` or
    ``"phantoms/P101.toml"``.
    """
    user = user_data_dir()
    if user is not None and (user / relative).exists():
        return user / relative
    return PACKAGED_DATA / relative


def output_data_dir() -> Path:
    """Where generated spot data goes by default: ``$IPAO_DATA``, else ``./data``."""
    return user_data_dir() or Path("data")


def default_experiment_path() -> Path:
    """The experiment configuration used when none is given."""
    return data_file("experiment.toml")


def phantom_dirs() -> list[Path]:
    """Folders searched for ``<name>.toml`` phantoms: the user's first, then the packaged."""
    user = user_data_dir()
    dirs = [user / "phantoms"] if user is not None else []
    return [*dirs, PACKAGED_DATA / "phantoms"]



def check(lo: float | None = None, hi: float | None = None, *, choices: tuple | None = None,
          lo_open: bool = False, doc: str = "", axis: str = "") -> dict:
    """Field metadata: allowed closed range ``[lo, hi]`` (``lo_open`` makes it ``(lo, hi]``);
    ``axis``: for a key of :class:`IpaoVariant`, the ablation study's axis it varies."""
    return {"lo": lo, "hi": hi, "choices": choices, "lo_open": lo_open, "doc": doc, "axis": axis}


def _range_text(meta: dict) -> str:
    if meta.get("choices") is not None:
        return "one of " + ", ".join(repr(c) for c in meta["choices"])
    lo, hi = meta.get("lo"), meta.get("hi")
    left = "(" if meta.get("lo_open") else "["
    return f"{left}{'-inf' if lo is None else lo}, {'inf' if hi is None else hi}]"


def _in_range(value: float, meta: dict) -> bool:
    lo, hi = meta.get("lo"), meta.get("hi")
    if lo is not None and (value < lo or (meta.get("lo_open") and value == lo)):
        return False
    return hi is None or value <= hi


def _convert(value: Any, tp: Any, where: str, meta: dict) -> Any:
    """Convert a TOML value to the annotated type ``tp`` and check its range."""
    origin = typing.get_origin(tp)
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: expected a table")
        return None  # handled by the caller (needs the file name)
    if origin in (tuple, list):
        args = typing.get_args(tp)
        item_tp = args[0]
        if not isinstance(value, list):
            raise ConfigError(f"{where}: expected a list, got {type(value).__name__}")
        items = [_convert(v, item_tp, f"{where}[{i}]", meta) for i, v in enumerate(value)]
        return tuple(items) if origin is tuple else items
    if origin is dict:
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: expected a table")
        _, val_tp = typing.get_args(tp)
        return {k: _convert(v, val_tp, f"{where}.{k}", meta) for k, v in value.items()}
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected true or false, got {value!r}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: expected an integer, got {value!r}")
    elif tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(f"{where}: expected a number, got {value!r}")
        value = float(value)
        if not math.isfinite(value):
            raise ConfigError(f"{where}: must be finite, got {value!r}")
    elif tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a string, got {value!r}")
    choices = meta.get("choices")
    if choices is not None and value not in choices:
        raise ConfigError(f"{where} = {value!r} is not allowed; allowed: {_range_text(meta)}")
    if tp in (int, float) and not _in_range(value, meta):
        raise ConfigError(f"{where} = {value!r} is out of range; allowed: {_range_text(meta)}")
    return value


def _toml_type(value: Any) -> str:
    """How a parsed TOML value is named in messages."""
    names = {bool: "a boolean", int: "an integer", float: "a number", str: "a string",
             list: "an array", dict: "a table"}
    return names.get(type(value), type(value).__name__)


def build(cls: type, table: dict, source: str, prefix: str = "") -> Any:
    """Build dataclass ``cls`` from a TOML table, validating every key.

    Parameters
    ----------
    cls : dataclass type
        Target type; field metadata made by :func:`check` gives the allowed range.
    table : dict
        Parsed TOML table.
    source : str
        File name, used in error messages.
    prefix : str
        Dotted key of ``table`` within the file.
    """
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    for key in table:
        if key not in fields:
            allowed = ", ".join(sorted(fields))
            raise ConfigError(f"{source}: unknown key '{prefix}{key}' (allowed here: {allowed})")
    kwargs = {}
    for name, f in fields.items():
        where = f"{source}: {prefix}{name}"
        tp = hints[name]
        if isinstance(tp, types.UnionType) or typing.get_origin(tp) is typing.Union:
            tp = next(a for a in typing.get_args(tp) if a is not type(None))
        if name not in table:
            if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
                raise ConfigError(f"{source}: missing required key '{prefix}{name}'")
            continue
        value = table[name]
        if dataclasses.is_dataclass(tp):
            if not isinstance(value, dict):
                raise ConfigError(f"{where}: expected a table")
            kwargs[name] = build(tp, value, source, f"{prefix}{name}.")
        elif typing.get_origin(tp) is list and dataclasses.is_dataclass(typing.get_args(tp)[0]):
            if not isinstance(value, list):
                raise ConfigError(f"{where}: expected an array of tables")
            for i, v in enumerate(value):
                if not isinstance(v, dict):
                    raise ConfigError(f"{where}[{i}]: expected a table, got {_toml_type(v)}")
            kwargs[name] = [build(typing.get_args(tp)[0], v, source, f"{prefix}{name}[{i}].")
                            for i, v in enumerate(value)]
        else:
            kwargs[name] = _convert(value, tp, where, dict(f.metadata))
    obj = cls(**kwargs)
    validate = getattr(obj, "validate", None)
    if validate is not None:
        problem = validate()
        if problem:
            raise ConfigError(f"{source}: {prefix}{problem}")
    return obj


def read_toml(path: str | Path) -> dict:
    """Parse a TOML file, turning every failure into a one-line :class:`ConfigError`."""
    path = Path(path)
    try:
        with path.open("rb") as fh:
            return tomllib.load(fh)
    except FileNotFoundError:
        raise ConfigError(f"{path}: configuration file not found") from None
    except PermissionError:
        raise ConfigError(f"{path}: configuration file is not readable") from None
    except IsADirectoryError:
        raise ConfigError(f"{path}: is a directory, expected a TOML file") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: TOML syntax error: {exc}") from None
    except UnicodeDecodeError:
        raise ConfigError(f"{path}: not a UTF-8 text file") from None


def config_hash(obj: Any) -> str:
    """Stable short hash (sha256, 16 hex digits) of a configuration object.

    Fields an object lists in ``UNHASHED`` are left out: the beyond-the-study models of the
    experiment configuration (``[timing_uncertainty]``, ``[motion]``) do not change plans or the
    study's evaluation, so files made before they existed keep their hash; an evaluation that
    uses them records their parameters in its own manifest instead.
    """
    table = dataclasses.asdict(obj)
    for name in getattr(obj, "UNHASHED", ()):
        table.pop(name, None)
    text = json.dumps(table, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def stream_key(name: str) -> int:
    """Stable 32-bit integer for a name, to mix into seeds (independent of Python's hash seed)."""
    return zlib.crc32(name.encode())


# --------------------------------------------------------------------------------------------
# Experiment configuration
# --------------------------------------------------------------------------------------------

ROI_NAMES = REQUIRED_ROIS  # the ROIs an objective may name: those every spot file has


@dataclass(frozen=True)
class Objective:
    """One RayStation-style objective term (docs/method.md §6)."""

    roi: str = field(metadata=check(choices=ROI_NAMES))
    kind: str = field(metadata=check(choices=("min", "max")))
    dose_gy: float = field(metadata=check(0.0, 100.0, lo_open=True))
    weight: float = field(metadata=check(0.0, 1e9, lo_open=True))
    robust: bool = False


@dataclass(frozen=True)
class DeliveryTimeModel:
    """Pfeiler et al. 2018 delivery-time model (spec section 4); times in ms, lengths in cm."""

    # alpha(x) = dose_rate_a / (x + dose_rate_b) ** dose_rate_c + dose_rate_d   (ms per MU)
    dose_rate_a: float = field(default=2588.986, metadata=check(0.0, 1.0e6))
    dose_rate_b: float = field(default=1.256, metadata=check(0.0, 1.0e6, lo_open=True))
    dose_rate_c: float = field(default=16.721, metadata=check(0.0, 100.0))
    dose_rate_d: float = field(default=4.995, metadata=check(0.0, 1.0e6))
    # beta^y(dy) = scan_y_slope * dy + scan_y_offset; beta^z likewise (ms, dy in cm)
    scan_y_slope: float = field(default=0.3125, metadata=check(0.0, 10000.0))
    scan_y_offset: float = field(default=2.2187, metadata=check(0.0, 10000.0))
    scan_z_slope: float = field(default=3.1250, metadata=check(0.0, 10000.0))
    scan_z_offset: float = field(default=1.9375, metadata=check(0.0, 10000.0))
    energy_switch_ms: float = field(default=1230.0, metadata=check(0.0, 60000.0))

    def validate(self) -> str | None:
        # alpha(x) is largest at x = 0; computed in logs so that huge exponents cannot overflow
        a, b, c, d = self.dose_rate_a, self.dose_rate_b, self.dose_rate_c, self.dose_rate_d
        log_peak = math.log(a) - c * math.log(b) if a > 0 else -math.inf
        if log_peak > math.log(MAX_MS_PER_MU) or d > MAX_MS_PER_MU:
            return (f"dose_rate_*: the dose rate at small weights, a / b^c + d, exceeds "
                    f"{MAX_MS_PER_MU:g} ms per MU")
        return None


@dataclass(frozen=True)
class BreathingModel:
    """Per-cycle amplitude and shape distribution (spec section 2)."""

    amplitude_mean: float = field(default=1.0, metadata=check(0.0, 10.0, lo_open=True))
    amplitude_sd: float = field(default=0.05, metadata=check(0.0, 1.0))
    # at most 2: the patient tables guarantee mu_tau - 2 sigma_tau >= MIN_PERIOD_S, not more
    truncation_sd: float = field(default=2.0, metadata=check(0.0, 2.0, lo_open=True))
    shape_n: tuple[int, ...] = field(default=(1, 2, 3), metadata=check(1, 20))
    nominal_shape_n: int = field(default=2, metadata=check(1, 20))
    reference_phase: int = field(default=0, metadata=check(0, 9))

    def validate(self) -> str | None:
        if not self.shape_n:
            return "shape_n must list at least one exponent"
        return None


@dataclass(frozen=True)
class Budgets:
    """Optimizer iteration budgets of the source study (spec section 6)."""

    fourdro_iterations: int = field(default=40, metadata=check(1, 100000))
    time_structure_updates: int = field(default=20, metadata=check(1, 10000))
    iterations_per_update: int = field(default=10, metadata=check(1, 100000))
    ipao_layer_iterations: int = field(default=20, metadata=check(1, 100000))
    converge_rtol: float = field(default=1e-6, metadata=check(0.0, 0.1, lo_open=True))
    converge_max_iterations: int = field(default=2000, metadata=check(1, 10**7))
    default: str = field(default="study", metadata=check(choices=("study", "converge")))


@dataclass(frozen=True)
class Robust:
    """Scenario sets of the robust methods."""

    ipro_sampled_scenarios: int = field(default=39, metadata=check(0, 10000))
    power_mean_exponent: float = field(default=8.0, metadata=check(1.0, 1000.0))


@dataclass(frozen=True)
class Seeds:
    """Base seeds; each phantom's stream mixes in a stable key of its name."""

    evaluation: int = field(default=20240501, metadata=check(0, 2**63 - 1))
    ipro: int = field(default=20240502, metadata=check(0, 2**63 - 1))


@dataclass(frozen=True)
class Evaluation:
    scenarios: int = field(default=500, metadata=check(1, MAX_SCENARIOS))
    dvh_step_gy: float = field(default=0.005, metadata=check(0.0, 1.0, lo_open=True))
    dvh_max_gy: float = field(default=3.0, metadata=check(0.0, 100.0, lo_open=True))

    def validate(self) -> str | None:
        points = self.dvh_max_gy / self.dvh_step_gy + 1
        if points > MAX_DVH_POINTS:
            return (f"dvh_step_gy: dvh_max_gy / dvh_step_gy gives {points:.3g} DVH points, "
                    f"more than {MAX_DVH_POINTS}; use a coarser step")
        return None


@dataclass(frozen=True)
class Filtering:
    """Spot filtering in 4DRO (docs/method.md §7.1.1).

    4DRO first optimizes with x >= 0 on the spots still in the plan; after ``checkpoints[i]``
    cumulative L-BFGS-B iterations every spot whose weight is below ``threshold_mu`` is removed
    from the plan for good (weight 0, not delivered). After the last checkpoint the remaining
    spots are lifted to at least the minimum spot weight l and optimized with x >= l. Every later
    optimization (IPO, IPRO, IPAO) works on the surviving spot set only. ``enabled = false``
    gives the grid-wide bound x >= l of every spot from the start (the earlier behaviour).
    """

    enabled: bool = True
    threshold_mu: float = field(default=0.02, metadata=check(0.0, 100.0))
    checkpoints: tuple[int, ...] = field(default=(30,), metadata=check(1, 10**7))

    def validate(self) -> str | None:
        if self.enabled and not self.checkpoints:
            return "checkpoints must list at least one iteration count when enabled = true"
        if any(b <= a for a, b in zip(self.checkpoints, self.checkpoints[1:], strict=False)):
            return f"checkpoints must be strictly increasing, got {list(self.checkpoints)}"
        return None


@dataclass(frozen=True)
class TimingUncertainty:
    """Delivery-time uncertainty beyond the study (docs/method.md §5.1; ``ipao evaluate
    --timing uncertain``).

    The true energy-switch time after every energy layer is drawn from a normal around the
    nominal ``[timing] energy_switch_ms`` with sd ``energy_switch_sd_ms``, truncated to the mean
    +- ``energy_switch_truncation_sd`` sd (the truncated interval must stay above 0). The dose
    rate alpha is multiplied by a factor drawn from a normal(1, ``dose_rate_sd``) truncated to
    1 +- ``dose_rate_truncation_sd`` sd, one factor per energy layer or per spot
    (``dose_rate_per``). The draws of scenario i come from their own stream (``seed``, the
    phantom's name, i), independent of the breathing.
    """

    energy_switch_sd_ms: float = field(default=100.0, metadata=check(0.0, 60000.0))
    energy_switch_truncation_sd: float = field(default=3.0, metadata=check(0.0, 10.0, lo_open=True))
    dose_rate_sd: float = field(default=0.05, metadata=check(0.0, 1.0))
    dose_rate_truncation_sd: float = field(default=3.0, metadata=check(0.0, 10.0, lo_open=True))
    dose_rate_per: str = field(default="layer", metadata=check(choices=("layer", "spot")))
    seed: int = field(default=20240504, metadata=check(0, 2**63 - 1))

    def validate(self) -> str | None:
        if self.dose_rate_truncation_sd * self.dose_rate_sd >= 1.0:
            return ("dose_rate_sd: 1 - dose_rate_truncation_sd * dose_rate_sd must be > 0 "
                    "(a dose rate factor must stay positive)")
        return None


@dataclass(frozen=True)
class IrregularMotion:
    """The ``irregular`` breathing model (docs/method.md §3.7; ``ipao evaluate --motion
    irregular``).

    Cycles as in the study (same stream, same tau and n), but the amplitude A ~ normal(
    ``amplitude_mean``, ``amplitude_sd``) truncated at +- ``amplitude_truncation_sd`` sd (the
    default reaches A = 1.3, beyond the 4DCT's end-inhale); every field drifts linearly, its
    rate ~ normal(0, ``drift_cm_per_min``) truncated at +- 2 sd, in amplitude units
    (``motion_cm`` of motion = 1; 0 takes the phantom's patient-table motion); after any cycle,
    with probability ``pause_probability``, an end-exhale pause of uniform length between
    ``pause_min_s`` and ``pause_max_s``. Drift and pauses have their own streams (``seed``).
    """

    amplitude_mean: float = field(default=1.0, metadata=check(0.0, 10.0, lo_open=True))
    amplitude_sd: float = field(default=0.15, metadata=check(0.0, 1.0))
    amplitude_truncation_sd: float = field(default=2.0, metadata=check(0.0, 10.0, lo_open=True))
    drift_cm_per_min: float = field(default=0.1, metadata=check(0.0, 10.0))
    motion_cm: float = field(default=0.0, metadata=check(0.0, 10.0))
    pause_probability: float = field(default=0.05, metadata=check(0.0, 1.0))
    pause_min_s: float = field(default=2.0, metadata=check(0.0, 60.0))
    pause_max_s: float = field(default=5.0, metadata=check(0.0, 60.0))
    seed: int = field(default=20240505, metadata=check(0, 2**63 - 1))

    def validate(self) -> str | None:
        if self.pause_max_s < self.pause_min_s:
            return "pause_max_s must be >= pause_min_s"
        if self.amplitude_mean - self.amplitude_truncation_sd * self.amplitude_sd <= 0.0:
            return "amplitude_sd: the smallest amplitude (mean - truncation_sd * sd) must be > 0"
        return None


@dataclass(frozen=True)
class RecordedMotion:
    """The ``recorded`` breathing model (docs/method.md §3.7; ``ipao evaluate --motion recorded
    --motion-trace FILE``): scenario i reads the trace from ``i * scenario_offset_s`` on."""

    scenario_offset_s: float = field(default=10.0, metadata=check(0.0, MAX_SIGNAL_S))


@dataclass(frozen=True)
class MotionModels:
    """Parameters of the breathing models beyond the study's (``[motion.irregular]``,
    ``[motion.recorded]``); the study's own model is ``[breathing]``."""

    irregular: IrregularMotion = field(default_factory=IrregularMotion)
    recorded: RecordedMotion = field(default_factory=RecordedMotion)


@dataclass(frozen=True)
class ExperimentConfig:
    """The whole study's settings (``data/experiment.toml``)."""

    prescription_gy: float = field(default=2.0, metadata=check(0.0, 100.0, lo_open=True))
    min_spot_weight_mu: float = field(default=0.02, metadata=check(0.0, 100.0))
    objectives: list[Objective] = field(default_factory=list)
    objective_normalization: str = field(default="mean", metadata=check(
        choices=("mean", "sum"), doc="each term a volume-weighted mean over its ROI, or a sum"))
    timing: DeliveryTimeModel = field(default_factory=DeliveryTimeModel)
    breathing: BreathingModel = field(default_factory=BreathingModel)
    budgets: Budgets = field(default_factory=Budgets)
    robust: Robust = field(default_factory=Robust)
    seeds: Seeds = field(default_factory=Seeds)
    evaluation: Evaluation = field(default_factory=Evaluation)
    filtering: Filtering = field(default_factory=Filtering)
    timing_uncertainty: TimingUncertainty = field(default_factory=TimingUncertainty)
    motion: MotionModels = field(default_factory=MotionModels)

    #: Left out of :func:`config_hash` (they change neither plans nor the study's evaluation).
    UNHASHED = ("timing_uncertainty", "motion")

    def validate(self) -> str | None:
        u = self.timing_uncertainty
        if self.timing.energy_switch_ms - u.energy_switch_truncation_sd * u.energy_switch_sd_ms <= 0.0:
            return ("timing_uncertainty.energy_switch_sd_ms: the shortest energy switch "
                    "(energy_switch_ms - truncation_sd * sd) must be > 0 ms")
        if not self.objectives:
            return "objectives: at least one [[objectives]] table is required"
        f = self.filtering
        if f.enabled and f.checkpoints[-1] >= self.budgets.fourdro_iterations:
            # the study budget must leave iterations for the bounded phase after the last pass
            return (f"filtering.checkpoints: the last checkpoint ({f.checkpoints[-1]}) must be "
                    f"below budgets.fourdro_iterations ({self.budgets.fourdro_iterations})")
        return None


def load_experiment_config(path: str | Path | None = None) -> ExperimentConfig:
    """Read and validate an experiment configuration (default :func:`default_experiment_path`)."""
    path = Path(path) if path is not None else default_experiment_path()
    return build(ExperimentConfig, read_toml(path), str(path))


# --------------------------------------------------------------------------------------------
# Phantom configuration
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class PatientTable:
    """Values of the spec's patient table this phantom is matched to."""

    motion_cm: float = field(metadata=check(0.0, 10.0))
    mean_period_s: float = field(metadata=check(0.0, 60.0, lo_open=True))
    sd_period_s: float = field(metadata=check(0.0, 60.0))
    ctv_volume_cm3: float = field(metadata=check(0.0, 5000.0, lo_open=True))
    target_spots: int = field(metadata=check(1, 10**6))

    def validate(self) -> str | None:
        # the shortest period drawn (truncation at 2 sd) must stay a real breath
        if self.mean_period_s - 2.0 * self.sd_period_s < MIN_PERIOD_S:
            return f"sd_period_s: mean_period_s - 2*sd_period_s must be >= {MIN_PERIOD_S} s"
        return None


@dataclass(frozen=True)
class PhantomConfig:
    """One phantom's file (``data/phantoms/<name>.toml``).

    ``anatomy`` and ``plan`` are validated by :mod:`ipao.model.phantom` and :mod:`ipao.dose.plan_geometry`,
    which own their meaning; here they are kept as plain tables.
    """

    name: str
    patient: PatientTable
    anatomy: dict[str, Any] = field(default_factory=dict)
    plan: dict[str, Any] = field(default_factory=dict)
    source: str = ""


_SAFE_NAME = re.compile(r"[A-Za-z0-9](?:[A-Za-z0-9 _+.()-]{0,62}[A-Za-z0-9_+.()-])?")


def check_phantom_name(name: str, where: str) -> str:
    """A phantom name becomes ``<name>.h5`` and ``results/<name>/``: a plain, visible file name.

    Raises :class:`ConfigError` unless ``name`` is 1-64 letters, digits, spaces and
    ``_ + . ( ) -``, starting with a letter or digit and not ending in a space (so no path
    separators, no ``..``, no hidden or empty names, no control characters).
    """
    if not isinstance(name, str) or not _SAFE_NAME.fullmatch(name) or ".." in name:
        raise ConfigError(f"{where} = {name!r} is not a valid phantom name (1-64 letters, digits, "
                          "spaces, '_+.()-', starting with a letter or digit)")
    return name


def phantom_config_path(name_or_path: str | Path) -> Path:
    """Resolve a phantom name (``P101``) or a TOML path to a file path."""
    p = Path(name_or_path)
    if p.suffix == ".toml" or p.exists():
        return p
    for folder in phantom_dirs():
        candidate = folder / f"{name_or_path}.toml"
        if candidate.exists():
            return candidate
    known = sorted({q.stem for folder in phantom_dirs() for q in folder.glob("*.toml")})
    raise ConfigError(f"unknown phantom '{name_or_path}' (known: {', '.join(known)})")


def load_phantom_config(name_or_path: str | Path) -> PhantomConfig:
    """Read a phantom configuration by name (``P101``) or path."""
    path = phantom_config_path(name_or_path)
    table = read_toml(path)
    src = str(path)
    for key in table:
        if key not in ("name", "patient", "anatomy", "plan"):
            raise ConfigError(f"{src}: unknown key '{key}' (allowed: anatomy, name, patient, plan)")
    if "name" not in table or not isinstance(table["name"], str):
        raise ConfigError(f"{src}: missing required key 'name' (a string)")
    check_phantom_name(table["name"], f"{src}: name")
    if "patient" not in table or not isinstance(table["patient"], dict):
        raise ConfigError(f"{src}: missing required table 'patient'")
    patient = build(PatientTable, table["patient"], src, "patient.")
    for key in ("anatomy", "plan"):
        if key in table and not isinstance(table[key], dict):
            raise ConfigError(f"{src}: {key}: expected a table")
    return PhantomConfig(name=table["name"], patient=patient, anatomy=table.get("anatomy", {}),
                         plan=table.get("plan", {}), source=src)


# --------------------------------------------------------------------------------------------
# IPAO ablations (data/ablations.toml)
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class IpaoVariant:
    """One row of the IPAO ablation study: the study's controller with some choices changed.

    Every key is optional; a missing key keeps the study's choice (docs/method.md §7.5, §8).
    Each key names the axis of the study it varies (``axis`` in its metadata;
    :func:`variant_axes`), which the ablation figure colours by.
    """

    description: str = ""
    start_plan: str = field(default="4dro", metadata=check(
        choices=("4dro", "4dro-converge", "4dro-robust", "ipo", "ipro"),
        doc="stored plan IPAO starts from",
        axis="start plan"))
    predictor: str = field(default="study", metadata=check(
        choices=("study", "oracle", "adaptive-period", "adaptive"), axis="predictor"))
    future_cycles: str = field(default="current", metadata=check(
        choices=("current", "nominal"), axis="rest-dose model"))
    horizon: str = field(default="layer", metadata=check(
        choices=("layer", "two-layers", "field", "plan"), axis="horizon"))
    rest_dose: str = field(default="predicted", metadata=check(
        choices=("predicted", "occupancy"), axis="rest-dose model"))
    first_layer: str = field(default="planned", metadata=check(
        choices=("planned", "reoptimized"), axis="timing"))
    layer_iterations: int = field(default=-1, metadata=check(
        -1, 1000, doc="iterations per re-optimization; -1 = the budget's, 0 = to tolerance",
        axis="layer problem"))
    layer_phase_spread: float = field(default=0.0, metadata=check(
        0.0, 0.49, doc="robust next layer: probability q of the layer falling one phase early, "
                       "and q of one phase late; 0 = the point prediction", axis="layer problem"))
    trust_region: float = field(default=0.0, metadata=check(
        0.0, 1e6, doc="unitless weight kappa of a proximal trust region around the layer's "
                      "weights before the re-optimization; 0 = none", axis="layer problem"))
    in_horizon: str = field(default="predicted", metadata=check(
        choices=("predicted", "expected"), doc="phases of the horizon's layers after the next one",
        axis="horizon"))
    retime: int = field(default=0, metadata=check(
        0, 3, doc="re-timing rounds of the next layer: re-predict its phases from the times of "
                  "its new weights and solve again while a phase changes; 0 = none", axis="timing"))
    model_errors: str = field(default="", metadata=check(
        doc="setup / range error scenarios (ipao.dose.uncertainty names, comma-separated) whose "
            "perturbed dose the layer problem averages its objective over, with the nominal "
            "dose, equal weights; '' = the nominal dose only (the study's)", axis="dose model"))


def variant_axes(variant: IpaoVariant) -> tuple[str, ...]:
    """The axes of the ablation study a variant varies: those of the keys it changes from the
    study's choice, in the order of the keys; ``()`` for the study's own controller. The future
    cycles count as the rest-dose model (they set the phases of the dose predicted beyond the
    next layer), the first layer and the re-timing as timing (when, and on which spot times, a
    layer is planned)."""
    axes = [f.metadata["axis"] for f in dataclasses.fields(IpaoVariant)
            if f.metadata.get("axis") and getattr(variant, f.name) != f.default]
    return tuple(dict.fromkeys(axes))


#: Variants of data/ablations.toml that are named methods (``ipao evaluate -m ipao-NAME``,
#: docs/method.md §7.5.2), not ablations: ``--ablations all`` leaves them out.
NAMED_IPAO_METHODS = ("field", "model-range")


def load_ablations(path: str | Path | None = None) -> dict[str, IpaoVariant]:
    """All named IPAO variants of an ablation file (default: ``ablations.toml`` of the data)."""
    path = Path(path) if path is not None else data_file("ablations.toml")
    table = read_toml(path)
    out = {}
    for name, value in table.items():
        if not isinstance(value, dict):
            raise ConfigError(f"{path}: '{name}' must be a table [{name}]")
        out[name] = build(IpaoVariant, value, str(path), f"{name}.")
    return out
