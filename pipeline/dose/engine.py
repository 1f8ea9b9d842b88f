"""Which pencil-beam engine computes the dose-influence matrices.

``pencil-v1`` is the engine of the published results (docs/method.md §4.2): each point takes the
WEPL of its own ray, the spot's lateral width is water's Fermi–Eyges sigma at that WEPL, the
depth dose is sampled at the voxel centre.

``pencil-v2`` (issue 35, against MCsquare in lung) changes the first two of three things, each
switchable for attribution (:class:`EngineOptions`); ``pencil-v2-sub`` adds the third:

* ``geometric_mcs``: Fermi–Eyges in geometric depth with each material's scattering power
  (:mod:`ipao.dose.fermi_eyges`, :mod:`ipao.dose.scatter`); equals v1 in water;
* ``voxel_mean``: a matrix entry is the dose averaged over its voxel: the depth dose averaged
  over the voxel's water-equivalent depth extent (a box of ``h x RSP``; a cube has the
  variance ``h^2/12`` along any direction), and ``h^2/12`` added to the lateral variance;
  conserves the integral;
* ``sub_beams``: each spot split into ``n x n`` Gauss–Hermite sub-pencils of its fluence in air
  (offsets carrying ``sub_beam_fraction`` of ``sigma_air^2``), each with the WEPL and the
  lateral-spread correction of its own axis at the point's geometric depth.

``pencil-v2-fine`` (and ``pencil-v2-fine-halo``, with ``pencil-v2-halo``'s halo) replaces the
3 x 3 sub-beams by ``fine_spacing``: a square grid of narrow sub-pencils (spacing and width
``c sigma_air``, :mod:`ipao.dose.sub_pencils`), each on its own axis as above; offered for
measurement (results/notes/sub-pencils.md).

``pencil-v2`` is the default since the study was re-made on it (issue 35 item 4): against
MCsquare on P101 it brings the 4DRO plan's CTV D98 at phase 0 from +8.0 % to +2.9 % and D50
from +2.6 % to +1.8 % (results/notes/study-on-pencil-v2.md, the rule fixed before the run).
``pencil-v1`` stays selectable: it made the results in ``results/engine-v1/``.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from ..core.errors import ConfigError

#: Engine names ``ipao generate --engine`` accepts.
ENGINES = ("pencil-v1", "pencil-v2", "pencil-v2-sub", "pencil-v2-halo", "pencil-v2-fine",
           "pencil-v2-fine-halo", "pencil-v2-mcidd")
#: The engine of the published results and the default of ``ipao generate`` and ``ipao import``.
DEFAULT_ENGINE = "pencil-v2"


@dataclass(frozen=True)
class EngineOptions:
    """What a pencil-beam engine does (see the module docstring)."""

    name: str = "pencil-v1"   # the options below are v1's
    geometric_mcs: bool = False
    voxel_mean: bool = False
    sub_beams: int = 1
    sub_beam_fraction: float = 0.25
    # nuclear halo: sigma_n / R0 (0: none); Bortfeld's nuclear part of the depth dose on a
    # Gaussian wider by sigma_n^2 (results/notes/nuclear-halo-expectation.md)
    nuclear_halo: float = 0.0
    # the multiple-scattering variance times this (1: Highland's); for attribution only
    # (results/notes/nuclear-halo.md), no named engine uses another value
    mcs_scale: float = 1.0
    # fine sub-pencils: spacing (= intrinsic width) in units of sigma_air (0: none);
    # :mod:`ipao.dose.sub_pencils`, results/notes/sub-pencils-expectation.md
    fine_spacing: float = 0.0
    # where the laterally integrated depth dose comes from: Bortfeld's closed form, or a table
    # commissioned in water against MCsquare (:mod:`ipao.dose.commissioned_idd`)
    depth_dose: str = "bortfeld"

    def __post_init__(self) -> None:
        if int(self.sub_beams) != self.sub_beams or not 1 <= self.sub_beams <= 9:
            raise ConfigError(f"engine: sub_beams must be an integer in 1-9, got {self.sub_beams}")
        if not 0.0 <= self.nuclear_halo <= 1.0:
            raise ConfigError("engine: nuclear_halo (sigma_n over the CSDA range) must be in "
                              f"[0, 1], got {self.nuclear_halo}")
        if not 0.0 < self.mcs_scale <= 4.0:
            raise ConfigError(f"engine: mcs_scale must be in (0, 4], got {self.mcs_scale}")
        if not (self.fine_spacing == 0.0 or 0.1 <= self.fine_spacing <= 0.9):
            raise ConfigError("engine: fine_spacing (sub-pencil spacing over sigma_air) must be 0 "
                              f"or in [0.1, 0.9], got {self.fine_spacing}")
        if self.fine_spacing > 0.0 and self.sub_beams > 1:
            raise ConfigError("engine: fine_spacing and sub_beams > 1 are two sub-beam "
                              "quadratures; choose one")
        if self.depth_dose not in ("bortfeld", "mcsquare"):
            raise ConfigError(f"engine: depth_dose must be bortfeld or mcsquare, got "
                              f"{self.depth_dose!r}")
        if self.depth_dose != "bortfeld" and self.nuclear_halo > 0:
            raise ConfigError("engine: the nuclear halo splits Bortfeld's depth dose; a "
                              "commissioned depth dose has no nuclear part to spread")
        if not 0.0 < self.sub_beam_fraction < 1.0:
            raise ConfigError("engine: sub_beam_fraction must be in (0, 1), got "
                              f"{self.sub_beam_fraction}")

    @property
    def is_v1(self) -> bool:
        """True when nothing differs from ``pencil-v1``."""
        return not (self.geometric_mcs or self.voxel_mean or self.sub_beams > 1
                    or self.nuclear_halo > 0 or self.mcs_scale != 1.0 or self.fine_spacing > 0
                    or self.depth_dose != "bortfeld")

    def provenance(self) -> dict:
        """Keys for a spot file's provenance."""
        opts = (f"geometric_mcs={int(self.geometric_mcs)},voxel_mean={int(self.voxel_mean)},"
                f"sub_beams={self.sub_beams},sub_beam_fraction={self.sub_beam_fraction:g}")
        if self.nuclear_halo > 0:   # only then: the files made without a halo keep their record
            opts += f",nuclear_halo={self.nuclear_halo:g}"
        if self.mcs_scale != 1.0:
            opts += f",mcs_scale={self.mcs_scale:g}"
        if self.fine_spacing > 0:
            opts += f",fine_spacing={self.fine_spacing:g}"
        if self.depth_dose != "bortfeld":
            opts += f",depth_dose={self.depth_dose}"
        return {"dose_engine": self.name, "dose_engine_options": opts}

    def with_(self, **changes) -> EngineOptions:
        """A copy with some options changed (named ``<name>+custom`` unless given)."""
        changes.setdefault("name", f"{self.name}+custom")
        return dataclasses.replace(self, **changes)


_PRESETS = {
    "pencil-v1": EngineOptions("pencil-v1"),
    "pencil-v2": EngineOptions("pencil-v2", geometric_mcs=True, voxel_mean=True),
    # sub-beams are offered for measurement, not part of v2: with 3 x 3 Gauss-Hermite
    # sub-pencils nearly as wide as the spot (the widest split a 3 x 3 or 5 x 5 grid represents
    # within 1 % in air) they are not converged and do not conserve a spot's energy in the
    # phantom (up to -7.5 %); results/notes/engine-vs-mc.md
    "pencil-v2-sub": EngineOptions("pencil-v2-sub", geometric_mcs=True, voxel_mean=True,
                                   sub_beams=3),
    # v2 with Bortfeld's nuclear part on a halo sigma_n = 0.10 R0 wider, sigma_n commissioned
    # in water against MCsquare (results/notes/nuclear-halo.md); offered for measurement
    "pencil-v2-halo": EngineOptions("pencil-v2-halo", geometric_mcs=True, voxel_mean=True,
                                    nuclear_halo=0.10),
    # v2 with fine sub-pencils (spacing and width 0.5 sigma_air, 113 per spot); for measurement:
    # 0.5 is not converged (the plan's CTV D50 -1 % at 0.35) and the plan's CTV dose rises
    # against MC (D98 +11 %, D50 +4.9 %; results/notes/sub-pencils.md)
    "pencil-v2-fine": EngineOptions("pencil-v2-fine", geometric_mcs=True, voxel_mean=True,
                                    fine_spacing=0.5),
    "pencil-v2-fine-halo": EngineOptions("pencil-v2-fine-halo", geometric_mcs=True,
                                         voxel_mean=True, fine_spacing=0.5, nuclear_halo=0.10),
    # v2 with the depth dose commissioned in water against MCsquare (data/depth_dose_mcsquare.csv,
    # python -m ipao.commission_depth_dose); offered for measurement
    "pencil-v2-mcidd": EngineOptions("pencil-v2-mcidd", geometric_mcs=True, voxel_mean=True,
                                     depth_dose="mcsquare"),
}


def engine_options(engine: str | EngineOptions | None = None) -> EngineOptions:
    """The options of a named engine (None: the default); an EngineOptions passes through.

    Raises
    ------
    ConfigError
        One line naming the allowed engines, for an unknown name.
    """
    if isinstance(engine, EngineOptions):
        return engine
    name = DEFAULT_ENGINE if engine is None else str(engine)
    if name not in _PRESETS:
        raise ConfigError(f"unknown dose engine '{name}' (allowed: {', '.join(ENGINES)})")
    return _PRESETS[name]


def sub_beam_grid(n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Offsets (in units of the offsets' standard deviation) and weights of an ``n x n``
    Gauss–Hermite product grid of a unit 2-D Gaussian (probabilists' Hermite nodes).

    Returns
    -------
    dy, dz, weight : ndarray, shape (n*n,)
        Weights sum to 1; ``sum w dy^2 = sum w dz^2 = 1`` (n >= 2).
    """
    if n == 1:
        return np.zeros(1), np.zeros(1), np.ones(1)
    x, wt = np.polynomial.hermite_e.hermegauss(int(n))
    wt = wt / wt.sum()
    dy, dz = np.meshgrid(x, x, indexing="ij")
    w2 = np.outer(wt, wt)
    return dy.ravel(), dz.ravel(), w2.ravel()
