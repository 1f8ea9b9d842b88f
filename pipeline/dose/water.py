"""Characteristics of a pencil beam in water, for ``ipao beam-model`` and commissioning checks."""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from .beam_model import BeamModel
from .tables import PencilBeamTable, pencil_beam_table

#: Fractions of R80 at which the spot width is reported.
SIGMA_DEPTH_FRACTIONS = (0.25, 0.50, 0.75, 0.95)


@dataclass(frozen=True)
class WaterBeamSummary:
    """Depth-dose and spot-size characteristics of one energy in water (lengths in mm).

    Attributes
    ----------
    energy_mev : float
        Beam energy, MeV.
    csda_range_mm : float
        PSTAR CSDA range, mm.
    peak_depth_mm : float
        Depth of the Bragg-peak maximum, mm.
    r80_mm, r20_mm : float
        Distal depths where the dose falls to 80 % and 20 % of the maximum, mm.
    distal_falloff_mm : float
        ``r20_mm - r80_mm``, mm.
    sigma_surface_mm : float
        Spot sigma at the water surface, mm.
    sigma_25_mm, sigma_50_mm, sigma_75_mm, sigma_95_mm : float
        Spot sigma at 25, 50, 75, 95 % of R80, mm.
    sigma_air_mm : float
        Spot sigma in air at isocentre (beam model), mm.
    sigma_e_mev : float
        Energy spread (beam model), MeV.
    protons_per_mu : float
        Protons per MU (beam model).
    """

    energy_mev: float
    csda_range_mm: float
    peak_depth_mm: float
    r80_mm: float
    r20_mm: float
    distal_falloff_mm: float
    sigma_surface_mm: float
    sigma_25_mm: float
    sigma_50_mm: float
    sigma_75_mm: float
    sigma_95_mm: float
    sigma_air_mm: float
    sigma_e_mev: float
    protons_per_mu: float

    def as_dict(self) -> dict[str, float]:
        """Field name -> value (one CSV row)."""
        return asdict(self)


def distal_depth_cm(table: PencilBeamTable, level: float) -> float:
    """Depth (cm) beyond the peak where the IDD falls to ``level`` × its maximum (0 < level < 1)."""
    d = table.idd_gy_cm2
    z = table.depth_cm
    i = int(np.argmax(d))
    target = level * d[i]
    tail = d[i:]
    j = int(np.argmax(tail < target))  # first entry below the level
    if j == 0:
        return float(z[-1])
    a, b = tail[j - 1], tail[j]
    za, zb = z[i + j - 1], z[i + j]
    return float(za + (a - target) / (a - b) * (zb - za))


def water_beam_summary(energy_mev: float, beam_model: BeamModel) -> WaterBeamSummary:
    """Bragg-peak depth, R80, R20, distal fall-off and spot sizes of one energy in water.

    Parameters
    ----------
    energy_mev : float
        Beam energy, MeV (within the beam model's table).
    beam_model : BeamModel
        Machine data.

    Returns
    -------
    WaterBeamSummary
        Lengths in mm.
    """
    t = pencil_beam_table(energy_mev, beam_model)
    r80 = distal_depth_cm(t, 0.8)
    r20 = distal_depth_cm(t, 0.2)
    peak = float(t.depth_cm[int(np.argmax(t.idd_gy_cm2))])
    sig = [float(t.sigma_at(f * r80)) * 10.0 for f in SIGMA_DEPTH_FRACTIONS]
    return WaterBeamSummary(
        energy_mev=float(energy_mev),
        csda_range_mm=10.0 * t.csda_range_cm,
        peak_depth_mm=10.0 * peak,
        r80_mm=10.0 * r80,
        r20_mm=10.0 * r20,
        distal_falloff_mm=10.0 * (r20 - r80),
        sigma_surface_mm=10.0 * float(t.sigma_at(0.0)),
        sigma_25_mm=sig[0],
        sigma_50_mm=sig[1],
        sigma_75_mm=sig[2],
        sigma_95_mm=sig[3],
        sigma_air_mm=10.0 * t.sigma_air_cm,
        sigma_e_mev=t.sigma_e_mev,
        protons_per_mu=float(beam_model.protons_per_mu_at(energy_mev)),
    )


def water_depth_dose_curve(
    energy_mev: float, beam_model: BeamModel, step_mm: float = 0.5
) -> tuple[np.ndarray, np.ndarray]:
    """Laterally integrated depth dose of one energy in water.

    Parameters
    ----------
    energy_mev : float
        Beam energy, MeV.
    beam_model : BeamModel
        Machine data.
    step_mm : float
        Depth step, mm.

    Returns
    -------
    depth_mm : ndarray, shape (n,)
        Depths from 0 to the end of the tabulated tail, mm.
    idd_gy_mm2 : ndarray, shape (n,)
        Laterally integrated dose per proton, Gy·mm² (= Gy·cm² × 100).
    """
    if not step_mm > 0:
        raise ValueError(f"step_mm must be positive, got {step_mm}")
    t = pencil_beam_table(energy_mev, beam_model)
    depth_mm = np.arange(0.0, 10.0 * t.max_depth_cm + 1e-9, step_mm)
    return depth_mm, 100.0 * t.idd_at(depth_mm / 10.0)
