"""Per-energy lookup tables of a pencil beam in water: depth dose and lateral width.

Evaluating the Bortfeld curve (parabolic cylinder functions) and the Fermi–Eyges integral for
every voxel and spot would be slow, so each (energy, machine) pair is tabulated once on a fine
uniform grid of water-equivalent depth (``TABLE_STEP_CM`` = 0.05 mm) and evaluated by linear
interpolation. Tables are cached per (energy, sigma_E, sigma_air).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from .beam_model import BeamModel
from .bragg import bortfeld_idd, range_straggling_sigma_cm
from .lateral import mcs_moments_on_grid, sigma_mcs_on_grid
from .range_energy import csda_range_cm

#: Depth step of the lookup tables, cm (0.05 mm).
TABLE_STEP_CM = 0.005
#: Tables extend this many range-straggling sigmas beyond the CSDA range (dose there < 1e-12
#: of the peak).
TABLE_TAIL_SIGMAS = 8.0


@dataclass(frozen=True, eq=False)
class PencilBeamTable:
    """A pencil beam of one energy in water, tabulated over depth.

    Attributes
    ----------
    energy_mev : float
        Initial kinetic energy, MeV.
    sigma_e_mev, sigma_air_cm : float
        Energy spread (MeV) and spot size in air at isocentre (cm) used.
    step_cm : float
        Depth step of the tables, cm; entry ``i`` is at depth ``i * step_cm``.
    idd_gy_cm2 : ndarray, shape (n,)
        Laterally integrated dose per proton, Gy·cm².
    sigma_mcs_cm : ndarray, shape (n,)
        Multiple-scattering width, cm.
    csda_range_cm : float
        CSDA range R0, cm of water.
    mcs_moments : ndarray, shape (3, n)
        Cumulative moments ``M_n(z) = ∫_0^z z'^n T dz'`` of water's Highland scattering power
        (:func:`ipao.dose.lateral.mcs_moments_on_grid`), for the engine ``pencil-v2``.
    idd_cumulative : ndarray, shape (n,)
        ``∫_0^z IDD dz'`` (trapezoid on the table grid), Gy·cm³ per proton, for depth averages.
    nuclear_idd_gy_cm2, nuclear_cumulative : ndarray, shape (n,)
        The part of ``idd_gy_cm2`` (and of its cumulative) that is the locally deposited energy
        of non-elastic nuclear interactions (:func:`ipao.dose.bragg.bortfeld_idd`,
        ``part="nuclear"``), which the nuclear halo of ``pencil-v2-halo`` spreads laterally.
    """

    energy_mev: float
    sigma_e_mev: float
    sigma_air_cm: float
    step_cm: float
    idd_gy_cm2: np.ndarray
    sigma_mcs_cm: np.ndarray
    csda_range_cm: float
    mcs_moments: np.ndarray | None = None
    idd_cumulative: np.ndarray | None = None
    nuclear_idd_gy_cm2: np.ndarray | None = None
    nuclear_cumulative: np.ndarray | None = None

    @property
    def depth_cm(self) -> np.ndarray:
        """Depths of the table entries, cm, shape ``(n,)``."""
        return self.step_cm * np.arange(len(self.idd_gy_cm2))

    @property
    def max_depth_cm(self) -> float:
        """Deepest tabulated depth, cm; the dose is zero beyond."""
        return self.step_cm * (len(self.idd_gy_cm2) - 1)

    @property
    def sigma_total_cm(self) -> np.ndarray:
        """Total lateral width ``sqrt(sigma_air^2 + sigma_MCS^2)``, cm, shape ``(n,)``."""
        return np.sqrt(self.sigma_air_cm**2 + self.sigma_mcs_cm**2)

    def idd_at(self, depth_cm) -> np.ndarray:
        """Laterally integrated dose per proton, Gy·cm², at water-equivalent depths (cm)."""
        d = np.asarray(depth_cm, dtype=float)
        return np.interp(d, self.depth_cm, self.idd_gy_cm2, left=0.0, right=0.0)

    def sigma_mcs_at(self, depth_cm) -> np.ndarray:
        """Multiple-scattering width, cm, at water-equivalent depths (cm)."""
        d = np.asarray(depth_cm, dtype=float)
        return np.interp(d, self.depth_cm, self.sigma_mcs_cm)

    def sigma_at(self, depth_cm) -> np.ndarray:
        """Total spot width ``sqrt(sigma_air^2 + sigma_MCS^2)``, cm, at depths (cm)."""
        return np.sqrt(self.sigma_air_cm**2 + self.sigma_mcs_at(depth_cm) ** 2)


@lru_cache(maxsize=512)
def _build(energy_mev: float, sigma_e_mev: float, sigma_air_cm: float) -> PencilBeamTable:
    r0 = float(csda_range_cm(energy_mev))
    sig = range_straggling_sigma_cm(energy_mev, sigma_e_mev)
    n = int(np.ceil((r0 + TABLE_TAIL_SIGMAS * sig) / TABLE_STEP_CM)) + 1
    z = TABLE_STEP_CM * np.arange(n)
    idd = bortfeld_idd(z, energy_mev, sigma_e_mev)
    smcs = sigma_mcs_on_grid(z, energy_mev)
    moments = mcs_moments_on_grid(z, energy_mev)
    cum = np.concatenate([[0.0], np.cumsum(0.5 * TABLE_STEP_CM * (idd[1:] + idd[:-1]))])
    nuc = bortfeld_idd(z, energy_mev, sigma_e_mev, part="nuclear")
    ncum = np.concatenate([[0.0], np.cumsum(0.5 * TABLE_STEP_CM * (nuc[1:] + nuc[:-1]))])
    for a in (idd, smcs, moments, cum, nuc, ncum):
        a.setflags(write=False)
    return PencilBeamTable(
        energy_mev=energy_mev,
        sigma_e_mev=sigma_e_mev,
        sigma_air_cm=sigma_air_cm,
        step_cm=TABLE_STEP_CM,
        idd_gy_cm2=idd,
        sigma_mcs_cm=smcs,
        csda_range_cm=r0,
        mcs_moments=moments,
        idd_cumulative=cum,
        nuclear_idd_gy_cm2=nuc,
        nuclear_cumulative=ncum,
    )


def pencil_beam_table(energy_mev: float, beam_model: BeamModel) -> PencilBeamTable:
    """The (cached) water tables of a pencil beam of nominal ``energy_mev`` (MeV) from
    ``beam_model`` (with its range shifter, if any: the table of the beam after the slab,
    whose ``energy_mev`` is then the residual energy).

    Raises
    ------
    ConfigError
        If the energy lies outside the beam model's table.
    """
    # the beam entering the patient: with a range shifter its residual energy, energy spread
    # and widened spot (ipao.dose.range_shifter), so both engines see the slab alike
    e, sigma_e, sigma_air = beam_model.patient_beam(energy_mev)
    return _build(round(e, 9), round(sigma_e, 12), round(sigma_air, 12))
