"""Setup and range error scenarios of the dose (issue 36; docs/method.md §4.4).

An error scenario is a rigid setup shift of the patient relative to the beams and a range
error; the perturbed dose is the dose of the *same* spots at the *same* reference-phase voxel
rows (the tissue is followed, as for the breathing phases), recomputed by the dose engine:

* **setup shift** ``d`` (cm, patient x/y/z): the patient sits ``d`` away from where the plan put
  it, relative to the beams. The engine computes it with the patient fixed and the isocentre
  moved by ``-d``; every ray is traced again through the (unchanged) anatomy, so the
  heterogeneity a shifted beam crosses is in the dose, not a shifted dose cube.
* **range error** ``delta``: the true stopping-power ratio is the planned one times
  ``1 + delta`` everywhere (a calibration error of the CT-to-RSP curve). Water-equivalent
  depths scale by ``1 + delta``, so a spot stops at ``R / (1 + delta)`` of its planned
  geometric depth (``delta > 0``: undershoot). Each material's scattering power stays that of
  the unscaled calibration: the material is right, its stopping power is not.

Names (``ipao generate --uncertainty``, ``ipao evaluate --uncertainty``): ``x+3mm`` (a shift
along patient x, mm; also ``y``, ``z``), ``range+3.5%`` (``delta = +0.035``), joined by ``_`` for
a combined scenario (``x+3mm_range-3.5%``). Named sets: ``lung`` (the usual lung set: +-3 mm
along each axis and +-3.5 % range, one error at a time: 8 scenarios), ``lung-combined`` (each
setup shift with each range error: 12), ``lung-all`` (both: 20).
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import numpy as np

from ..core.errors import ConfigError

#: Largest setup shift (mm per axis) and range error (%) a scenario may name: beyond these the
#: perturbed dose is not a plausible treatment error (lung margins are 5-10 mm, 3.5 % is the
#: usual calibration uncertainty).
MAX_SHIFT_MM = 20.0
MAX_RANGE_PERCENT = 10.0

_SHIFT = re.compile(r"^([xyz])([+-])(\d+(?:\.\d+)?)mm$")
_RANGE = re.compile(r"^range([+-])(\d+(?:\.\d+)?)%$")
_AXES = {"x": 0, "y": 1, "z": 2}


@dataclass(frozen=True)
class ErrorScenario:
    """One setup / range error scenario.

    Attributes
    ----------
    name : str
        Its name (module docstring); ``"nominal"`` for no error.
    shift_cm : (3,) tuple of float
        Setup shift of the patient relative to the beams, cm, patient x/y/z.
    range_error : float
        Relative error of the stopping-power ratio, ``delta`` (true RSP = planned x (1 + delta)).
    """

    name: str
    shift_cm: tuple[float, float, float] = (0.0, 0.0, 0.0)
    range_error: float = 0.0

    @property
    def is_nominal(self) -> bool:
        return self.range_error == 0.0 and not any(self.shift_cm)

    @property
    def rsp_scale(self) -> float:
        """The factor the planned RSP is multiplied by."""
        return 1.0 + self.range_error

    def isocentre_cm(self, isocentre_cm) -> np.ndarray:
        """Where the isocentre sits in the (fixed) patient's coordinates under this shift, cm."""
        return np.asarray(isocentre_cm, dtype=float).reshape(3) - np.asarray(self.shift_cm, float)

    def attrs(self) -> dict:
        """What a perturbed-dose file records of its scenario."""
        return {"scenario": self.name,
                "setup_shift_cm": np.asarray(self.shift_cm, dtype=np.float64),
                "range_error": float(self.range_error)}


NOMINAL = ErrorScenario("nominal")


def _fmt(v: float) -> str:
    return f"{v:+g}"


def parse_scenario(name: str) -> ErrorScenario:
    """The scenario of a name such as ``x+3mm``, ``range-3.5%`` or ``z-2mm_range+3.5%``.

    Raises
    ------
    ConfigError
        One line naming the part that is not understood or out of range.
    """
    name = str(name).strip()
    if name == "nominal":
        return NOMINAL
    shift = [0.0, 0.0, 0.0]
    delta = 0.0
    seen: set[str] = set()
    for part in name.split("_"):
        m, r = _SHIFT.match(part), _RANGE.match(part)
        if m:
            axis, sign, mag = m.groups()
            key = axis
            value_mm = float(sign + mag)
            if abs(value_mm) > MAX_SHIFT_MM:
                raise ConfigError(f"uncertainty scenario '{name}': a setup shift of {value_mm:g} mm "
                                  f"is beyond {MAX_SHIFT_MM:g} mm")
            shift[_AXES[axis]] = value_mm / 10.0
        elif r:
            sign, mag = r.groups()
            key = "range"
            pct = float(sign + mag)
            if abs(pct) > MAX_RANGE_PERCENT:
                raise ConfigError(f"uncertainty scenario '{name}': a range error of {pct:g} % is "
                                  f"beyond {MAX_RANGE_PERCENT:g} %")
            delta = pct / 100.0
        else:
            raise ConfigError(f"unknown uncertainty scenario '{name}': '{part}' is neither a setup "
                              "shift (x+3mm, y-3mm, z+2.5mm) nor a range error (range+3.5%); "
                              f"sets: {', '.join(SETS)}")
        if key in seen:
            raise ConfigError(f"uncertainty scenario '{name}': '{key}' is given twice")
        seen.add(key)
    scen = ErrorScenario(canonical_name(tuple(shift), delta), tuple(shift), delta)
    if scen.is_nominal:
        return NOMINAL
    return scen


def canonical_name(shift_cm, range_error: float) -> str:
    """The one name of a scenario: shifts in x, y, z order, then the range (``nominal`` if none)."""
    parts = [f"{ax}{_fmt(10.0 * v)}mm" for ax, v in zip("xyz", shift_cm, strict=True) if v != 0.0]
    if range_error != 0.0:
        parts.append(f"range{_fmt(100.0 * range_error)}%")
    return "_".join(parts) or "nominal"


def lung_set(shift_mm: float = 3.0, range_percent: float = 3.5, kind: str = "single") -> list[str]:
    """Names of the usual lung error set: ``single`` (one error at a time: 6 shifts + 2 ranges),
    ``combined`` (each shift with each range error), ``all`` (both)."""
    shifts = [f"{ax}{s}{shift_mm:g}mm" for ax in "xyz" for s in "+-"]
    ranges = [f"range{s}{range_percent:g}%" for s in "+-"]
    single = shifts + ranges
    combined = [f"{a}_{b}" for a in shifts for b in ranges]
    return {"single": single, "combined": combined, "all": single + combined}[kind]


#: Named sets ``--uncertainty`` accepts beside scenario names.
SETS = {"lung": lung_set(kind="single"), "lung-combined": lung_set(kind="combined"),
        "lung-all": lung_set(kind="all")}


def scenario_list(spec: str | list[str] | tuple[str, ...]) -> list[ErrorScenario]:
    """The scenarios of a comma-separated list of names and set names, in order, without
    repeats (``nominal`` is left out: it is the spot file itself).

    Raises
    ------
    ConfigError
        For an empty list, or any name :func:`parse_scenario` refuses.
    """
    items = spec.split(",") if isinstance(spec, str) else list(spec)
    items = [s.strip() for s in items if s.strip()]
    if not items:
        raise ConfigError("--uncertainty: no scenario named (e.g. lung, x+3mm, range-3.5%)")
    out: list[ErrorScenario] = []
    for item in items:
        for n in SETS.get(item, [item]):
            scen = parse_scenario(n)
            if not scen.is_nominal and scen.name not in {s.name for s in out}:
                out.append(scen)
    return out
