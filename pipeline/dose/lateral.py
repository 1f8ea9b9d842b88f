"""Lateral spread of a proton pencil beam in water: multiple Coulomb scattering (MCS).

The projected lateral variance of a parallel pencil at water-equivalent depth ``z`` is the
Fermi–Eyges moment

    sigma_MCS^2(z) = ∫_0^z (z - z')^2 T(z') dz'

with the Highland scattering power (V. L. Highland, NIM 129:497, 1975; correction factor of
Lynch & Dahl, NIM B58:6, 1991 for the thickness ``z`` traversed so far):

    T(z') = (14.1 MeV / (p v(z')))^2 / X0 * [1 + log10(z / X0) / 9]^2,

``X0 = 36.08 cm`` the radiation length of water and ``p v`` from the residual kinetic energy
along Bortfeld's power law, ``E(z') = ((R0 - z') / alpha)^(1/p)`` (the same law as the depth
dose, so both end at the same range). Near the end of range the residual energy is floored at
``E_FLOOR_MEV``; beyond ``R0`` the width is held constant. This is the "Highland-based
Fermi–Eyges" approximation used by analytical pencil-beam algorithms; at the end of range it
gives about 2.2–2.5 % of the range, close to the Preston–Koehler values.

The spot's total width at depth adds the beam's size in air at isocentre in quadrature:
``sigma(z)^2 = sigma_air^2 + sigma_MCS(z)^2``.
"""

from __future__ import annotations

import numpy as np

from .range_energy import BORTFELD_P, bortfeld_alpha, csda_range_cm

#: Radiation length of liquid water, cm (PDG).
X0_WATER_CM = 36.08
#: Proton rest energy, MeV.
PROTON_MASS_MEV = 938.272
#: Highland's constant, MeV.
HIGHLAND_ES_MEV = 14.1
#: Residual energy floor at the end of range, MeV.
E_FLOOR_MEV = 1.0


def momentum_velocity_mev(kinetic_mev):
    """``p v`` of a proton with the given kinetic energy, MeV: ``T (T + 2 m) / (T + m)``."""
    t = np.asarray(kinetic_mev, dtype=float)
    return t * (t + 2.0 * PROTON_MASS_MEV) / (t + PROTON_MASS_MEV)


def sigma_mcs_cm(depth_cm, energy_mev: float, step_cm: float = 0.005) -> np.ndarray:
    """Lateral width from multiple Coulomb scattering of a pencil in water.

    Parameters
    ----------
    depth_cm : array_like
        Water-equivalent depths, cm, any shape (negative depths give 0).
    energy_mev : float
        Initial kinetic energy, MeV.
    step_cm : float
        Integration step, cm.

    Returns
    -------
    ndarray
        sigma_MCS, cm, same shape as ``depth_cm``.
    """
    z = np.asarray(depth_cm, dtype=float)
    r0 = float(csda_range_cm(energy_mev))
    grid = np.arange(0.0, r0 + step_cm, step_cm)
    grid = grid[grid <= r0]
    s = sigma_mcs_on_grid(grid, energy_mev)
    return np.interp(np.clip(z, 0.0, None), grid, s)


def mcs_moments_on_grid(depth_cm: np.ndarray, energy_mev: float) -> np.ndarray:
    """Cumulative moments of water's Highland scattering power on a depth grid.

    ``M_n(z) = ∫_0^min(z, R0) z'^n T(z') dz'`` for ``n = 0, 1, 2`` (trapezoid rule on the grid,
    ``T`` without the logarithmic correction, rad²/cm), constant beyond the CSDA range ``R0``.
    :func:`sigma_mcs_on_grid` is ``sqrt(z² M0 − 2 z M1 + M2)`` times the correction; the engine
    ``pencil-v2`` (:mod:`ipao.dose.fermi_eyges`) integrates the same moments in geometric depth.

    Parameters
    ----------
    depth_cm : ndarray, shape (n,)
        Increasing water-equivalent depths with ``depth_cm[0] == 0``, cm.
    energy_mev : float
        Initial kinetic energy, MeV.

    Returns
    -------
    ndarray, shape (3, n)
        ``M0`` (rad²), ``M1`` (rad² cm), ``M2`` (rad² cm²).
    """
    z = np.asarray(depth_cm, dtype=float)
    p = BORTFELD_P
    r0 = float(csda_range_cm(energy_mev))
    alpha = bortfeld_alpha(energy_mev)
    zc = np.minimum(z, r0)
    resid = np.maximum((np.maximum(r0 - zc, 0.0) / alpha) ** (1.0 / p), E_FLOOR_MEV)
    t = (HIGHLAND_ES_MEV / momentum_velocity_mev(resid)) ** 2 / X0_WATER_CM  # rad²/cm
    # cumulative moments A_n(z) = ∫_0^z z'^n T dz' by the trapezoid rule
    dz = np.diff(zc)
    moments = []
    for n in range(3):
        f = zc**n * t
        moments.append(np.concatenate([[0.0], np.cumsum(0.5 * dz * (f[1:] + f[:-1]))]))
    return np.stack(moments)


def highland_log_correction(thickness_cm) -> np.ndarray:
    """Highland's factor ``max(1 + log10(L / X0) / 9, 0)`` on the width for a thickness of
    ``L`` water-equivalent radiation lengths times ``X0_WATER_CM`` (0 where ``L <= 0``)."""
    zc = np.asarray(thickness_cm, dtype=float)
    with np.errstate(divide="ignore"):
        corr = 1.0 + np.log10(np.maximum(zc, 1e-6) / X0_WATER_CM) / 9.0
    return np.where(zc > 0, np.maximum(corr, 0.0), 0.0)


def sigma_mcs_on_grid(depth_cm: np.ndarray, energy_mev: float) -> np.ndarray:
    """sigma_MCS (cm) on an increasing depth grid starting at 0 (fine, <= 0.05 mm steps).

    Parameters
    ----------
    depth_cm : ndarray, shape (n,)
        Increasing water-equivalent depths with ``depth_cm[0] == 0``, cm.
    energy_mev : float
        Initial kinetic energy, MeV.

    Returns
    -------
    ndarray, shape (n,)
        sigma_MCS, cm; constant beyond the CSDA range.
    """
    z = np.asarray(depth_cm, dtype=float)
    zc = np.minimum(z, float(csda_range_cm(energy_mev)))
    a0, a1, a2 = mcs_moments_on_grid(z, energy_mev)
    var = zc * zc * a0 - 2.0 * zc * a1 + a2
    var = np.maximum(var, 0.0)
    return np.sqrt(var) * highland_log_correction(zc)
