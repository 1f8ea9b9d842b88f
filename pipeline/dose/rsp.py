"""Relative stopping power (RSP, stopping power relative to water) from mass density.

ipao's phantoms carry mass density, not CT numbers, so the calibration is a piecewise-linear
curve density -> RSP through reference tissues. RSP values are those of ICRU Report 46 / ICRP
reference tissue compositions with ICRU Report 49 stopping powers at therapeutic energies, as
tabulated in the literature on stoichiometric calibration (Schneider, Pedroni & Lomax 1996,
Phys Med Biol 41:111; Yang et al. 2012, Phys Med Biol 57:4095), rounded:

=====================  ===============  =====
tissue                 density (g/cm³)  RSP
=====================  ===============  =====
vacuum                 0.000            0.000
air                    0.00121          0.00107
lung (inflated)        0.26             0.258
adipose                0.95             0.976
water                  1.00             1.000
muscle / soft tissue   1.05             1.041
cortical bone          1.85             1.695
=====================  ===============  =====

Above cortical bone the last segment is extrapolated linearly (slope 0.8175 per g/cm³);
negative densities are treated as 0.
"""

from __future__ import annotations

import numpy as np

RSP_CALIBRATION_DENSITY = np.array([0.0, 0.00121, 0.26, 0.95, 1.00, 1.05, 1.85])
RSP_CALIBRATION_RSP = np.array([0.0, 0.00107, 0.258, 0.976, 1.000, 1.041, 1.695])


def rsp_from_density(density) -> np.ndarray:
    """Relative stopping power from mass density.

    Parameters
    ----------
    density : array_like
        Mass density, g/cm³, any shape.

    Returns
    -------
    ndarray
        RSP (dimensionless, water = 1), float32 if the input is float32 else float64, same
        shape as ``density``.
    """
    d = np.asarray(density)
    dtype = np.float32 if d.dtype == np.float32 else np.float64
    x = np.clip(d.astype(np.float64, copy=False), 0.0, None)
    out = np.interp(x, RSP_CALIBRATION_DENSITY, RSP_CALIBRATION_RSP)
    slope = (RSP_CALIBRATION_RSP[-1] - RSP_CALIBRATION_RSP[-2]) / (
        RSP_CALIBRATION_DENSITY[-1] - RSP_CALIBRATION_DENSITY[-2]
    )
    hi = x > RSP_CALIBRATION_DENSITY[-1]
    out = np.where(hi, RSP_CALIBRATION_RSP[-1] + slope * (x - RSP_CALIBRATION_DENSITY[-1]), out)
    return out.astype(dtype)
