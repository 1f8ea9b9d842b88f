"""Breathing motion: the Lujan signal, cycle sampling, scenarios, phase binning, predictors.

docs/method.md §3. One breathing cycle that starts at time 0 has amplitude

    a(t) = A sin^(2n)(pi t / tau),   0 <= t < tau,

with A, tau and n drawn independently for every cycle. A scenario gives every treatment field its
own sequence of cycles, starting at a cycle start at the field's t = 0. Times are in ms here
(the configuration gives periods in s).

Phases: 5 amplitude bins (edges 0.2, 0.4, 0.6, 0.8) on the rising half (inhalation, t < tau/2)
and on the falling half (exhalation). Falling: phase 0 (a >= 0.8, end-inhale) ... phase 4
(a < 0.2); rising: phase 5 (a < 0.2, end-exhale) ... phase 9 (a >= 0.8).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.special import ndtr, ndtri

from ..core.config import BreathingModel, stream_key
from ..core.store import N_PHASES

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


# --------------------------------------------------------------------------------------------
# Predictors: what the IPAO controller believes the phases of future spots will be
# --------------------------------------------------------------------------------------------


def _phases_from_angle(angle: np.ndarray, amplitude: float, shape_n: int,
                       extra: tuple = ()) -> np.ndarray:
    """Phases of a periodic signal A sin^(2n)(angle) with angle in radians (period pi)."""
    wrapped = np.mod(angle, np.pi)
    a = amplitude * np.sin(wrapped) ** (2 * shape_n)
    return phase_of(a, wrapped < 0.5 * np.pi, extra)


class LookAheadError(RuntimeError):
    """A predictor asked an :class:`ObservedBreathing` view for the breathing after ``now``."""


@dataclass(frozen=True)
class ObservedBreathing:
    """What the IPAO controller has observed of a scenario's breathing at time ``now``.

    A view of the true scenario that answers only questions about the past: the signal up to
    ``now`` in the field being delivered, the fields already delivered (up to their ends), and the
    current cycle's A and n (the study's predictor knows them). Anything later raises
    :class:`LookAheadError`. Only a view made with ``lookahead=True`` (the ``oracle`` predictor,
    an upper bound by construction) may return the true future phases.

    Parameters
    ----------
    scenario : BreathingScenario
        The true breathing (kept private to the view).
    field : int
        Field being delivered now.
    now_ms : float
        Current time since that field's start, ms.
    field_end_ms : (n_fields,) float
        End of every field already delivered, ms since its own start (later entries ignored).
    lookahead : bool
        Allow :meth:`true_phases` (oracle only).
    """

    scenario: BreathingScenario
    field: int
    now_ms: float
    field_end_ms: np.ndarray
    lookahead: bool = False

    def _seen_until(self, field: int) -> float:
        if field < self.field:
            return float(self.field_end_ms[field])
        if field == self.field:
            return float(self.now_ms)
        raise LookAheadError(f"field {field} has not started (now in field {self.field})")

    def phase_at(self, field: int, t_ms: np.ndarray) -> np.ndarray:
        """Observed phase at past times ``t_ms`` (ms since the start of ``field``)."""
        t = np.asarray(t_ms, dtype=float)
        until = self._seen_until(field)
        if t.size and float(t.max()) > until:
            raise LookAheadError(f"asked for the signal at {float(t.max()):.1f} ms of field {field}, "
                                 f"observed only up to {until:.1f} ms")
        return self.scenario.fields[field].phase_at(t, self.scenario.extra_amplitudes)

    def current_cycle(self) -> tuple[float, bool, float, int]:
        """``(a, rising, A, n)`` now: the current amplitude, the half of the cycle, and the
        current cycle's A and n."""
        signal = self.scenario.fields[self.field]
        c = int(signal.cycle_index(np.array([self.now_ms]))[0])
        local = self.now_ms - signal.start_ms[c]
        amp, n = float(signal.amplitude[c]), int(signal.shape_n[c])
        if not signal.regular:  # pauses and drift: the signal's own value now
            a = float(signal.state(np.array([self.now_ms]))[0][0])
        else:
            a = float(lujan(local, amp, signal.period_ms[c], n))
        return a, bool(local < 0.5 * signal.period_ms[c]), amp, n

    def completed_periods_ms(self) -> np.ndarray:
        """Periods of every cycle completed by now, all fields so far, in order, ms."""
        done = []
        for f in range(self.field + 1):
            sig = self.scenario.fields[f]
            length = sig.cycle_length_ms
            ends = np.cumsum(length)
            done.append(length[ends <= self._seen_until(f)])
        return np.concatenate(done)

    def amplitude_at(self, field: int, t_ms: np.ndarray) -> np.ndarray:
        """Observed amplitude a(t) at past times ``t_ms`` (ms since the start of ``field``)."""
        t = np.asarray(t_ms, dtype=float)
        until = self._seen_until(field)
        if t.size and float(t.max()) > until:
            raise LookAheadError(f"asked for the signal at {float(t.max()):.1f} ms of field {field}, "
                                 f"observed only up to {until:.1f} ms")
        return self.scenario.fields[field].state(t)[0]

    def completed_cycles(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(field, start_ms, length_ms)`` of every cycle completed by now, in order: a cycle
        is seen to end when the next inhalation starts (its pause included)."""
        out = ([], [], [])
        for f in range(self.field + 1):
            sig = self.scenario.fields[f]
            length = sig.cycle_length_ms
            done = np.cumsum(length) <= self._seen_until(f)
            if getattr(sig, "partial_first", False):
                done[0] = False  # a recorded trace's first breath is not a whole cycle
            out[0].append(np.full(int(done.sum()), f))
            out[1].append(sig.start_ms[done])
            out[2].append(length[done])
        return tuple(np.concatenate(v) for v in out)

    def current_cycle_start_ms(self) -> float | None:
        """Start of the cycle in progress now (an observed end-exhale), ms in this field; None
        while a recorded trace is still in its first, partial breath."""
        signal = self.scenario.fields[self.field]
        c = int(signal.cycle_index(np.array([self.now_ms]))[0])
        if c == 0 and getattr(signal, "partial_first", False):
            return None
        return float(signal.start_ms[c])

    def true_phases(self, spot_field: np.ndarray, t_ms: np.ndarray) -> np.ndarray:
        """True phases at any times, future included: only for a ``lookahead`` (oracle) view."""
        if not self.lookahead:
            raise LookAheadError("only the oracle predictor may see the future breathing")
        return self.scenario.phase_at(spot_field, t_ms)


def current_angle(observed: ObservedBreathing) -> tuple[float, float, int]:
    """Where the controller places itself on the current cycle.

    It knows the current amplitude a, the current cycle's A and n, and which half of the cycle it
    is on; it inverts a = A sin^(2n)(theta) on that half. Returns ``(theta, A, n)``.
    """
    a, rising, amp, n = observed.current_cycle()
    theta = float(np.arcsin(np.clip(a / amp, 0.0, 1.0) ** (1.0 / (2 * n))))
    if not rising:
        theta = np.pi - theta
    return theta, amp, n


def predict_phases_periodic(observed: ObservedBreathing, t_ms: np.ndarray,
                            period_ms: float, later_cycles: tuple[float, int] | None = None,
                            extra: tuple = ()) -> np.ndarray:
    """The study's predictor on the current field, with an assumed period.

    From the current angle theta (see :func:`current_angle`) the controller finishes the cycle
    and continues with cycles of the same A and n and the assumed period.

    Parameters
    ----------
    observed : ObservedBreathing
        What has been seen of the breathing up to now.
    t_ms : (m,) float
        Future times (>= now) since the current field's start, ms.
    period_ms : float
        Assumed period of the rest of this cycle and of all future cycles.
    later_cycles : (A, n), optional
        Amplitude and shape assumed for the cycles after the current one (default: the current
        cycle's, as the study's predictor does).
    extra : tuple of float
        Extra-phase amplitudes of the anatomy (:func:`phase_of`).
    """
    theta, amp, n = current_angle(observed)
    angle = theta + np.pi * (np.asarray(t_ms, dtype=float) - observed.now_ms) / period_ms
    if later_cycles is None:
        return _phases_from_angle(angle, amp, n, extra)
    out = _phases_from_angle(angle, amp, n, extra)
    later = angle >= np.pi
    out[later] = _phases_from_angle(angle[later], *later_cycles, extra)
    return out


def predict_phases_new_field(t_ms: np.ndarray, amplitude: float, shape_n: int,
                             period_ms: float, extra: tuple = ()) -> np.ndarray:
    """Predicted phases in a field not yet started: cycles from t = 0 with the given A, n, tau."""
    return _phases_from_angle(np.pi * np.asarray(t_ms, dtype=float) / period_ms, amplitude, shape_n,
                              extra)


PREDICTORS = ("study", "oracle", "adaptive-period", "adaptive")
#: Completed cycles the ``adaptive`` predictor averages its period and amplitude over.
ADAPTIVE_WINDOW = 5
#: Samples per completed cycle the ``adaptive`` predictor reads to find its peak.
ADAPTIVE_SAMPLES = 64
#: How far back (ms) the ``adaptive`` predictor looks to tell rising from falling.
ADAPTIVE_SLOPE_MS = 20.0
#: Shape exponents the ``adaptive`` predictor fits the current cycle with (the Lujan family).
ADAPTIVE_SHAPES = (1, 2, 3)
#: Observed time into the current cycle (ms) before the ``adaptive`` predictor fits it.
ADAPTIVE_FIT_MIN_MS = 300.0
#: Periods the ``adaptive`` predictor tries for the current cycle, relative to its estimate.
ADAPTIVE_PERIOD_GRID = np.linspace(0.8, 1.2, 9)
#: What a predictor assumes about cycles that have not started: the current cycle's A and n
#: (the study's reading), or the nominal ones (the source is ambiguous).
FUTURE_CYCLES = ("current", "nominal")


@dataclass(frozen=True)
class Predictor:
    """Phase predictor used by the IPAO controller.

    ``kind``:

    * ``study`` — the source study's: knows the past signal, the current amplitude, the current
      cycle's A and n; assumes tau = mu_tau for the rest of the current and all future cycles.
    * ``oracle`` — knows the true future signal (the upper bound of what adaptation can do; its
      only error comes from the timing of re-optimized weights differing from the planned ones).
    * ``adaptive-period`` — as ``study`` but tau is the mean period of the cycles completed so far
      in this scenario (all fields), falling back to mu_tau before the first cycle completes.
    * ``adaptive`` — sees only the observed signal (docs/method.md §8): tau, A and the baseline
      estimated from the completed cycles, n the nominal one (:meth:`adaptive_estimate`).
    """

    kind: str
    mean_period_s: float
    future_cycles: str = "current"
    nominal_amplitude: float = 1.0
    nominal_shape_n: int = 2
    #: Extra-phase amplitudes of the anatomy (docs/method.md §3.7): predicted phases use them.
    extra_amplitudes: tuple = ()

    def __post_init__(self):
        from ..core.errors import IpaoError
        if self.kind not in PREDICTORS:
            raise IpaoError(f"unknown predictor '{self.kind}' (known: {', '.join(PREDICTORS)})")
        if self.future_cycles not in FUTURE_CYCLES:
            raise IpaoError(f"unknown future_cycles '{self.future_cycles}' "
                            f"(known: {', '.join(FUTURE_CYCLES)})")

    def observe(self, scenario: BreathingScenario, field: int, now_ms: float,
                past_field_end_ms: np.ndarray) -> ObservedBreathing:
        """The view of ``scenario`` this predictor is allowed at ``now_ms`` of ``field``."""
        return ObservedBreathing(scenario, int(field), float(now_ms),
                                 np.asarray(past_field_end_ms, dtype=float), self.kind == "oracle")

    def assumed_period_ms(self, observed: ObservedBreathing) -> float:
        """Period assumed for the rest of the current cycle and all future cycles, ms."""
        if self.kind != "adaptive-period":
            return 1000.0 * self.mean_period_s
        periods = observed.completed_periods_ms()
        return float(periods.mean()) if periods.size else 1000.0 * self.mean_period_s

    def predict(self, observed: ObservedBreathing, spot_field: np.ndarray,
                spot_t_ms: np.ndarray) -> np.ndarray:
        """Predicted phases of future spots.

        Parameters
        ----------
        observed : ObservedBreathing
            What the controller has seen (from :meth:`observe`); it cannot answer questions
            about the future, except for the ``oracle``.
        spot_field : (m,) int
            Fields of the future spots (>= the current field).
        spot_t_ms : (m,) float
            Their start times since their own field's start, ms.
        """
        spot_field = np.asarray(spot_field)
        t = np.asarray(spot_t_ms, dtype=float)
        if self.kind == "oracle":
            return observed.true_phases(spot_field, t)
        if self.kind == "adaptive":
            return self._predict_adaptive(observed, spot_field, t)
        tau = self.assumed_period_ms(observed)
        out = np.empty(t.shape, dtype=np.int8)
        here = spot_field == observed.field
        x = self.extra_amplitudes
        if self.future_cycles == "nominal":
            later = (self.nominal_amplitude, self.nominal_shape_n)
            if observed.now_ms == 0.0 and observed.field > 0:
                # the first layer of a new field: its first cycle has not been observed yet
                out[:] = predict_phases_new_field(t, *later, tau, x)
                return out
            out[here] = predict_phases_periodic(observed, t[here], tau, later, x)
            if np.any(~here):
                out[~here] = predict_phases_new_field(t[~here], *later, tau, x)
            return out
        out[here] = predict_phases_periodic(observed, t[here], tau, extra=x)
        if np.any(~here):
            _, amp, n = current_angle(observed)
            out[~here] = predict_phases_new_field(t[~here], amp, n, tau, x)
        return out

    def adaptive_estimate(self, observed: ObservedBreathing) -> dict[str, float]:
        """What the ``adaptive`` predictor infers from the observed signal alone.

        Over the last :data:`ADAPTIVE_WINDOW` completed cycles (all fields so far): the period
        tau (mean cycle length, pauses included) and the amplitude A (mean of each cycle's
        largest observed value above its own start, the end-exhale). In the current field: the
        baseline at the current cycle's start and its drift rate (from the previous cycle start
        of the field), the current value a(now) and whether it is rising (a(now) against
        :data:`ADAPTIVE_SLOPE_MS` earlier). Before any cycle completes: mu_tau and the nominal A.
        Once :data:`ADAPTIVE_FIT_MIN_MS` of the current cycle are observed, its A, n and period
        are fitted to the observed part (least squares in A for each n of
        :data:`ADAPTIVE_SHAPES` and each period of :data:`ADAPTIVE_PERIOD_GRID` times the
        estimate, with the estimated baseline); before that, the estimated A and tau and the
        nominal n. Returns ``tau_ms, amplitude, cycle_amplitude, cycle_tau_ms, shape_n,
        baseline_ms, baseline, drift_per_ms, a_now, rising``.
        """
        fld, start, length = observed.completed_cycles()
        fld, start, length = (v[-ADAPTIVE_WINDOW:] for v in (fld, start, length))
        tau = float(length.mean()) if length.size else 1000.0 * self.mean_period_s
        amp = self.nominal_amplitude
        if length.size:
            frac = (np.arange(ADAPTIVE_SAMPLES) + 0.5) / ADAPTIVE_SAMPLES
            rises = [float(observed.amplitude_at(int(f), s0 + frac * ln).max()
                           - observed.amplitude_at(int(f), np.array([s0]))[0])
                     for f, s0, ln in zip(fld, start, length, strict=True)]
            amp = max(float(np.mean(rises)), 1e-3)
        est = {"tau_ms": tau, "amplitude": amp, "cycle_amplitude": amp, "cycle_tau_ms": tau,
               "shape_n": float(self.nominal_shape_n), "baseline_ms": 0.0, "baseline": 0.0,
               "drift_per_ms": 0.0, "a_now": 0.0, "rising": 1.0}
        now = observed.now_ms
        if now > 0.0:
            c0 = observed.current_cycle_start_ms()
            seen_start = c0 is not None
            # before the field's first observed end-exhale (a recorded trace's first breath):
            # the nominal zero baseline
            b0 = 0.0 if c0 is None else float(observed.amplitude_at(observed.field, np.array([c0]))[0])
            here = start[fld == observed.field]
            here = here[here < c0] if c0 is not None else here[:0]
            c0 = 0.0 if c0 is None else c0
            drift = 0.0
            if here.size:
                b_prev = float(observed.amplitude_at(observed.field, here[-1:])[0])
                drift = (b0 - b_prev) / (c0 - float(here[-1]))
            back = max(now - ADAPTIVE_SLOPE_MS, 0.0)
            a_now, a_back = observed.amplitude_at(observed.field, np.array([now, back]))
            est.update(baseline_ms=c0, baseline=b0, drift_per_ms=drift, a_now=float(a_now),
                       rising=float(a_now > a_back))
            if seen_start and now - c0 >= ADAPTIVE_FIT_MIN_MS:
                est.update(self._fit_current_cycle(observed, c0, now, tau, b0, drift))
        return est

    def _fit_current_cycle(self, observed: ObservedBreathing, c0: float, now: float, tau: float,
                           b0: float, drift: float) -> dict[str, float]:
        """A and n of the current cycle fitted to its observed part (see
        :meth:`adaptive_estimate`); {} when the part seen is too flat to tell."""
        ts = c0 + (now - c0) * (np.arange(ADAPTIVE_SAMPLES // 2) + 0.5) / (ADAPTIVE_SAMPLES // 2)
        y = observed.amplitude_at(observed.field, ts) - (b0 + drift * (ts - c0))
        if float(y.max()) < 0.05:
            return {}
        best = None
        for period in tau * ADAPTIVE_PERIOD_GRID:
            u = np.clip((ts - c0) / period, 0.0, 1.0)
            for n in ADAPTIVE_SHAPES:
                shape = np.sin(np.pi * u) ** (2 * n)
                norm = float(shape @ shape)
                if norm < 1e-9:
                    continue
                amp = float(np.clip((y @ shape) / norm, 0.2, 3.0))
                sse = float(np.sum((y - amp * shape) ** 2))
                if best is None or sse < best[0]:
                    best = (sse, amp, n, float(period))
        if best is None:
            return {}
        return {"cycle_amplitude": best[1], "shape_n": float(best[2]), "cycle_tau_ms": best[3]}

    def _predict_adaptive(self, observed: ObservedBreathing, spot_field: np.ndarray,
                          t: np.ndarray) -> np.ndarray:
        """Phases from :meth:`adaptive_estimate`: the controller inverts a(now) = baseline +
        A sin^(2n)(theta) on the half it sees, then advances theta at the estimated period;
        fields not yet started begin a cycle at their t = 0 on a zero baseline."""
        est = self.adaptive_estimate(observed)
        tau, amp, n = est["tau_ms"], est["amplitude"], int(est["shape_n"])
        out = np.empty(t.shape, dtype=np.int8)
        here = spot_field == observed.field
        now = observed.now_ms
        if now > 0.0:
            def baseline(tt):
                return est["baseline"] + est["drift_per_ms"] * (np.asarray(tt) - est["baseline_ms"])
            current = est["cycle_amplitude"]
            r = np.clip((est["a_now"] - float(baseline(now))) / current, 0.0, 1.0)
            theta = float(np.arcsin(r ** (1.0 / (2 * n))))
            if not est["rising"]:
                theta = np.pi - theta
            # the rest of this cycle at its fitted A and period, later cycles at the estimates
            tau_c = est["cycle_tau_ms"]
            angle = theta + np.pi * (t[here] - now) / tau_c
            later = angle >= np.pi
            end_ms = now + (np.pi - theta) * tau_c / np.pi
            angle[later] = np.pi + np.pi * (t[here][later] - end_ms) / tau
            wrapped = np.mod(angle, np.pi)
            peak = np.where(angle < np.pi, current, amp)
            a = baseline(t[here]) + peak * np.sin(wrapped) ** (2 * n)
            out[here] = phase_of(a, wrapped < 0.5 * np.pi, self.extra_amplitudes)
        else:
            out[here] = predict_phases_new_field(t[here], amp, n, tau, self.extra_amplitudes)
        if np.any(~here):
            out[~here] = predict_phases_new_field(t[~here], amp, n, tau, self.extra_amplitudes)
        return out
