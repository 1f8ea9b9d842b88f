"""CT numbers (HU) <-> mass density and relative stopping power: the calibration table.

The table (``data/hu_calibration.toml``, or the user's own of the same layout) lists points
``[HU, density g/cm^3, RSP]``, strictly increasing in all three; between them the curve is
linear, beyond the last point the last segment is extrapolated, below the first point the
first value is kept. ``ipao import`` reads CT through :meth:`HuCalibration.density` and
:meth:`HuCalibration.rsp`; ``ipao export-dicom`` writes a phantom's density through the
inverse, :meth:`HuCalibration.hu`. Because the curves are piecewise linear on the same
points, density -> HU -> density is the identity (up to the 1 HU rounding of the stored
pixels) and RSP(HU) equals the dose engine's density -> RSP curve wherever the table's
(density, RSP) points are the engine's (the shipped table's are).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..core.config import data_file, read_toml
from ..core.errors import ConfigError

DEFAULT_CALIBRATION = "hu_calibration.toml"


@dataclass(frozen=True)
class HuCalibration:
    """A HU -> (density, RSP) table; see the module docstring."""

    name: str
    hu: np.ndarray
    density_g_cm3: np.ndarray
    rsp_values: np.ndarray
    source: str = ""

    def _interp(self, x: np.ndarray, xp: np.ndarray, fp: np.ndarray) -> np.ndarray:
        x = np.asarray(x, np.float64)
        out = np.interp(x, xp, fp)
        slope = (fp[-1] - fp[-2]) / (xp[-1] - xp[-2])
        return np.where(x > xp[-1], fp[-1] + slope * (x - xp[-1]), out)

    def density(self, hu) -> np.ndarray:
        """Mass density (g/cm^3, float64) of CT numbers ``hu``."""
        return self._interp(hu, self.hu, self.density_g_cm3)

    def rsp(self, hu) -> np.ndarray:
        """Relative stopping power (float64) of CT numbers ``hu``."""
        return self._interp(hu, self.hu, self.rsp_values)

    def hu_of_density(self, density) -> np.ndarray:
        """The inverse: CT numbers (float64) of mass densities (clipped below at the first
        point's density)."""
        d = np.maximum(np.asarray(density, np.float64), self.density_g_cm3[0])
        return self._interp(d, self.density_g_cm3, self.hu)


def load_calibration(path: str | Path | None = None) -> HuCalibration:
    """Read a calibration table (default: ``hu_calibration.toml`` of ``--data``, else the
    packaged one); one-line :class:`ConfigError` for a malformed table."""
    p = Path(path) if path is not None else data_file(DEFAULT_CALIBRATION)
    table = read_toml(p)
    src = str(p)
    for key in table:
        if key not in ("name", "points"):
            raise ConfigError(f"{src}: unknown key '{key}' (allowed: name, points)")
    pts = table.get("points")
    if not isinstance(pts, list) or len(pts) < 2:
        raise ConfigError(f"{src}: points: expected an array of at least 2 [HU, density, RSP] rows")
    rows = []
    for i, row in enumerate(pts):
        ok = (isinstance(row, list) and len(row) == 3
              and all(isinstance(v, int | float) and not isinstance(v, bool) for v in row))
        if not ok:
            raise ConfigError(f"{src}: points[{i}]: expected [HU, density, RSP] (3 numbers)")
        rows.append([float(v) for v in row])
    a = np.asarray(rows)
    if not np.all(np.isfinite(a)):
        raise ConfigError(f"{src}: points: every value must be finite")
    for col, what in enumerate(("HU", "density", "RSP")):
        bad = np.flatnonzero(np.diff(a[:, col]) <= 0)
        if bad.size:
            raise ConfigError(f"{src}: points[{bad[0] + 1}]: {what} must rise strictly from row "
                              "to row (the curve must be invertible)")
    if a[0, 1] < 0 or a[0, 2] < 0:
        raise ConfigError(f"{src}: points[0]: density and RSP must be >= 0")
    name = table.get("name", p.stem)
    if not isinstance(name, str):
        raise ConfigError(f"{src}: name: expected a string")
    return HuCalibration(name=name, hu=a[:, 0].copy(), density_g_cm3=a[:, 1].copy(),
                         rsp_values=a[:, 2].copy(), source=src)
