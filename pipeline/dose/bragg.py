"""Bortfeld's (1997) analytical Bragg curve: laterally integrated depth dose in water.

Model (T. Bortfeld, "An analytical approximation of the Bragg curve for therapeutic proton
beams", Med Phys 24:2024-2033, 1997, eqs. 26-29):

* range–energy power law ``R = alpha E^p`` with ``p = 1.77``; the prefactor is chosen per energy
  so that ``R0 = alpha E0^p`` equals the PSTAR CSDA range (:mod:`ipao.dose.range_energy`);
* primary fluence lost to nuclear interactions linearly with residual range,
  ``Phi(z) = Phi0 (1 + beta (R0 - z)) / (1 + beta R0)`` with ``beta = 0.012 /cm``, a fraction
  ``gamma = 0.6`` of the energy released that way deposited locally;
* a Gaussian spread of the range with
  ``sigma^2 = sigma_mono^2 + sigma_E^2 (dR/dE)^2``, ``sigma_mono = 0.012 R0^0.935`` cm
  (range straggling) and ``sigma_E`` the beam's energy spread (MeV);
* the convolution of the power-law curve with that Gaussian, in closed form with parabolic
  cylinder functions ``D_nu`` (``scipy.special.pbdv``).

The fraction ``epsilon`` of low-energy primaries in Bortfeld's fluence model is a parameter
(default 0: a clean, monoenergetic-plus-spread beam), so the energy deposited per proton is the
initial kinetic energy minus what nuclear interactions carry away.

Unit of the laterally integrated dose returned here: Gy·cm² per proton (``MeV / (g/cm²)`` per
proton times ``MEV_PER_G_TO_GY``), i.e. dose times area for a unit-fluence-integral pencil.
"""

from __future__ import annotations

import numpy as np
from scipy.special import gamma as gamma_fn
from scipy.special import pbdv

from .range_energy import BORTFELD_P, bortfeld_alpha, csda_range_cm

#: 1 MeV/g in Gy (1.602176634e-13 J / 1e-3 kg).
MEV_PER_G_TO_GY = 1.602176634e-10
#: Fluence-loss slope of primary protons in water, 1/cm (Bortfeld 1997).
BETA_NUCLEAR = 0.012
#: Fraction of the energy of non-elastic nuclear interactions deposited locally (Bortfeld 1997).
GAMMA_LOCAL = 0.6
#: Beyond |zeta| = (R0 - z)/sigma above this, pbdv overflows: use the unstraggled curve
#: (shallow side, relative error ~ 0.7/(2 zeta^2) < 0.05 %) or zero (distal side, < 1e-190).
_ZETA_SWITCH = 30.0


def range_straggling_sigma_cm(energy_mev: float, sigma_e_mev: float = 0.0) -> float:
    """Width of the Gaussian range spread of a proton beam in water.

    Parameters
    ----------
    energy_mev : float
        Initial kinetic energy E0, MeV.
    sigma_e_mev : float
        Energy spread of the beam (one standard deviation, absolute), MeV.

    Returns
    -------
    float
        ``sigma = sqrt(sigma_mono^2 + sigma_E^2 (dR/dE)^2)``, cm of water, with
        ``sigma_mono = 0.012 R0^0.935`` and ``dR/dE = p R0 / E0``.
    """
    r0 = float(csda_range_cm(energy_mev))
    sigma_mono = 0.012 * r0**0.935
    dr_de = BORTFELD_P * r0 / float(energy_mev)
    return float(np.hypot(sigma_mono, sigma_e_mev * dr_de))


def bortfeld_idd(
    depth_cm,
    energy_mev: float,
    sigma_e_mev: float = 0.0,
    *,
    beta: float = BETA_NUCLEAR,
    gamma: float = GAMMA_LOCAL,
    epsilon: float = 0.0,
    part: str = "total",
) -> np.ndarray:
    """Laterally integrated depth dose per proton in water (Bortfeld 1997).

    Parameters
    ----------
    depth_cm : array_like
        Water-equivalent depth z, cm (g/cm²), any shape. Depths below 0 give 0.
    energy_mev : float
        Initial kinetic energy E0, MeV.
    sigma_e_mev : float
        Beam energy spread (one standard deviation), MeV.
    beta, gamma, epsilon : float
        Bortfeld's nuclear fluence-loss slope (1/cm), locally deposited fraction of nuclear
        energy loss, and fraction of low-energy primaries.
    part : {"total", "nuclear"}
        ``"nuclear"``: only the locally deposited energy of non-elastic nuclear interactions
        (the ``gamma`` terms of eqs. 26 and 29), which the engine's nuclear halo spreads
        laterally (:mod:`ipao.dose.influence_v2`); the rest is the primaries' electromagnetic
        stopping. ``"total"``: both.

    Returns
    -------
    ndarray
        Laterally integrated dose, Gy·cm² per proton, same shape as ``depth_cm``.
    """
    if part not in ("total", "nuclear"):
        raise ValueError(f"part must be 'total' or 'nuclear', got {part!r}")
    z = np.asarray(depth_cm, dtype=float)
    p = BORTFELD_P
    r0 = float(csda_range_cm(energy_mev))
    alpha = bortfeld_alpha(energy_mev)
    sigma = range_straggling_sigma_cm(energy_mev, sigma_e_mev)
    norm = 1.0 / (p * alpha ** (1.0 / p) * (1.0 + beta * r0))  # rho = 1 g/cm³
    out = np.zeros(z.shape, dtype=float)
    zeta = (r0 - z) / sigma
    inside = z >= 0.0

    # shallow side: the unstraggled curve (eq. 26) is the large-zeta limit of eq. 29
    far = inside & (zeta > _ZETA_SWITCH)
    x = r0 - z[far]
    if part == "total":
        out[far] = norm * (
            x ** (1.0 / p - 1.0) + (beta + gamma * beta * p + epsilon * p / r0) * x ** (1.0 / p)
        )
    else:
        out[far] = norm * gamma * beta * p * x ** (1.0 / p)

    near = inside & (np.abs(zeta) <= _ZETA_SWITCH)
    zn = zeta[near]
    d1, _ = pbdv(-1.0 / p, -zn)
    d2, _ = pbdv(-1.0 / p - 1.0, -zn)
    pref = np.exp(-0.25 * zn * zn) * sigma ** (1.0 / p) * gamma_fn(1.0 / p) / np.sqrt(2.0 * np.pi)
    if part == "total":
        val = norm * pref * (d1 / sigma + (beta / p + gamma * beta + epsilon / r0) * d2)
    else:
        val = norm * pref * gamma * beta * d2
    out[near] = np.where(np.isfinite(val), np.maximum(val, 0.0), 0.0)
    return out * MEV_PER_G_TO_GY
