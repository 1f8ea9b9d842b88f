"""A range shifter: a slab upstream of the patient that lowers every spot's range.

A machine's lowest energy (70 MeV on the default machine, 4.1 cm of water) cannot reach a
target shallower than its range; the beam is then sent through a slab of water-equivalent
thickness ``t`` (WET, cm) placed at ``distance_cm`` from the isocentre (its downstream face).
The slab is modelled as water of thickness ``t``:

* range: a spot of nominal energy ``E`` leaves the slab with the residual energy
  ``E' = E(R(E) - t)`` (CSDA range in water, PSTAR), so its range in the patient is
  ``R(E) - t``; the depth dose is the one of ``E'``;
* range spread: the slab straggles like water, so the shifted beam keeps the unshifted
  beam's total range spread ``sigma_R`` (Bortfeld's ``sigma_mono`` and the energy spread,
  :func:`ipao.dose.bragg.range_straggling_sigma_cm`): the energy spread of ``E'`` is the one
  that gives that ``sigma_R`` at the residual range;
* fluence: the primaries lost to nuclear interactions in the slab do not reach the patient,
  by Bortfeld's linear fluence loss (``beta = 0.012 /cm``): protons per MU times
  ``(1 + beta (R0 - t)) / (1 + beta R0)``;
* spot size: multiple Coulomb scattering in the slab widens the spot at the isocentre by

      sigma_RS^2 = ∫_0^t (t + d - z)^2 T(z) dz,

  the Fermi–Eyges spatial moment of the slab's scattering at the isocentre, ``d`` =
  ``distance_cm`` of drift in air (no scattering in air), ``T`` Highland's scattering power of
  water along the slowing-down (V. L. Highland, NIM 129:497, 1975; the same moments as the
  spot's width in the patient, :func:`ipao.dose.lateral.mcs_moments_on_grid`), with
  Highland's logarithmic correction for the slab's thickness. For a slab thin against the
  drift this is Gottschalk's "projected angle times drift" estimate
  ``sigma_RS = theta_0 (d + t/2)`` with Highland's ``theta_0`` of the slab (B. Gottschalk,
  "On the scattering power of radiotherapy protons", Med. Phys. 37:352, 2010; the
  ``theta_0 x (drift + t/2)`` form of a scatterer's virtual point at its mid-plane). The
  spot's size in air at the isocentre becomes ``sqrt(sigma_air^2 + sigma_RS^2)``.

Inside the patient the spot then widens as a beam of ``E'`` entering it (the slab's angular
spread carried on past the isocentre is left out: over the few cm of a shallow target it adds
``theta_0 x depth``, under 10 % of ``sigma_RS`` at 30 cm of drift).

Both dose engines take this through the beam model (:meth:`ipao.dose.BeamModel.with_range_shifter`):
the pencil-beam table of a nominal energy is the one of ``E'`` with the widened spot and the
reduced fluence, so ``pencil-v1`` and ``pencil-v2`` need no code of their own.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..core.errors import ConfigError
from .range_energy import BORTFELD_P, csda_range_cm, energy_from_range

#: Bortfeld's fraction of primaries lost to nuclear interactions per cm of water.
BETA_NUCLEAR_PER_CM = 0.012
#: The slab's depth step for the scattering integral, cm.
_STEP_CM = 0.005
#: Thicknesses the import chooses from when a field needs a shifter: the smallest multiple
#: of this step (cm WET) that brings the shallowest layer into the machine's range.
AUTO_STEP_CM = 0.5


@dataclass(frozen=True)
class RangeShifter:
    """A slab of water-equivalent thickness ``wet_cm`` (cm) whose downstream face is
    ``distance_cm`` (cm) upstream of the isocentre."""

    wet_cm: float
    distance_cm: float = 30.0

    def __post_init__(self) -> None:
        if not (0.0 < self.wet_cm <= 30.0 and math.isfinite(self.wet_cm)):
            raise ConfigError(f"range shifter: wet_cm must be in (0, 30] cm, got {self.wet_cm:g}")
        if not (0.0 <= self.distance_cm <= 300.0 and math.isfinite(self.distance_cm)):
            raise ConfigError("range shifter: distance_cm must be in [0, 300] cm, got "
                              f"{self.distance_cm:g}")

    def check(self, energy_mev: float) -> float:
        """CSDA range (cm) of ``energy_mev`` (MeV) after the slab; ConfigError when the slab
        stops the beam (residual range below 1 mm)."""
        r = float(csda_range_cm(energy_mev)) - self.wet_cm
        if r < 0.1:
            raise ConfigError(f"range shifter of {self.wet_cm:g} cm WET stops a {energy_mev:g} MeV "
                              f"beam (range {r + self.wet_cm:.2f} cm)")
        return r

    def residual_energy_mev(self, energy_mev: float) -> float:
        """Kinetic energy (MeV) of a ``energy_mev`` proton after the slab: ``E(R(E) - t)``."""
        return float(energy_from_range(self.check(energy_mev)))

    def fluence_factor(self, energy_mev: float) -> float:
        """Fraction of the primaries that leave the slab (Bortfeld's nuclear loss)."""
        r0 = float(csda_range_cm(energy_mev))
        return (1.0 + BETA_NUCLEAR_PER_CM * (r0 - self.wet_cm)) / (1.0 + BETA_NUCLEAR_PER_CM * r0)

    def sigma_at_isocentre_cm(self, energy_mev: float) -> float:
        """Spot widening at the isocentre by scattering in the slab, cm (module docstring)."""
        from .lateral import highland_log_correction, mcs_moments_on_grid

        self.check(energy_mev)
        n = max(int(math.ceil(self.wet_cm / _STEP_CM)), 1)
        z = np.linspace(0.0, self.wet_cm, n + 1)
        m0, m1, m2 = mcs_moments_on_grid(z, energy_mev)[:, -1]
        lever = self.wet_cm + self.distance_cm
        var = max(lever * lever * m0 - 2.0 * lever * m1 + m2, 0.0)
        return float(math.sqrt(var) * highland_log_correction(self.wet_cm))

    def residual_energy_spread_mev(self, energy_mev: float, sigma_e_mev: float) -> float:
        """Energy spread (MeV, one sd) of the beam after the slab that keeps the unshifted
        beam's total range spread (module docstring)."""
        from .bragg import range_straggling_sigma_cm

        sigma_r = range_straggling_sigma_cm(energy_mev, sigma_e_mev)
        r1 = self.check(energy_mev)
        e1 = float(energy_from_range(r1))
        mono = 0.012 * r1**0.935
        dr_de = BORTFELD_P * r1 / e1
        return float(math.sqrt(max(sigma_r**2 - mono**2, 0.0)) / dr_de)


def theta0_highland_rad(energy_mev: float, wet_cm: float) -> float:
    """Highland's projected scattering angle (rad) of a water slab of ``wet_cm`` cm for a
    proton entering it with ``energy_mev`` MeV, with ``p v`` at the slab's mid-depth energy:
    ``14.1 MeV / pv sqrt(L / X0) (1 + log10(L / X0) / 9)`` (the reference of
    :meth:`RangeShifter.sigma_at_isocentre_cm` for a thin slab)."""
    from .lateral import HIGHLAND_ES_MEV, X0_WATER_CM, momentum_velocity_mev

    e_mid = float(energy_from_range(float(csda_range_cm(energy_mev)) - 0.5 * wet_cm))
    x = wet_cm / X0_WATER_CM
    return float(HIGHLAND_ES_MEV / momentum_velocity_mev(e_mid) * math.sqrt(x)
                 * (1.0 + math.log10(x) / 9.0))


def auto_thickness_cm(shallowest_cm: float, lowest_range_cm: float) -> float:
    """The thickness (cm WET) the import chooses: the smallest multiple of
    :data:`AUTO_STEP_CM` that brings a layer at ``shallowest_cm`` to the lowest energy's
    range ``lowest_range_cm``."""
    deficit = lowest_range_cm - shallowest_cm
    return float(max(math.ceil(deficit / AUTO_STEP_CM - 1e-9), 1) * AUTO_STEP_CM)
