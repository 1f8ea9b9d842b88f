"""What the IPAO controller knows of the breathing and what it predicts from it.

docs/method.md §8. :class:`ObservedBreathing` is the controller's view of a scenario at time
``now``: it answers questions about the past only (anything later raises
:class:`LookAheadError`), except for the ``oracle`` view. The :class:`Predictor` s turn that view
into the phases of future spots: the study's (the current cycle's A and n, the mean period), the
``adaptive-period`` (the mean of the periods seen so far), the ``adaptive`` (everything estimated
from the observed signal) and the ``oracle`` (the truth, an upper bound). The breathing model
they observe (cycles, scenarios, phase binning) is :mod:`.motion`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .motion import BreathingScenario, lujan, phase_of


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
