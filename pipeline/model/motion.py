"""Breathing motion: the Lujan signal, cycle sampling, scenarios, recorded traces, phase binning.

docs/method.md §3. One breathing cycle that starts at time 0 has amplitude

    a(t) = A sin^(2n)(pi t / tau),   0 <= t < tau,

with A, tau and n drawn independently for every cycle. A scenario gives every treatment field its
own sequence of cycles, starting at a cycle start at the field's t = 0. Times are in ms here
(the configuration gives periods in s).

Phases: 5 amplitude bins (edges 0.2, 0.4, 0.6, 0.8) on the rising half (inhalation, t < tau/2)
and on the falling half (exhalation). Falling: phase 0 (a >= 0.8, end-inhale) ... phase 4
(a < 0.2); rising: phase 5 (a < 0.2, end-exhale) ... phase 9 (a >= 0.8).

What the IPAO controller sees of a scenario and predicts from it is :mod:`.prediction`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.special import ndtr, ndtri

from ..core.config import BreathingModel, stream_key
from ..core.schema import N_PHASES

BIN_EDGES = np.array([0.2, 0.4, 0.6, 0.8])
#: Bin-centre amplitudes of the falling half, phases 0..4 (the rising half, 5..9, reversed).
AMPLITUDE_BINS = (0.9, 0.7, 0.5, 0.3, 0.1)
#: Amplitude at the centre of each phase's bin, and whether the phase is on the rising half.
PHASE_AMPLITUDE = np.array(AMPLITUDE_BINS + AMPLITUDE_BINS[::-1])
PHASE_RISING = np.array([False] * 5 + [True] * 5)
MAX_INHALE_PHASE = 0   # falling half, a >= 0.8 (end-inhale)
MAX_EXHALE_PHASE = 5   # rising half, a < 0.2 (end-exhale)


def phase_amplitude(s: int) -> tuple[float, bool]:
    """Amplitude (bin centre) and half-cycle of phase ``s``: the anatomy of that phase is the
    phantom deformed to this amplitude (docs/method.md §3.4). Returns ``(a, rising)``."""
    s = int(s)
    if not 0 <= s < N_PHASES:
        raise ValueError(f"phase must be in 0..{N_PHASES - 1}, got {s}")
    return float(PHASE_AMPLITUDE[s]), bool(PHASE_RISING[s])
#: Cycles drawn per block; scenario prefixes are identical whatever duration is asked for.
CYCLE_BLOCK = 32


def lujan(t_ms: np.ndarray, amplitude: float | np.ndarray, period_ms: float | np.ndarray,
          shape_n: int | np.ndarray) -> np.ndarray:
    """Lujan breathing signal of one cycle, ``A sin^(2n)(pi t / tau)`` (dimensionless).

    ``t_ms`` is the time since the cycle's start, ms; broadcasting applies to all arguments.
    """
    return amplitude * np.sin(np.pi * np.asarray(t_ms) / period_ms) ** (2 * np.asarray(shape_n))


def phase_of(amplitude: np.ndarray, rising: np.ndarray, extra: tuple = ()) -> np.ndarray:
    """Phase index 0-9 of amplitude samples by binning with hysteresis.

    Parameters
    ----------
    amplitude : array of float
        Signal value a(t) (absolute, nominal A = 1). Values beyond the bins take the nearest
        phase: above 1 the end-inhale phases 0/9, below 0 the end-exhale phases 4/5
        (docs/method.md §3.7).
    rising : array of bool
        True on the rising half of the cycle (t < tau / 2), False on the falling half.
    extra : tuple of float
        Amplitudes of extra phases N_PHASES, N_PHASES + 1, ... beyond phase 0 (increasing;
        ``ipao generate --extra-amplitudes``): an amplitude nearer to extra amplitude j than to
        the amplitude below it (0.9 for the first) is in phase N_PHASES + j, on either half.
    """
    b = np.searchsorted(BIN_EDGES, np.asarray(amplitude), side="right")  # 0..4
    out = np.where(rising, 5 + b, 4 - b).astype(np.int8)
    if extra:
        a = np.asarray(amplitude)
        centres = (AMPLITUDE_BINS[0], *extra)
        for j in range(len(extra)):
            out = np.where(a >= 0.5 * (centres[j] + centres[j + 1]), N_PHASES + j, out).astype(np.int8)
    return out


def truncated_normal(u: np.ndarray, mean: float, sd: float, k: float) -> np.ndarray:
    """Inverse-CDF draw from normal(mean, sd) truncated to mean +- k sd, for uniforms ``u``."""
    if sd == 0.0:
        return np.full(np.shape(u), float(mean))
    lo, hi = ndtr(-k), ndtr(k)
    z = ndtri(lo + np.asarray(u) * (hi - lo))
    return mean + sd * np.clip(z, -k, k)


@dataclass(frozen=True)
class FieldBreathing:
    """The breathing signal during one field: consecutive cycles from the field's t = 0.

    Attributes
    ----------
    amplitude : (c,) float
        A of each cycle.
    period_ms : (c,) float
        tau of each cycle, ms.
    shape_n : (c,) int
        n of each cycle.
    pause_ms : (c,) float or None
        ``irregular`` motion (docs/method.md §3.7): an end-exhale pause after each cycle's
        exhalation, ms (a = baseline, falling half); None = no pauses (the study).
    drift_per_ms : float
        ``irregular`` motion: linear baseline drift, amplitude units per ms since the field's
        start (0 = none, the study).
    """

    amplitude: np.ndarray
    period_ms: np.ndarray
    shape_n: np.ndarray
    pause_ms: np.ndarray | None = None
    drift_per_ms: float = 0.0

    @property
    def regular(self) -> bool:
        """The study's signal: no pauses, no drift (its arithmetic is kept exactly)."""
        return self.pause_ms is None and self.drift_per_ms == 0.0

    @property
    def cycle_length_ms(self) -> np.ndarray:
        """Length of each cycle including its pause, ms, shape (c,)."""
        return self.period_ms if self.pause_ms is None else self.period_ms + self.pause_ms

    @property
    def start_ms(self) -> np.ndarray:
        """Start time of each cycle, ms, shape (c,)."""
        return np.concatenate([[0.0], np.cumsum(self.cycle_length_ms)[:-1]])

    @property
    def duration_ms(self) -> float:
        return float(np.sum(self.cycle_length_ms))

    def cycle_index(self, t_ms: np.ndarray) -> np.ndarray:
        """Index of the cycle containing each time (ms since the field's start)."""
        t = np.asarray(t_ms, dtype=float)
        ends = np.cumsum(self.cycle_length_ms)
        if np.any(t >= ends[-1]) or np.any(t < 0):
            raise ValueError(
                f"time outside the scenario's signal (0 to {ends[-1]:.0f} ms): "
                f"{float(np.min(t)):.0f} to {float(np.max(t)):.0f} ms")
        return np.searchsorted(ends, t, side="right")

    def state(self, t_ms: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Amplitude a(t) and rising flag at the given times."""
        c = self.cycle_index(t_ms)
        local = np.asarray(t_ms, dtype=float) - self.start_ms[c]
        tau = self.period_ms[c]
        if self.regular:
            a = lujan(local, self.amplitude[c], tau, self.shape_n[c])
            return a, local < 0.5 * tau
        pausing = local >= tau
        a = np.where(pausing, 0.0, lujan(np.minimum(local, tau), self.amplitude[c], tau,
                                         self.shape_n[c]))
        a = a + self.drift_per_ms * np.asarray(t_ms, dtype=float)
        return a, local < 0.5 * tau

    def phase_at(self, t_ms: np.ndarray, extra: tuple = ()) -> np.ndarray:
        """Phase index (0-9, or an ``extra`` phase, :func:`phase_of`) at the given times, ms
        since the field's start."""
        a, rising = self.state(t_ms)
        return phase_of(a, rising, extra)


@dataclass(frozen=True)
class BreathingScenario:
    """One breathing scenario: a signal per treatment field."""

    fields: tuple[FieldBreathing, ...]
    index: int = -1  # scenario number (-1 = nominal)
    #: Amplitudes of the extra phases the anatomy has (docs/method.md §3.7); () = the 10 phases.
    extra_amplitudes: tuple = ()

    def phase_at(self, field: np.ndarray, t_ms: np.ndarray) -> np.ndarray:
        """True phase of spots of the given fields at their field-relative start times."""
        field = np.asarray(field)
        t = np.asarray(t_ms, dtype=float)
        out = np.empty(t.shape, dtype=np.int8)
        for f in np.unique(field):
            sel = field == f
            out[sel] = self.fields[int(f)].phase_at(t[sel], self.extra_amplitudes)
        return out

    def cycle_table(self) -> dict[str, np.ndarray]:
        """Columns (field, cycle, A, n, tau_s, start_s) of all cycles of the scenario."""
        cols: dict[str, list] = {"field": [], "cycle": [], "A": [], "n": [], "tau_s": [],
                                 "start_s": []}
        for f, fb in enumerate(self.fields):
            c = fb.amplitude.size
            cols["field"].append(np.full(c, f))
            cols["cycle"].append(np.arange(c))
            cols["A"].append(fb.amplitude)
            cols["n"].append(fb.shape_n)
            cols["tau_s"].append(fb.period_ms / 1000.0)
            cols["start_s"].append(fb.start_ms / 1000.0)
        return {k: np.concatenate(v) for k, v in cols.items()}


#: Columns of a table of breathing cycles (``cycles.csv``, ``ipao scenarios``): one row per cycle.
CYCLE_COLUMNS = ("scenario", "field", "cycle", "A", "n", "tau_s", "start_s")


def cycles_table(scenarios) -> dict[str, np.ndarray]:
    """The cycles of ``scenarios`` as columns :data:`CYCLE_COLUMNS` (the one writer's format)."""
    cols: dict[str, list] = {k: [] for k in CYCLE_COLUMNS}
    for sc in scenarios:
        table = sc.cycle_table()
        cols["scenario"].append(np.full(table["field"].size, sc.index))
        for k, v in table.items():
            cols[k].append(v)
    return {k: (np.concatenate(v) if v else np.empty(0)) for k, v in cols.items()}


def scenarios_from_cycles(table, n_fields: int, limit: int | None = None) -> list[BreathingScenario]:
    """Scenarios from a cycles table (columns :data:`CYCLE_COLUMNS`; a DataFrame or a dict of
    arrays): the first ``limit`` scenario numbers, those with all ``n_fields`` fields."""
    scen_col = np.asarray(table["scenario"])
    out = []
    for s in sorted(np.unique(scen_col))[:limit]:
        rows = np.flatnonzero(scen_col == s)
        field = np.asarray(table["field"])[rows]
        cycle = np.asarray(table["cycle"])[rows]
        rows = rows[np.lexsort((cycle, field))]
        field = np.asarray(table["field"])[rows]
        fields = []
        for f in range(n_fields):
            r = rows[field == f]
            if r.size == 0:
                break
            fields.append(FieldBreathing(np.asarray(table["A"], dtype=float)[r],
                                         1000.0 * np.asarray(table["tau_s"], dtype=float)[r],
                                         np.asarray(table["n"]).astype(np.int64)[r]))
        if len(fields) == n_fields:
            out.append(BreathingScenario(tuple(fields), int(s)))
    return out


class CycleSampler:
    """Draws breathing cycles reproducibly.

    Every (scenario, field) pair has its own random stream, derived from the base seed, a stable
    key of the phantom name, the scenario number and the field index, so scenario ``i`` is the
    same whatever other scenarios are drawn, in whatever order or process. Cycles are drawn in
    fixed blocks of :data:`CYCLE_BLOCK`, so asking for a longer signal only appends cycles.

    Parameters
    ----------
    mean_period_s, sd_period_s : float
        Breathing period statistics (mu_tau, sigma_tau), s.
    breathing : BreathingModel
        Amplitude distribution, truncation and the shape exponents n.
    seed : int
        Base seed (for example ``Seeds.evaluation``).
    phantom : str
        Phantom name, mixed into the stream so phantoms do not share scenarios.
    """

    def __init__(self, mean_period_s: float, sd_period_s: float, breathing: BreathingModel,
                 seed: int, phantom: str):
        self.mu_tau_ms = 1000.0 * mean_period_s
        self.sd_tau_ms = 1000.0 * sd_period_s
        self.breathing = breathing
        self.seed = int(seed)
        self.phantom_key = stream_key(phantom)

    def _amplitude_law(self) -> tuple[float, float, float]:
        """(mean, sd, truncation in sd) of the per-cycle amplitude A."""
        b = self.breathing
        return b.amplitude_mean, b.amplitude_sd, b.truncation_sd

    def _block(self, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        b = self.breathing
        u = rng.random((2, CYCLE_BLOCK))
        amp = truncated_normal(u[0], *self._amplitude_law())
        tau = truncated_normal(u[1], self.mu_tau_ms, self.sd_tau_ms, b.truncation_sd)
        n = np.asarray(b.shape_n)[rng.integers(0, len(b.shape_n), CYCLE_BLOCK)]
        return amp, tau, n

    def field_signal(self, scenario: int, field: int, cover_ms: float) -> FieldBreathing:
        """Cycles of one field until the signal is longer than ``cover_ms``."""
        ss = np.random.SeedSequence(self.seed, spawn_key=(self.phantom_key, scenario, field))
        rng = np.random.default_rng(ss)
        amps, taus, ns = [], [], []
        total = 0.0
        while total <= cover_ms:
            a, t, n = self._block(rng)
            amps.append(a)
            taus.append(t)
            ns.append(n)
            total += float(t.sum())
        amp, tau, n = np.concatenate(amps), np.concatenate(taus), np.concatenate(ns)
        keep = int(np.searchsorted(np.cumsum(tau), cover_ms, side="right")) + 1
        return FieldBreathing(amp[:keep], tau[:keep], n[:keep].astype(np.int64))

    def scenario(self, index: int, cover_ms: np.ndarray) -> BreathingScenario:
        """Scenario ``index`` covering ``cover_ms[f]`` ms of every field f."""
        fields = tuple(self.field_signal(index, f, float(c)) for f, c in enumerate(cover_ms))
        return BreathingScenario(fields, index)

    def scenarios(self, indices, cover_ms: np.ndarray) -> list[BreathingScenario]:
        return [self.scenario(int(i), cover_ms) for i in indices]


class IrregularSampler(CycleSampler):
    """Cycles of the ``irregular`` breathing model (docs/method.md §3.7).

    A, tau and n come from the study's stream of every (scenario, field), drawn the same way,
    with the amplitude law of ``[motion.irregular]`` (wider, beyond the 4DCT's end-inhale). Two
    more streams per (scenario, field), keyed by ``irregular.seed``: the field's baseline
    drift rate (one draw) and the end-exhale pauses (two uniforms per cycle, in blocks of
    :data:`CYCLE_BLOCK` alongside the cycles). With the study's amplitude law, zero drift and no
    pauses it draws the study's scenarios exactly.

    Parameters
    ----------
    mean_period_s, sd_period_s, breathing, seed, phantom
        As :class:`CycleSampler`.
    irregular : IrregularMotion
    motion_cm : float
        Motion at amplitude 1, cm (converts the drift from cm/min to amplitude units).
    """

    def __init__(self, mean_period_s: float, sd_period_s: float, breathing: BreathingModel,
                 seed: int, phantom: str, irregular, motion_cm: float):
        super().__init__(mean_period_s, sd_period_s, breathing, seed, phantom)
        self.irregular = irregular
        self.motion_cm = float(motion_cm)

    def _amplitude_law(self) -> tuple[float, float, float]:
        r = self.irregular
        return r.amplitude_mean, r.amplitude_sd, r.amplitude_truncation_sd

    def field_signal(self, scenario: int, field: int, cover_ms: float) -> FieldBreathing:
        r = self.irregular
        ss = np.random.SeedSequence(self.seed, spawn_key=(self.phantom_key, scenario, field))
        rng = np.random.default_rng(ss)
        extra = np.random.SeedSequence(r.seed, spawn_key=(self.phantom_key, scenario, field))
        drift_rng, pause_rng = (np.random.default_rng(c) for c in extra.spawn(2))
        amps, taus, ns, pauses = [], [], [], []
        total = 0.0
        while total <= cover_ms:
            a, t, n = self._block(rng)
            u = pause_rng.random((2, CYCLE_BLOCK))
            pause = np.where(u[0] < r.pause_probability,
                             1000.0 * (r.pause_min_s + u[1] * (r.pause_max_s - r.pause_min_s)), 0.0)
            amps.append(a)
            taus.append(t)
            ns.append(n)
            pauses.append(pause)
            total += float((t + pause).sum())
        amp, tau, n = np.concatenate(amps), np.concatenate(taus), np.concatenate(ns)
        pause = np.concatenate(pauses)
        keep = int(np.searchsorted(np.cumsum(tau + pause), cover_ms, side="right")) + 1
        rate_cm_per_min = float(truncated_normal(drift_rng.random(1), 0.0, r.drift_cm_per_min, 2.0)[0])
        drift = 0.0
        if rate_cm_per_min != 0.0:
            if self.motion_cm <= 0.0:
                raise ValueError("irregular motion with drift needs the motion in cm at amplitude 1")
            drift = rate_cm_per_min / self.motion_cm / 60000.0
        pause = pause[:keep]
        return FieldBreathing(amp[:keep], tau[:keep], n[:keep].astype(np.int64),
                              pause if np.any(pause > 0) else None, drift)


def read_motion_trace(path) -> dict[int | None, tuple[np.ndarray, np.ndarray]]:
    """Read a recorded breathing trace (docs/method.md §3.7): a CSV with a header and columns
    ``time_s``, ``amplitude`` and optionally ``field``.

    Amplitudes are in the units of the phase bins (1 = the 4DCT's end-inhale amplitude, 0 =
    end-exhale). Times are s, strictly increasing per field, from >= 0. Returns ``{field:
    (time_ms, amplitude)}``; the key is None when there is no ``field`` column (one trace for
    every field). Raises :class:`ipao.core.errors.IpaoError` with a one-line message otherwise.
    """
    import csv
    from pathlib import Path

    from ..core.errors import IpaoError

    p = Path(path)
    try:
        with p.open(newline="") as fh:
            lines = [ln for ln in fh if ln.strip() and not ln.lstrip().startswith("#")]
    except FileNotFoundError:
        raise IpaoError(f"{p}: motion trace not found") from None
    except IsADirectoryError:
        raise IpaoError(f"{p}: motion trace is a directory, expected a CSV file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise IpaoError(f"{p}: cannot read the motion trace ({type(exc).__name__})") from None
    rows = list(csv.reader(lines))
    if not rows:
        raise IpaoError(f"{p}: motion trace is empty (expected columns time_s, amplitude)")
    head = [h.strip().lower() for h in rows[0]]
    for col in ("time_s", "amplitude"):
        if col not in head:
            raise IpaoError(f"{p}: motion trace has no '{col}' column (header: {', '.join(head)})")
    cols = {c: head.index(c) for c in ("time_s", "amplitude", "field") if c in head}
    values = {c: [] for c in cols}
    for lineno, row in enumerate(rows[1:], start=2):
        if len(row) != len(head):
            raise IpaoError(f"{p}: row {lineno} has {len(row)} values, the header {len(head)}")
        for c, i in cols.items():
            try:
                v = float(row[i])
            except ValueError:
                raise IpaoError(f"{p}: row {lineno}: {c} {row[i].strip()!r} is not a number") from None
            if not np.isfinite(v):
                raise IpaoError(f"{p}: row {lineno}: {c} is not finite")
            values[c].append(v)
    t = np.asarray(values["time_s"])
    a = np.asarray(values["amplitude"])
    if "field" in values:
        f = np.asarray(values["field"])
        if np.any(f != np.round(f)) or np.any(f < 0):
            raise IpaoError(f"{p}: field must be a whole number >= 0")
        keys = [int(k) for k in np.unique(f)]
        groups = {k: f == k for k in keys}
    else:
        groups = {None: np.ones(t.size, dtype=bool)}
    out = {}
    for k, sel in groups.items():
        tk, ak = t[sel], a[sel]
        what = "the trace" if k is None else f"field {k}"
        if tk.size < 2:
            raise IpaoError(f"{p}: {what} has fewer than 2 samples")
        if tk[0] < 0 or np.any(np.diff(tk) <= 0):
            raise IpaoError(f"{p}: time_s of {what} must start at >= 0 and increase strictly")
        if np.any(np.abs(ak) > 10.0):
            raise IpaoError(f"{p}: amplitude of {what} beyond +-10 (expected units of the phase "
                            "bins: 1 = end-inhale of the 4DCT, 0 = end-exhale)")
        out[k] = (1000.0 * tk, ak)
    return out


@dataclass(frozen=True)
class TraceBreathing:
    """A recorded breathing signal during one field (docs/method.md §3.7), from its t = 0.

    The amplitude between samples is interpolated linearly; a time is on the rising half when
    the trace increases over its sample interval. Cycles (for the predictors) start where the
    trace turns from not rising to rising; a cycle's A is its largest sample, its n the nominal
    one (a trace has no n). What comes before the first such turn is a partial cycle
    (``partial_first``): the trace may start anywhere in a breath.

    Attributes
    ----------
    time_ms : (m,) float
        Sample times, ms since the field's start, from 0, increasing.
    trace : (m,) float
        Amplitude at the samples.
    """

    time_ms: np.ndarray
    trace: np.ndarray
    nominal_shape_n: int = 2
    regular = False  # not the study's signal: values come from the trace
    partial_first = True  # the breath before the first observed end-exhale is incomplete

    def __post_init__(self):
        up = np.diff(self.trace) > 0
        starts = np.flatnonzero(up[1:] & ~up[:-1]) + 1  # turns to rising (t = 0 is unknown)
        start = np.unique(np.r_[0.0, self.time_ms[starts]])
        bounds = np.r_[start, self.time_ms[-1]]
        length = np.diff(bounds)
        sample_cycle = np.clip(np.searchsorted(bounds, self.time_ms, side="right") - 1, 0, start.size - 1)
        peak = np.full(start.size, -np.inf)
        np.maximum.at(peak, sample_cycle, self.trace)
        object.__setattr__(self, "_start", start)
        object.__setattr__(self, "_length", length)
        object.__setattr__(self, "_peak", peak)

    @property
    def start_ms(self) -> np.ndarray:
        return self._start

    @property
    def cycle_length_ms(self) -> np.ndarray:
        return self._length

    @property
    def period_ms(self) -> np.ndarray:
        return self._length

    @property
    def amplitude(self) -> np.ndarray:
        return self._peak

    @property
    def shape_n(self) -> np.ndarray:
        return np.full(self._start.size, self.nominal_shape_n, dtype=np.int64)

    @property
    def duration_ms(self) -> float:
        return float(self.time_ms[-1])

    def cycle_index(self, t_ms: np.ndarray) -> np.ndarray:
        t = np.asarray(t_ms, dtype=float)
        if np.any(t >= self.time_ms[-1]) or np.any(t < 0):
            raise ValueError(
                f"time outside the recorded trace (0 to {self.time_ms[-1]:.0f} ms): "
                f"{float(np.min(t)):.0f} to {float(np.max(t)):.0f} ms")
        return np.searchsorted(np.r_[self._start[1:], np.inf], t, side="right")

    def state(self, t_ms: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        t = np.asarray(t_ms, dtype=float)
        self.cycle_index(t)  # range check
        seg = np.clip(np.searchsorted(self.time_ms, t, side="right") - 1, 0, self.time_ms.size - 2)
        a = np.interp(t, self.time_ms, self.trace)
        return a, self.trace[seg + 1] > self.trace[seg]

    def phase_at(self, t_ms: np.ndarray, extra: tuple = ()) -> np.ndarray:
        a, rising = self.state(t_ms)
        return phase_of(a, rising, extra)


class RecordedScenarios:
    """Scenarios from a recorded trace (docs/method.md §3.7): scenario i gives field f the
    trace of f (or the one trace) from ``i * offset_s`` on, restarted at t = 0."""

    def __init__(self, traces: dict, offset_s: float, source: str = "the motion trace",
                 nominal_shape_n: int = 2):
        self.traces = traces
        self.offset_ms = 1000.0 * float(offset_s)
        self.source = source
        self.nominal_shape_n = int(nominal_shape_n)

    def check(self, n_scenarios: int, cover_ms: np.ndarray) -> None:
        """One-line :class:`IpaoError` unless every scenario and field is covered."""
        from ..core.errors import IpaoError

        for f, c in enumerate(np.asarray(cover_ms, dtype=float)):
            key = f if f in self.traces else None
            if key not in self.traces:
                raise IpaoError(f"{self.source}: no trace for field {f} (fields: "
                                f"{', '.join(str(k) for k in self.traces)})")
            t = self.traces[key][0]
            need = (n_scenarios - 1) * self.offset_ms + c
            if t[-1] - t[0] <= need:
                raise IpaoError(f"{self.source}: {'the trace' if key is None else f'field {f}'} covers "
                                f"{(t[-1] - t[0]) / 1000:.1f} s; {n_scenarios} scenarios need "
                                f"{need / 1000:.1f} s (scenario offset x {n_scenarios - 1} + the "
                                f"{c / 1000:.1f} s signal per field); use fewer scenarios, a smaller "
                                "motion.recorded.scenario_offset_s or a longer trace")

    def scenario(self, index: int, cover_ms: np.ndarray) -> BreathingScenario:
        fields = []
        for f, c in enumerate(np.asarray(cover_ms, dtype=float)):
            t, a = self.traces[f if f in self.traces else None]
            t0 = t[0] + index * self.offset_ms
            sel = (t > t0) & (t <= t0 + c + (t[-1] - t[0]))
            tt = np.r_[t0, t[sel]]
            aa = np.r_[np.interp(t0, t, a), a[sel]]
            fields.append(TraceBreathing(tt - t0, aa, self.nominal_shape_n))
        return BreathingScenario(tuple(fields), index)

    def scenarios(self, indices, cover_ms: np.ndarray) -> list[BreathingScenario]:
        return [self.scenario(int(i), cover_ms) for i in indices]


def nominal_scenario(mean_period_s: float, cover_ms: np.ndarray,
                     breathing: BreathingModel) -> BreathingScenario:
    """Every cycle A = amplitude_mean, n = nominal_shape_n, tau = mu_tau (docs/method.md §3)."""
    tau = 1000.0 * mean_period_s
    fields = []
    for c in np.asarray(cover_ms, dtype=float):
        k = int(np.floor(c / tau)) + 1
        fields.append(FieldBreathing(np.full(k, breathing.amplitude_mean), np.full(k, tau),
                                     np.full(k, breathing.nominal_shape_n, dtype=np.int64)))
    return BreathingScenario(tuple(fields), -1)
