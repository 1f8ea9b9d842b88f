"""Multiple-scattering power of body tissues relative to water, from their radiation lengths.

Highland's scattering power per unit *geometric* length of a material is proportional to
``1 / X0`` with ``X0`` its radiation length in cm (V. L. Highland, NIM 129:497, 1975; B.
Gottschalk, "On the scattering power of radiotherapy protons", Med Phys 37:352, 2010, who
discusses Highland-type scattering powers). At the same proton energy the ratio to water per
geometric cm is therefore

    f = rho X0_water / X0_material        (X0 in g/cm², rho in g/cm³),

and per unit *water-equivalent* thickness ``f / RSP``. The engine ``pencil-v2``
(:mod:`ipao.dose.fermi_eyges`) integrates ``f`` times water's Highland scattering power at the
residual energy along each ray in geometric coordinates.

Radiation lengths of the tissues are computed from their elemental compositions (mass
fractions) with the mixture rule ``1/X0 = sum_j w_j / X0_j`` (Particle Data Group, Review of
Particle Physics, "Passage of particles through matter", radiation length of mixtures), with
the elemental radiation lengths of the PDG's Atomic and Nuclear Properties tables (Tsai's
values, g/cm²). Compositions are those of ICRU Report 46 (1992; White, Woodard & Hammond, Br J
Radiol 60:907, 1987) for adult lung, skeletal muscle, adipose tissue and cortical bone; water
is H 11.19 %, O 88.81 % (36.08 g/cm², PDG's value), dry air 36.62 g/cm² (PDG).

The calibration uses the density nodes of :mod:`ipao.dose.rsp` (each node a reference tissue);
between nodes ``f`` is linear in density (``rho / X0`` mixes linearly by mass within a voxel),
above cortical bone it is extrapolated with bone's ``X0``. Since RSP is a strictly increasing
function of density through the same nodes, ``f`` is also given as a function of RSP
(:func:`scatter_from_rsp`), so the engine needs the stopping-power map only.

=====================  ===============  ==============  =====  ===============
tissue                 density (g/cm³)  X0 (g/cm²)      f      f / RSP
=====================  ===============  ==============  =====  ===============
air                    0.00121          36.62           0.0012 1.114
lung (inflated)        0.26             36.53           0.257  0.995
adipose                0.95             41.23           0.831  0.852
water                  1.00             36.08           1.000  1.000
muscle / soft tissue   1.05             36.81           1.029  0.989
cortical bone          1.85             26.99           2.473  1.459
=====================  ===============  ==============  =====  ===============
"""

from __future__ import annotations

import numpy as np

from .rsp import RSP_CALIBRATION_DENSITY, RSP_CALIBRATION_RSP

#: Elemental radiation lengths, g/cm² (PDG Atomic and Nuclear Properties).
ELEMENT_X0_G_CM2 = {
    "H": 63.04, "C": 42.70, "N": 37.99, "O": 34.24, "Na": 27.74, "Mg": 25.03,
    "P": 21.21, "S": 19.50, "Cl": 19.28, "K": 17.32, "Ca": 16.14,
}

#: Elemental compositions, percent by mass (ICRU Report 46; water stoichiometric).
TISSUE_COMPOSITION = {
    "water": {"H": 11.19, "O": 88.81},
    "lung": {"H": 10.3, "C": 10.5, "N": 3.1, "O": 74.9, "Na": 0.2, "P": 0.2, "S": 0.3,
             "Cl": 0.3, "K": 0.2},
    "adipose": {"H": 11.4, "C": 59.8, "N": 0.7, "O": 27.8, "Na": 0.1, "S": 0.1, "Cl": 0.1},
    "muscle": {"H": 10.2, "C": 14.3, "N": 3.4, "O": 71.0, "Na": 0.1, "P": 0.2, "S": 0.3,
               "Cl": 0.1, "K": 0.4},
    "cortical_bone": {"H": 3.4, "C": 15.5, "N": 4.2, "O": 43.5, "Na": 0.1, "Mg": 0.2,
                      "P": 10.3, "S": 0.3, "Ca": 22.5},
}

#: Radiation length of water, g/cm² (PDG), the reference of the ratios.
X0_WATER_G_CM2 = 36.08
#: Radiation length of dry air, g/cm² (PDG).
X0_AIR_G_CM2 = 36.62


def radiation_length_g_cm2(composition: dict[str, float]) -> float:
    """Radiation length (g/cm²) of a mixture from its mass fractions (percent or fractions):
    ``1/X0 = sum_j w_j / X0_j`` with PDG's elemental ``X0_j``."""
    total = float(sum(composition.values()))
    return 1.0 / sum(w / total / ELEMENT_X0_G_CM2[el] for el, w in composition.items())


def _node_x0() -> np.ndarray:
    """X0 (g/cm²) of the RSP calibration's nodes: vacuum, air, lung, adipose, water, muscle,
    cortical bone (vacuum gets air's, it has no mass)."""
    x = radiation_length_g_cm2
    c = TISSUE_COMPOSITION
    return np.array([X0_AIR_G_CM2, X0_AIR_G_CM2, x(c["lung"]), x(c["adipose"]), X0_WATER_G_CM2,
                     x(c["muscle"]), x(c["cortical_bone"])])


#: Scattering power per geometric cm relative to water, ``rho X0_w / X0``, at the RSP nodes.
SCATTER_CALIBRATION_F = RSP_CALIBRATION_DENSITY * X0_WATER_G_CM2 / _node_x0()


def scatter_from_density(density) -> np.ndarray:
    """Highland scattering power per geometric cm relative to water, ``rho X0_w / X0``.

    Parameters
    ----------
    density : array_like
        Mass density, g/cm³ (negative treated as 0).

    Returns
    -------
    ndarray
        ``f`` (water = 1), float32 for float32 input else float64.
    """
    d = np.asarray(density)
    dtype = np.float32 if d.dtype == np.float32 else np.float64
    x = np.clip(d.astype(np.float64, copy=False), 0.0, None)
    out = np.interp(x, RSP_CALIBRATION_DENSITY, SCATTER_CALIBRATION_F)
    slope = SCATTER_CALIBRATION_F[-1] / RSP_CALIBRATION_DENSITY[-1]  # bone's X0 beyond bone
    hi = x > RSP_CALIBRATION_DENSITY[-1]
    out = np.where(hi, slope * x, out)
    return out.astype(dtype)


def scatter_from_rsp(rsp) -> np.ndarray:
    """``f`` (:func:`scatter_from_density`) as a function of RSP: the density is recovered by
    inverting :func:`ipao.dose.rsp.rsp_from_density` (piecewise linear, strictly increasing)."""
    r = np.asarray(rsp)
    dtype = np.float32 if r.dtype == np.float32 else np.float64
    x = np.clip(r.astype(np.float64, copy=False), 0.0, None)
    rho = np.interp(x, RSP_CALIBRATION_RSP, RSP_CALIBRATION_DENSITY)
    slope = (RSP_CALIBRATION_RSP[-1] - RSP_CALIBRATION_RSP[-2]) / (
        RSP_CALIBRATION_DENSITY[-1] - RSP_CALIBRATION_DENSITY[-2])
    hi = x > RSP_CALIBRATION_RSP[-1]
    rho = np.where(hi, RSP_CALIBRATION_DENSITY[-1] + (x - RSP_CALIBRATION_RSP[-1]) / slope, rho)
    return scatter_from_density(rho).astype(dtype)
