"""MCsquare's input and output files, written and read by ipao (formats as MCsquare's own
readers parse them; every length in them is mm, every energy MeV).

* materials: ``Materials/list.dat`` (label, name), ``<name>/Material_Properties.dat`` (its
  nominal density) and ``<name>/G4_Stop_Pow.dat`` (mass stopping power, MeV cm²/g, against
  MeV; the table MCsquare's build reads, ``DB_STOP_POW`` in its ``define.h``);
* the scanner calibration: ``HU_Density_Conversion.txt`` (HU, g/cm³, piecewise linear) and
  ``HU_Material_Conversion.txt`` (the lowest HU of each band and its material label), made by
  :func:`matched_calibration` so that MCsquare's stopping power is ipao's band by band;
* the CT and the dose: MetaImage (``.mhd`` header + ``.raw`` float32, x fastest), stored with x
  reversed (:func:`to_mcsquare`);
* the beam data library ``BDL.txt`` (:func:`beam_data_library`, with ipao's range shifter as
  a water slab, :class:`RangeShifterSlab`), the plan ``PlanPencil.txt`` (:func:`plan_text`;
  a field's range shifter per control point), the run's ``config.txt`` (:func:`config_text`).

The coordinate frame (measured with single spots in a water box): MCsquare's isocentre is mm
from the corner of voxel (0, 0, 0), its gantry angle and BEV spot axes are ipao's (gantry 0 from
+y, spot X along ``u(theta) = (cos, -sin, 0)``, Y along +z); only its storage runs the other way
in x.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..core.errors import IpaoError

#: the stopping-power table MCsquare's build reads
STOP_POW_FILE = "G4_Stop_Pow.dat"
#: the Monte Carlo transport settings written (MCsquare's own defaults)
TRANSPORT = {"E_Cut_Pro": 0.5, "D_Max": 0.2, "Epsilon_Max": 0.25, "Te_Min": 0.05}


class McsquareFileError(IpaoError):
    """An MCsquare file ipao reads is not what MCsquare writes."""


# --------------------------------------------------------------------------- materials
@dataclass(frozen=True)
class Material:
    """One MCsquare material: list.dat label, name, nominal density and its mass stopping
    power table (MeV, MeV cm²/g) from ``G4_Stop_Pow.dat``."""

    label: int
    name: str
    density_g_cm3: float
    energy_mev: np.ndarray = field(repr=False)
    stopping_power: np.ndarray = field(repr=False)

    def mass_stopping_power(self, energy_mev) -> np.ndarray:
        """Mass stopping power, MeV cm²/g, interpolated linearly in the table."""
        return np.interp(np.asarray(energy_mev, float), self.energy_mev, self.stopping_power)


def read_materials(materials_dir: str | Path, names=None) -> dict[str, Material]:
    """MCsquare's materials by name (those of ``names`` only, when given).

    Reads ``list.dat`` (label, name), each material's ``Material_Properties.dat`` (Density)
    and its stopping-power table :data:`STOP_POW_FILE`.
    """
    d = Path(materials_dir)
    try:
        lines = (d / "list.dat").read_text().splitlines()
    except OSError as exc:
        raise McsquareFileError(f"{d}/list.dat: {exc.strerror}") from None
    out = {}
    for line in lines:
        parts = line.split("#", 1)[0].split()
        if len(parts) < 2 or not parts[0].isdigit():
            continue
        label, name = int(parts[0]), parts[1]
        if names is not None and name not in names:
            continue
        props = (d / name / "Material_Properties.dat").read_text()
        m = re.search(r"^\s*Density\s+([0-9.eE+\-]+)", props, re.MULTILINE)
        table = np.loadtxt(d / name / STOP_POW_FILE, ndmin=2)
        out[name] = Material(label=label, name=name, density_g_cm3=float(m.group(1)) if m else 0.0,
                             energy_mev=table[:, 0].copy(), stopping_power=table[:, 1].copy())
    if names is not None and set(names) - set(out):
        raise IpaoError(f"{d}/list.dat: no material {sorted(set(names) - set(out))}")
    return out


# --------------------------------------------------------------------------- scanner calibration
#: ipao's material bands of the comparison: (MCsquare material, lowest HU of the band)
DEFAULT_BANDS = (("Air", -np.inf), ("Lung", -950.0), ("Muscle_Skeletal", -200.0),
                 ("Bone_Cortical", 300.0))
#: energy at which each band's stopping-power ratio is matched, MeV
MATCH_ENERGY_MEV = 80.0
#: the HU range the scanner tables cover; the CT is clipped to it
HU_RANGE = (-1024.0, 3000.0)
#: smallest density written (MCsquare divides energy by density)
MIN_DENSITY = 1e-6
_EDGE_HU = 1e-3  # a band's jump in density is written as two points this far apart


@dataclass(frozen=True)
class ScannerCalibration:
    """MCsquare's two CT tables: HU -> density (piecewise linear) and HU -> material (the
    material of the band whose lowest HU is the largest not above the voxel's)."""

    hu: np.ndarray
    density_g_cm3: np.ndarray
    band_hu: tuple[float, ...]          # lowest HU of each band (first: the table's start)
    band_label: tuple[int, ...]
    band_name: tuple[str, ...]
    match_energy_mev: float = MATCH_ENERGY_MEV

    def density(self, hu) -> np.ndarray:
        return np.interp(np.asarray(hu, float), self.hu, self.density_g_cm3)

    def band_of(self, hu) -> np.ndarray:
        """Index of each HU's band."""
        edges = np.asarray(self.band_hu[1:], float)
        return np.searchsorted(edges, np.asarray(hu, float), side="right")

    def files(self) -> dict[str, str]:
        """The two files' text (``HU_Density_Conversion.txt``, ``HU_Material_Conversion.txt``)."""
        dens = ["# HU\tdensity g/cm3 (ipao: stopping power matched per band)"]
        dens += [f"{h:.4f}\t{r:.8f}" for h, r in zip(self.hu, self.density_g_cm3, strict=True)]
        mat = ["# HU\tmaterial label"]
        mat += [f"{h:.4f}\t{lab}\t# {n}" for h, lab, n in
                zip(self.band_hu, self.band_label, self.band_name, strict=True)]
        return {"HU_Density_Conversion.txt": "\n".join(dens) + "\n",
                "HU_Material_Conversion.txt": "\n".join(mat) + "\n"}


def stopping_power_ratio(material: Material, water: Material, energy_mev) -> np.ndarray:
    """MCsquare's mass stopping-power ratio of a material to water."""
    return material.mass_stopping_power(energy_mev) / water.mass_stopping_power(energy_mev)


def matched_calibration(rsp_of_hu, materials: dict[str, Material], bands=DEFAULT_BANDS,
                        match_energy_mev: float = MATCH_ENERGY_MEV, hu_points=(),
                        hu_range=HU_RANGE) -> ScannerCalibration:
    """The scanner tables whose stopping power equals ipao's, band by band.

    In a voxel of HU h in the band of material m, MCsquare's stopping power relative to water
    is ``rho(h) * S_m(E) / S_w(E)`` (``S`` mass stopping powers); with
    ``rho(h) = RSP_ipao(h) / (S_m / S_w)(match_energy_mev)`` it is ipao's RSP at that energy,
    and off it by the energy dependence of ``S_m / S_w`` only (:func:`stopping_power_residuals`).

    Parameters
    ----------
    rsp_of_hu : callable
        ipao's relative stopping power of a CT number (``HuCalibration.rsp``).
    materials : dict
        MCsquare's materials (:func:`read_materials`), with ``Water`` and each band's.
    bands : sequence of (material name, lowest HU)
        The bands, HU increasing; the first band starts at ``hu_range[0]``.
    hu_points : sequence of float
        HU where ``rsp_of_hu`` bends (the calibration's points), so the piecewise-linear
        density table follows it exactly.
    """
    water = materials["Water"]
    lo, hi = hu_range
    edges = [max(float(b), lo) for _, b in bands]
    if np.any(np.diff(edges) <= 0) or edges[-1] >= hi:
        raise IpaoError(f"scanner bands {bands}: their lowest HU must increase within {hu_range}")
    hu_all: list[float] = []
    dens_all: list[float] = []
    for i, (name, _) in enumerate(bands):
        a = edges[i]
        b = edges[i + 1] - _EDGE_HU if i + 1 < len(bands) else hi
        pts = sorted({a, b, *(float(h) for h in hu_points if a < h < b)})
        spr = float(stopping_power_ratio(materials[name], water, match_energy_mev))
        rsp = np.asarray(rsp_of_hu(np.asarray(pts)), float)
        hu_all += pts
        dens_all += list(np.maximum(rsp / spr, MIN_DENSITY))
    return ScannerCalibration(
        hu=np.asarray(hu_all), density_g_cm3=np.asarray(dens_all), band_hu=tuple(edges),
        band_label=tuple(materials[n].label for n, _ in bands),
        band_name=tuple(n for n, _ in bands), match_energy_mev=float(match_energy_mev))


def water_calibration(materials: dict[str, Material], hu_range=HU_RANGE) -> ScannerCalibration:
    """All HU -> MCsquare's Water at 1 g/cm³ (the water box of the comparison)."""
    w = materials["Water"]
    return ScannerCalibration(hu=np.asarray(hu_range, float), density_g_cm3=np.ones(2),
                              band_hu=(float(hu_range[0]),), band_label=(w.label,),
                              band_name=(w.name,))


def mcsquare_rsp(cal: ScannerCalibration, materials: dict[str, Material], hu,
                 energy_mev) -> np.ndarray:
    """The stopping power relative to water MCsquare gives CT numbers ``hu`` at an energy:
    density times its band material's mass stopping-power ratio to water."""
    hu = np.asarray(hu, float)
    water = materials["Water"]
    band = cal.band_of(hu)
    spr = np.array([stopping_power_ratio(materials[n], water, energy_mev) for n in cal.band_name])
    return cal.density(hu) * spr[band]


def stopping_power_residuals(cal: ScannerCalibration, materials: dict[str, Material], rsp_of_hu,
                             hu_by_band: dict[str, float], energies_mev=(10, 40, 80, 100, 150)
                             ) -> list[dict]:
    """MCsquare's stopping power over ipao's, minus 1, at one HU per band and each energy.

    Returns rows ``{material, hu, energy_mev, ipao_rsp, mcsquare_rsp, residual,
    density_ratio}``; ``density_ratio`` is the density MCsquare is given over the material's
    nominal density scaled as ipao's RSP (what the match costs in density, hence in nuclear
    interactions and scattering, which scale with density)."""
    rows = []
    for name, hu in hu_by_band.items():
        target = float(np.asarray(rsp_of_hu(np.asarray([hu])), float)[0])
        for e in energies_mev:
            mc = float(mcsquare_rsp(cal, materials, [hu], e)[0])
            rows.append({"material": name, "hu": float(hu), "energy_mev": float(e),
                         "ipao_rsp": target, "mcsquare_rsp": mc, "residual": mc / target - 1.0})
    return rows


# --------------------------------------------------------------------------- CT as MetaImage
def to_mcsquare(array: np.ndarray) -> np.ndarray:
    """An ipao grid array (nx, ny, nz) in MCsquare's storage order: x reversed.

    MCsquare places stored column ``i`` at ``x = (nx - i - 1/2) h`` from the grid's corner and
    row ``j`` at ``y = (j + 1/2) h`` (measured: a gantry-270 spot enters at the last column,
    a gantry-180 spot's lateral offset lands mirrored in x otherwise), while its isocentre and
    beam directions are ipao's (x right -> left, y posterior -> anterior, gantry 0 from +y).
    So ipao's arrays are stored with x reversed and its coordinates passed unchanged."""
    return np.ascontiguousarray(np.asarray(array)[::-1, :, :])


def from_mcsquare(array: np.ndarray) -> np.ndarray:
    """The inverse of :func:`to_mcsquare` (an MCsquare output back on ipao's grid)."""
    return np.ascontiguousarray(np.asarray(array)[::-1, :, :])


def write_mhd(path: str | Path, array: np.ndarray, voxel_size_cm: float) -> Path:
    """``array`` (nx, ny, nz) as a float32 MetaImage (``.mhd`` + ``.raw``, x fastest),
    spacing in mm, offset 0 (MCsquare's frame starts at the grid's corner). The array is
    written as it is: give it in MCsquare's order (:func:`to_mcsquare`)."""
    path = Path(path)
    a = np.asarray(array, np.float32)
    if a.ndim != 3:
        raise ValueError("write_mhd needs a 3-D array")
    raw = path.with_suffix(".raw")
    s = 10.0 * float(voxel_size_cm)
    path.write_text(
        "ObjectType = Image\nNDims = 3\n"
        f"DimSize = {a.shape[0]} {a.shape[1]} {a.shape[2]}\n"
        f"ElementSpacing = {s:.6f} {s:.6f} {s:.6f}\nOffset = 0 0 0\n"
        "ElementType = MET_FLOAT\nElementByteOrderMSB = False\n"
        f"ElementDataFile = {raw.name}\n")
    np.ascontiguousarray(a.transpose(2, 1, 0)).astype("<f4").tofile(raw)
    return path


def read_mhd(path: str | Path) -> np.ndarray:
    """A MetaImage written by MCsquare (or :func:`write_mhd`) as an (nx, ny, nz) array."""
    path = Path(path)
    header = {}
    for line in path.read_text().splitlines():
        if "=" in line:
            k, v = line.split("=", 1)
            header[k.strip()] = v.strip()
    try:
        shape = tuple(int(v) for v in header["DimSize"].split())
        dtype = {"MET_FLOAT": "f4", "MET_DOUBLE": "f8"}[header["ElementType"]]
        order = ">" if header.get("ElementByteOrderMSB", "False").lower() == "true" else "<"
        raw = path.parent / header["ElementDataFile"]
    except (KeyError, ValueError):
        raise McsquareFileError(f"{path}: not a MetaImage MCsquare writes") from None
    data = np.fromfile(raw, dtype=order + dtype)
    if data.size != int(np.prod(shape)):
        raise McsquareFileError(f"{raw}: {data.size} values for a {shape} grid")
    return data.reshape(shape[::-1]).transpose(2, 1, 0).astype(np.float32)


# --------------------------------------------------------------------------- range shifter
#: the ID of ipao's range shifter in the beam data library and the plan
RANGE_SHIFTER_ID = "ipao_water_slab"


@dataclass(frozen=True)
class RangeShifterSlab:
    """ipao's range shifter as MCsquare's beam data library describes one: a ``binary`` slab
    (in or out per control point) of MCsquare material ``material_label`` at ``density_g_cm3``.

    MCsquare makes the slab ``WET / SPR`` thick, ``SPR`` the material's stopping power relative
    to water at 100 MeV times its density, places its downstream face at the plan's
    ``IsocenterToRangeShifterDistance`` and transports the primaries through it (energy loss
    and straggling, multiple scattering, nuclear interactions), then through air to the CT.
    ipao models its shifter as water (:mod:`ipao.dose.range_shifter`), so the slab is MCsquare's
    Water at 1 g/cm³: thickness = WET exactly. ``wet_mm`` is the library's nominal thickness
    (MCsquare reads it; each control point of :func:`plan_text` gives its own)."""

    material_label: int
    wet_mm: float
    density_g_cm3: float = 1.0
    rs_id: str = RANGE_SHIFTER_ID

    def bdl_lines(self) -> list[str]:
        return ["Range Shifter parameters", f"RS_ID = {self.rs_id}", "RS_type = binary",
                f"RS_material = {int(self.material_label)}",
                f"RS_density = {float(self.density_g_cm3):.6f}",
                f"RS_WET = {float(self.wet_mm):.6f}", ""]


# --------------------------------------------------------------------------- beam data library
#: virtual source (SMX, SMY) distance to the isocentre, mm: far away, a parallel beam as ipao's
VIRTUAL_SOURCE_MM = 1e5
#: beam divergence, rad: essentially zero (sigma constant in air, as ipao's), not exactly zero
#: (MCsquare's phase-space diagonalisation divides by the difference of the two eigenvalues)
DIVERGENCE_RAD = 1e-6
_BDL_HEADER = "--UPenn beam model (double gaussian)--"
_BDL_COLUMNS = ("NominalEnergy", "MeanEnergy", "EnergySpread", "ProtonsMU", "Weight1",
                "SpotSize1x", "Divergence1x", "Correlation1x", "SpotSize1y", "Divergence1y",
                "Correlation1y", "Weight2", "SpotSize2x", "Divergence2x", "Correlation2x",
                "SpotSize2y", "Divergence2y", "Correlation2y")


def beam_data_library(beam_model, nozzle_to_isocentre_mm: float,
                      virtual_source_mm: float = VIRTUAL_SOURCE_MM,
                      divergence_rad: float = DIVERGENCE_RAD,
                      range_shifter: RangeShifterSlab | None = None) -> str:
    """ipao's beam model as an MCsquare beam data library (single Gaussian, parallel beam).

    Per tabulated energy: mean energy = nominal (ipao's spot energy is the energy entering the
    grid), energy spread in percent of E (MCsquare samples ``N(E, spread * E / 100)``), ipao's
    protons per MU, one Gaussian of weight 1 with sigma = ipao's spot size in air (mm) in both
    axes, ``divergence_rad`` and no correlation; the second Gaussian has weight 0. The
    primaries start ``nozzle_to_isocentre_mm`` upstream of the isocentre (outside the CT:
    MCsquare moves them to the CT through air, losing energy, without scattering).

    ``range_shifter``: the slab the plan's fields may put in the beam
    (:class:`RangeShifterSlab`, a ``Range Shifter parameters`` block: its ID, ``binary``, its
    material label and density; the thickness and position are the plan's, per control point,
    :func:`plan_text`). None writes no block (the library of an open beam, unchanged)."""
    e = np.asarray(beam_model.energy_mev, float)
    spread = 100.0 * np.asarray(beam_model.sigma_e_mev, float) / e
    sig = 10.0 * np.asarray(beam_model.sigma_air_cm, float)
    nmu = np.asarray(beam_model.protons_per_mu, float)
    lines = [_BDL_HEADER, f"# ipao beam model '{beam_model.name}' ({beam_model.source})", "",
             "Nozzle exit to Isocenter distance", f"{nozzle_to_isocentre_mm:.4f}", "",
             "SMX to Isocenter distance", f"{virtual_source_mm:.4f}", "",
             "SMY to Isocenter distance", f"{virtual_source_mm:.4f}", ""]
    if range_shifter is not None:
        lines += range_shifter.bdl_lines()
    lines += ["Beam parameters", f"{len(e)} energies", "", " \t ".join(_BDL_COLUMNS)]
    d = float(divergence_rad)
    for i in range(len(e)):
        row = [e[i], e[i], spread[i], nmu[i], 1.0, sig[i], d, 0.0, sig[i], d, 0.0,
               0.0, sig[i], d, 0.0, sig[i], d, 0.0]
        lines.append(" \t ".join(f"{v:.9g}" for v in row))
    return "\n".join(lines) + "\n"


def read_beam_data_library(text: str) -> dict[str, np.ndarray | float]:
    """The numbers of a beam data library (the inverse of :func:`beam_data_library`):
    ``nozzle_mm``, ``smx_mm``, ``smy_mm``, one array per column of :data:`_BDL_COLUMNS` and,
    when it has any, ``range_shifters`` (each block's ``key = value`` pairs, as text)."""
    lines = text.splitlines()
    if not lines or lines[0] != _BDL_HEADER:
        raise IpaoError("not an MCsquare UPenn beam data library")
    out: dict[str, np.ndarray | float] = {}
    keys = {"Nozzle exit to Isocenter distance": "nozzle_mm", "SMX to Isocenter distance": "smx_mm",
            "SMY to Isocenter distance": "smy_mm"}
    for i, line in enumerate(lines):
        if line in keys:
            out[keys[line]] = float(lines[i + 1].split()[0])
        if line == "Range Shifter parameters":
            rs: dict[str, str] = {}
            for entry in lines[i + 1:]:
                kv = entry.split("#", 1)[0]
                if "=" not in kv:
                    break
                k, v = (t.strip() for t in kv.split("=", 1))
                rs[k] = v
            out.setdefault("range_shifters", []).append(rs)
        if line.startswith("NominalEnergy"):
            rows = np.array([[float(v) for v in r.split()] for r in lines[i + 1:] if r.strip()])
            for j, c in enumerate(_BDL_COLUMNS):
                out[c] = rows[:, j]
    return out


# --------------------------------------------------------------------------- geometry, plan, config
def isocentre_mm(grid, isocentre_cm) -> np.ndarray:
    """The isocentre in MCsquare's frame: mm from the corner of voxel (0, 0, 0)."""
    o = np.asarray(grid.origin_cm, float)
    return 10.0 * (np.asarray(isocentre_cm, float) - o + 0.5 * float(grid.voxel_size_cm))


def nozzle_distance_mm(grid, isocentre_cm, gantry_deg: float, margin_mm: float = 1.0) -> float:
    """Isocentre-to-start distance along the beam that puts every primary outside the CT:
    the CT's farthest corner upstream, plus a margin, mm."""
    from ..model.geometry import beam_direction

    h = float(grid.voxel_size_cm)
    lo = np.asarray(grid.origin_cm, float) - 0.5 * h
    hi = lo + h * np.asarray(grid.shape, float)
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])
                        for z in (lo[2], hi[2])])
    up = -beam_direction(gantry_deg)
    reach = float(np.max((corners - np.asarray(isocentre_cm, float)) @ up))
    return 10.0 * max(reach, 0.0) + margin_mm


@dataclass(frozen=True)
class McField:
    """One field of an MCsquare plan: gantry angle (ipao's convention, which is MCsquare's),
    the isocentre (patient cm), its spots (energy MeV, BEV y and z cm, MU) and its range
    shifter (water-equivalent thickness, cm, 0: none; its downstream face's distance from the
    isocentre, cm; :mod:`ipao.dose.range_shifter`)."""

    gantry_deg: float
    isocentre_cm: tuple[float, float, float]
    energy_mev: np.ndarray
    y_cm: np.ndarray
    z_cm: np.ndarray
    mu: np.ndarray
    range_shifter_wet_cm: float = 0.0
    range_shifter_distance_cm: float = 30.0

    @property
    def has_range_shifter(self) -> bool:
        return float(self.range_shifter_wet_cm) > 0.0

    def upstream_reach_mm(self) -> float:
        """How far upstream of the isocentre the beam must start for the slab: its upstream
        face (distance + WET of water), mm; 0 without one."""
        if not self.has_range_shifter:
            return 0.0
        return 10.0 * (float(self.range_shifter_distance_cm) + float(self.range_shifter_wet_cm))


def plan_text(fields: list[McField], grid, name: str = "ipao") -> str:
    """An MCsquare ``PlanPencil`` plan: one control point per energy (in the spots' order of
    first appearance), spot X = ipao's BEV y and Y = ipao's z, in mm, weights in MU.

    MCsquare turns BEV (X, Y) into the CT frame as ipao does (X along ``u(theta) = (cos,
    -sin, 0)``, Y along +z), so the spot coordinates pass unchanged. A field with a range
    shifter names :data:`RANGE_SHIFTER_ID` (``binary``) and every control point puts it in
    (``IN``) with its distance from the isocentre and its WET, mm (the library needs the
    block of :class:`RangeShifterSlab`)."""
    total = float(sum(np.sum(f.mu) for f in fields))
    out = ["#TREATMENT-PLAN-DESCRIPTION", "#PlanName", name, "#NumberOfFractions", "1",
           "##FractionID", "1", "##NumberOfFields", str(len(fields))]
    for i in range(len(fields)):
        out += ["###FieldsID", str(i + 1)]
    out += ["#TotalMetersetWeightOfAllFields", f"{total:.9g}"]
    cumulative_field = 0.0
    for i, f in enumerate(fields):
        energies, first = np.unique(np.asarray(f.energy_mev, float), return_index=True)
        energies = energies[np.argsort(first)]
        cumulative_field += float(np.sum(f.mu))
        iso = isocentre_mm(grid, f.isocentre_cm)
        out += ["", "#FIELD-DESCRIPTION", "###FieldID", str(i + 1),
                "###FinalCumulativeMeterSetWeight", f"{cumulative_field:.9g}",
                "###GantryAngle", f"{float(f.gantry_deg):.6f}", "###PatientSupportAngle", "0.0",
                "###IsocenterPosition", f"{iso[0]:.6f}\t{iso[1]:.6f}\t{iso[2]:.6f}"]
        rs = f.has_range_shifter
        if rs:
            out += ["###RangeShifterID", RANGE_SHIFTER_ID, "###RangeShifterType", "binary"]
        out += ["###NumberOfControlPoints", str(len(energies)), "", "#SPOTS-DESCRIPTION"]
        cumulative = 0.0
        for j, e in enumerate(energies):
            sel = np.flatnonzero(np.asarray(f.energy_mev, float) == e)
            cumulative += float(np.sum(f.mu[sel]))
            out += ["####ControlPointIndex", str(j + 1), "####SpotTunnedID", "1",
                    "####CumulativeMetersetWeight", f"{cumulative:.9g}",
                    "####Energy (MeV)", f"{e:.6f}"]
            if rs:
                out += ["####RangeShifterSetting", "IN", "####IsocenterToRangeShifterDistance",
                        f"{10 * float(f.range_shifter_distance_cm):.6f}",
                        "####RangeShifterWaterEquivalentThickness",
                        f"{10 * float(f.range_shifter_wet_cm):.6f}"]
            out += ["####NbOfScannedSpots", str(len(sel)), "####X Y Weight"]
            out += [f"{10 * f.y_cm[k]:.6f} {10 * f.z_cm[k]:.6f} {f.mu[k]:.9g}" for k in sel]
    return "\n".join(out) + "\n"


def config_text(primaries: int, seed: int, threads: int, beamlets: bool = False,
                uncertainty: bool = True) -> str:
    """MCsquare's ``config.txt``: the inputs by their file names in the run directory, dose to
    water (energy-dependent stopping-power ratio, ``OnlineSPR``), nuclear interactions on,
    MCsquare's default transport cuts (:data:`TRANSPORT`), the dose as MetaImage."""
    items = {"Num_Threads": int(threads), "RNG_Seed": int(seed), "Num_Primaries": int(primaries),
             **TRANSPORT,
             "CT_File": "CT.mhd", "HU_Density_Conversion_File": "HU_Density_Conversion.txt",
             "HU_Material_Conversion_File": "HU_Material_Conversion.txt",
             "BDL_Machine_Parameter_File": "BDL.txt", "BDL_Plan_File": "PlanPencil.txt",
             "Simulate_Nuclear_Interactions": True, "Simulate_Secondary_Protons": True,
             "Simulate_Secondary_Deuterons": True, "Simulate_Secondary_Alphas": True,
             "Beamlet_Mode": beamlets, "Beamlet_Parallelization": False,
             "Compute_stat_uncertainty": uncertainty and not beamlets, "Stat_uncertainty": 0.0,
             "Output_Directory": "Outputs", "Dose_MHD_Output": True, "Energy_MHD_Output": False,
             "Dose_Sparse_Output": False, "Dose_to_Water_conversion": "OnlineSPR",
             "Dose_Segmentation": False}
    fmt = {True: "True", False: "False"}
    return "".join(f"{k}\t{fmt.get(v, v) if isinstance(v, bool) else v}\n"
                   for k, v in items.items())


def read_plan_range_shifters(text: str) -> list[dict]:
    """The range shifter of each field of a ``PlanPencil`` text (what :func:`plan_text`
    wrote, read back as MCsquare's reader does): per field ``{"id", "type", "layers"}``, each
    layer ``(setting, isocentre-to-shifter distance mm, WET mm)``; ``id`` None and no layers
    for a field without one."""
    lines = [ln.strip() for ln in text.splitlines()]
    fields: list[dict] = []
    for i, line in enumerate(lines):
        nxt = lines[i + 1] if i + 1 < len(lines) else ""
        if line == "#FIELD-DESCRIPTION":
            fields.append({"id": None, "type": None, "layers": []})
        elif not fields:
            continue
        elif line == "###RangeShifterID":
            fields[-1]["id"] = nxt
        elif line == "###RangeShifterType":
            fields[-1]["type"] = nxt
        elif line == "####RangeShifterSetting":
            fields[-1]["layers"].append([nxt, float("nan"), float("nan")])
        elif line == "####IsocenterToRangeShifterDistance":
            fields[-1]["layers"][-1][1] = float(nxt)
        elif line == "####RangeShifterWaterEquivalentThickness":
            fields[-1]["layers"][-1][2] = float(nxt)
    for f in fields:
        f["layers"] = [tuple(v) for v in f["layers"]]
    return fields


def range_shifters_of(provenance: dict, n_fields: int, where: str = "spot file"
                      ) -> list[tuple[float, float]]:
    """Each field's range shifter ``(WET cm, distance cm)`` as a spot file records it
    (provenance ``range_shifter_wet_cm``, one value per field, and
    ``range_shifter_distance_cm``; absent or all 0: none, ``(0.0, 30.0)``). One-line
    :class:`IpaoError` when the record is not one number in [0, 30] cm per field."""
    raw = provenance.get("range_shifter_wet_cm")
    dist_raw = provenance.get("range_shifter_distance_cm", 30.0)
    try:
        dist = float(dist_raw)
        wets = [float(v) for v in str(raw).split(",") if v.strip()] if raw not in (None, "") \
            else [0.0] * n_fields
    except ValueError:
        raise IpaoError(f"{where}: range_shifter_wet_cm {raw!r} / range_shifter_distance_cm "
                        f"{dist_raw!r} in its provenance are not numbers") from None
    if len(wets) != n_fields or not all(0.0 <= w <= 30.0 for w in wets) \
            or not 0.0 <= dist <= 300.0:
        raise IpaoError(f"{where}: range_shifter_wet_cm {raw!r} in its provenance is not one "
                        f"thickness in [0, 30] cm per field ({n_fields} fields) with a distance "
                        "in [0, 300] cm")
    return [(w, dist) for w in wets]
