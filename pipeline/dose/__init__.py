"""Dose: the analytical proton pencil-beam engine and what is built from it.

Owns the dose engine, the plan geometry it is computed for (:mod:`.plan_geometry`: fields,
spot grid, energy layers), the ``ipao generate`` stage (:mod:`.generate`: phantom + plan + engine
-> spot data) and the phase-mixed products of the per-phase dose-influence matrices
(:mod:`.products`, the ``dij`` that joins dose and optimization).

May import: :mod:`ipao.core`, :mod:`ipao.model`.

Modules: :mod:`.beam_model` (machine data), :mod:`.range_energy` (PSTAR range–energy),
:mod:`.bragg` (Bortfeld depth dose), :mod:`.lateral` (multiple Coulomb scattering),
:mod:`.tables` (per-energy lookup tables), :mod:`.rsp` (density -> stopping power),
:mod:`.raytrace` (water-equivalent path length), :mod:`.influence` (dose-influence matrices),
:mod:`.water` (beam characteristics in water). The Monte Carlo reference the engine is
measured against, MCsquare driven directly: :mod:`.mcsquare`, :mod:`.mcsquare_io`.
"""

from .beam_model import BeamModel, default_beam_model_path, load_default_beam_model
from .bragg import MEV_PER_G_TO_GY, bortfeld_idd, range_straggling_sigma_cm
from .influence import field_dose_influence
from .lateral import sigma_mcs_cm
from .range_energy import csda_range_cm, energy_from_range
from .raytrace import wepl_at_points
from .rsp import rsp_from_density
from .tables import PencilBeamTable, pencil_beam_table
from .water import WaterBeamSummary, water_beam_summary, water_depth_dose_curve

__all__ = [
    "MEV_PER_G_TO_GY",
    "BeamModel",
    "PencilBeamTable",
    "WaterBeamSummary",
    "bortfeld_idd",
    "csda_range_cm",
    "default_beam_model_path",
    "energy_from_range",
    "field_dose_influence",
    "load_default_beam_model",
    "pencil_beam_table",
    "range_straggling_sigma_cm",
    "rsp_from_density",
    "sigma_mcs_cm",
    "water_beam_summary",
    "water_depth_dose_curve",
    "wepl_at_points",
]
