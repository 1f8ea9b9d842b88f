"""A patient's 4D anatomy from a DICOM 4DCT: the stand-in for a phantom in the dose stage.

:func:`build_imported_patient` turns a checked :class:`ipao.dicom.read.FourDct` into an
:class:`ImportedPatient`, which offers what the plan geometry and the dose engine ask of a
:class:`ipao.model.phantom.Phantom`: the grid, each phase's density (HU through the
calibration), the reference phase's ROI masks, the ITV, the CTV centroid and the pull map of
every phase (from the deformable registration, :mod:`ipao.dicom.registration`).

* Grid: the CT's, when its voxels are cubes of ``voxel_size_cm`` (or any cubes, when it is 0);
  else the CT is resampled (trilinear) onto cubes of ``voxel_size_cm`` covering the same
  extent, from the first voxel centre.
* ROIs: the structure set's contours (drawn on the reference phase) are filled at the voxel
  centres of every axial slice by the even-odd rule; a slice takes the contours of the CT
  slice nearest to it. Clinic ROI names are mapped to ipao's by the ``[roi_names]`` synonyms
  (compared without case, spaces, ``_`` and ``-``). Needed: CTV, heart, esophagus, and the lung
  that holds the tumour (``right lung`` or ``left lung``; :func:`tumour_lung`: the lung with
  the most voxels within :data:`LUNG_TOUCH_VOXELS` voxels of the CTV, so a lung drawn with the
  CTV cut out, the CTV in a hole of it or against its edge, serves as well as one that
  contains it);
  optional: ``body`` (else CT > ``body_threshold_hu``, its largest connected part, holes
  filled) and ``ITV`` (else the union over the phases of the CTV mapped by the registration).
  Derived as for the phantoms: ``CTV+1cm`` (1 cm expansion of the CTV, in the body) and
  ``healthy lung`` (the tumour's lung minus the CTV).

Two steps, so that everything that needs no registration is checked before it starts (a
registration of a clinical 4DCT takes minutes): :func:`prepare_imported_patient` (ROIs, body,
tumour lung, densities) and :func:`register_imported_patient` (the pull maps, the ITV when the
structure set has none).
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage

from ..core.config import check
from ..core.errors import IpaoError
from ..model.geometry import Grid
from ..model.phantom import expand_mask
from .contours import fill_contours
from .hu_calibration import HuCalibration
from .read import FourDct, RoiContours, check_roi, drop_degenerate_contours
from .registration import RegistrationConfig, RegistrationQuality, register_phases, sample_field

#: ROIs mapped from the structure set; the first four must be there (one lung at least).
MAPPED_ROIS = ("CTV", "heart", "esophagus", "right lung", "left lung", "body", "ITV")
#: A lung 'touches' the CTV when it has voxels within this many voxels of it (26-connected
#: dilation): contours drawn around a CTV cut out of the lung leave up to a voxel or two between.
LUNG_TOUCH_VOXELS = 2


@dataclass(frozen=True)
class GridConfig:
    """The ``[grid]`` table of the import TOML."""

    voxel_size_cm: float = field(default=0.0, metadata=check(0.0, 2.0))
    reference_phase: int = field(default=0, metadata=check(0, 9))
    body_threshold_hu: float = field(default=-400.0, metadata=check(-1000.0, 0.0))


def _norm(name: str) -> str:
    return re.sub(r"[\s_\-]+", "", str(name).lower())


def map_rois(found: dict[str, RoiContours], synonyms: dict[str, list[str]], where: str
             ) -> dict[str, RoiContours]:
    """ipao ROI -> the structure set's ROI, by the synonyms table; one-line error for a missing
    needed ROI (listing the names found) or for two names matching one ROI."""
    by_norm: dict[str, list[str]] = {}
    for name in found:
        by_norm.setdefault(_norm(name), []).append(name)
    out = {}
    for roi in MAPPED_ROIS:
        names = [roi, *synonyms.get(roi, [])]
        hits = sorted({n for s in names for n in by_norm.get(_norm(s), [])})
        if len(hits) > 1:
            raise IpaoError(f"{where}: ROIs {', '.join(repr(h) for h in hits)} all match ipao's "
                            f"'{roi}'; keep one, or narrow [roi_names].{roi}")
        if hits:
            out[roi] = found[hits[0]]
    missing = [r for r in ("CTV", "heart", "esophagus") if r not in out]
    if "right lung" not in out and "left lung" not in out:
        missing.append("right lung or left lung")
    if missing:
        raise IpaoError(f"{where}: no ROI for {', '.join(missing)} (found: "
                        f"{', '.join(repr(n) for n in found)}); add the clinic's names to "
                        "[roi_names] of the import TOML")
    return out


def rasterize_roi(roi: RoiContours, grid: Grid, slice_z_cm: np.ndarray, where: str) -> np.ndarray:
    """Boolean mask (nx, ny, nz) of ``roi`` on ``grid``: each grid slice filled with the
    contours of the nearest CT slice (``slice_z_cm``, the CT's slice positions)."""
    check_roi(roi, where)
    step = float(np.median(np.diff(slice_z_cm)))
    by_slice: dict[int, list[np.ndarray]] = {}
    lines: dict[int, list[np.ndarray]] = {}
    for group, items in ((by_slice, roi.contours), (lines, roi.lines)):
        for z_mm, xy in items:
            k = int(np.argmin(np.abs(slice_z_cm - z_mm / 10.0)))
            if abs(slice_z_cm[k] - z_mm / 10.0) > 0.25 * step:
                raise IpaoError(f"{where}: ROI '{roi.name}': contour at z = {z_mm:g} mm lies on "
                                "no CT slice")
            group.setdefault(k, []).append(xy)
    nx, ny, nz = grid.shape
    o = np.asarray(grid.origin_cm)
    h = grid.voxel_size_cm
    mask = np.zeros(grid.shape, bool)
    gz = grid.axis_cm(2)
    for kk in range(nz):
        k = int(np.argmin(np.abs(slice_z_cm - gz[kk])))
        if abs(slice_z_cm[k] - gz[kk]) > 0.5 * step + 1e-6 or (k not in by_slice
                                                                and k not in lines):
            continue
        polys = [(xy - o[:2]) / h for xy in by_slice.get(k, [])]
        mask[:, :, kk] = fill_contours(polys, (nx, ny),
                                       lines=[(xy - o[:2]) / h for xy in lines.get(k, [])])
    if not mask.any():
        raise IpaoError(f"{where}: ROI '{roi.name}' covers no voxel of the grid")
    return mask


def _resample(volume: np.ndarray, src_origin, src_spacing, grid: Grid) -> np.ndarray:
    """Trilinear resampling of ``volume`` onto ``grid`` (edge values outside)."""
    coords = [(grid.axis_cm(d) - src_origin[d]) / src_spacing[d] for d in range(3)]
    mesh = np.meshgrid(*coords, indexing="ij")
    return ndimage.map_coordinates(volume, mesh, order=1, mode="nearest").astype(np.float32)


def body_from_ct(hu: np.ndarray, threshold_hu: float) -> np.ndarray:
    """The body outline from CT: above ``threshold_hu``, largest connected part, holes filled
    slice by slice (the lungs are inside it)."""
    m = hu > threshold_hu
    lab, n = ndimage.label(m)
    if n == 0:
        return m
    sizes = ndimage.sum_labels(m, lab, index=np.arange(1, n + 1))
    m = lab == (1 + int(np.argmax(sizes)))
    for k in range(m.shape[2]):
        m[:, :, k] = ndimage.binary_fill_holes(m[:, :, k])
    return m


@dataclass
class ImportedPatient:
    """A patient's 4D anatomy from DICOM, shaped like a phantom for the dose stage."""

    name: str
    grid: Grid
    reference_phase: int
    densities: list[np.ndarray]            # float32 (nx, ny, nz) per phase, g/cm^3
    rsps: list[np.ndarray]                 # float32 per phase, from the calibration
    masks: dict[str, np.ndarray]           # reference phase, ipao names (ITV included)
    forward_cm: list[np.ndarray]           # pull-map displacement per phase (nx, ny, nz, 3)
    quality: list[RegistrationQuality]
    tumour_lung: str
    itv_source: str
    calibration: dict = field(default_factory=dict)
    provenance: dict = field(default_factory=dict)
    hu: list[np.ndarray] | None = field(default=None, repr=False)  # until registered

    def density(self, s: int) -> np.ndarray:
        return self.densities[s]

    def roi_masks(self, s: int | None = None, include_itv: bool = True) -> dict[str, np.ndarray]:
        if s is not None and s != self.reference_phase:
            raise ValueError("an imported patient has ROI masks on the reference phase only")
        out = dict(self.masks)
        if not include_itv:
            out.pop("ITV", None)
        return out

    def itv_mask(self) -> np.ndarray:
        return self.masks["ITV"]

    def ctv_centroid_cm(self, s: int | None = None) -> np.ndarray:
        return self.grid.centres(np.flatnonzero(self.masks["CTV"].ravel())).mean(axis=0)

    def pull_points(self, s: int, ref_points_cm: np.ndarray) -> np.ndarray:
        p = np.asarray(ref_points_cm, float).reshape(-1, 3)
        if s == self.reference_phase:
            return p.copy()
        return p + sample_field(self.forward_cm[s], self.grid.to_index_coords(p))

    def ctv_volume_cm3(self) -> float:
        return float(self.masks["CTV"].sum()) * self.grid.voxel_volume_cm3

    def motion_measure_cm(self) -> float:
        """Mean length of the displacement between end-exhale (phase 5) and end-inhale
        (phase 0) of the ITV's tissue (as the phantoms' motion measure)."""
        p = self.grid.centres(np.flatnonzero(self.masks["ITV"].ravel()))
        return float(np.linalg.norm(self.pull_points(0, p) - self.pull_points(5, p), axis=1).mean())


def _target_grid(ct: FourDct, voxel_size_cm: float) -> tuple[Grid, bool]:
    sp = ct.spacing_cm
    cubic = float(np.ptp(sp)) < 1e-6
    if cubic and (voxel_size_cm == 0 or abs(sp[0] - voxel_size_cm) < 1e-6):
        return Grid(shape=ct.shape, voxel_size_cm=float(sp[0]),
                    origin_cm=tuple(float(v) for v in ct.origin_cm)), False
    if voxel_size_cm == 0:
        raise IpaoError(f"{ct.directory}: the CT's voxels are {'x'.join(f'{10 * v:g}' for v in sp)} "
                        "mm, not cubes; set [grid] voxel_size_cm in the import TOML to resample")
    extent = (np.asarray(ct.shape) - 1) * sp
    shape = tuple(int(np.floor(e / voxel_size_cm + 1e-9)) + 1 for e in extent)
    return Grid(shape=shape, voxel_size_cm=float(voxel_size_cm),
                origin_cm=tuple(float(v) for v in ct.origin_cm)), True


def tumour_lung(masks: dict[str, np.ndarray], ctv: np.ndarray, names: dict[str, str],
                voxel_size_cm: float, where: str) -> str:
    """The lung that holds the tumour: of ``right lung`` and ``left lung`` in ``masks``, the one
    with the most voxels inside the CTV grown by :data:`LUNG_TOUCH_VOXELS` voxels (the CTV
    inside the lung, in a hole of it or bordering it). One-line error when no lung comes that
    close, with each lung's distance to the CTV (mm) and overlap. ``names``: ipao ROI -> the
    structure set's name, for the message."""
    near = ndimage.binary_dilation(ctv, structure=np.ones((3, 3, 3), bool),
                                   iterations=LUNG_TOUCH_VOXELS)
    lungs = [lung for lung in ("right lung", "left lung") if lung in masks]
    count = {lung: int((masks[lung] & near).sum()) for lung in lungs}
    best = max(lungs, key=lambda lung: count[lung])
    if count[best] > 0:
        return best
    found = []
    for lung in lungs:
        gap = ndimage.distance_transform_edt(~masks[lung], sampling=10.0 * voxel_size_cm)
        found.append(f"'{names[lung]}' {float(gap[ctv].min()):.0f} mm away")
    raise IpaoError(f"{where}: no lung touches the CTV '{names['CTV']}' (found: "
                    f"{', '.join(found)}; within {LUNG_TOUCH_VOXELS} voxels needed); the tumour's "
                    "lung must contain, enclose or border the CTV: map it in [roi_names]")


def prepare_imported_patient(name: str, ct: FourDct, calibration: HuCalibration,
                             synonyms: dict[str, list[str]], grid_cfg: GridConfig,
                             warn=None) -> ImportedPatient:
    """Everything of an imported 4DCT that needs no registration (module docstring): the grid,
    the ROI masks (degenerate contours dropped, one ``warn`` line per ROI), the body, the
    tumour's lung, the densities and RSPs. The pull maps are left empty (zeros) for
    :func:`register_imported_patient`."""
    say = warn or (lambda _line: None)
    where = str(ct.structure_set.path)
    grid, resampled = _target_grid(ct, grid_cfg.voxel_size_cm)
    ref = grid_cfg.reference_phase
    hu = [s.hu if not resampled else _resample(s.hu, ct.origin_cm, ct.spacing_cm, grid)
          for s in ct.series]
    rois = map_rois(ct.structure_set.rois, synonyms, where)
    for roi, c in list(rois.items()):
        rois[roi], dropped = drop_degenerate_contours(c)
        if dropped:
            # slivers of 1-2 points (or collinear) enclose no area; they count only where they
            # pass through a voxel centre (a tracer's one- or two-voxel slice)
            say(f"ROI '{c.name}': {dropped} degenerate contour"
                f"{'s' if dropped > 1 else ''} (fewer than 3 points or no area) of "
                f"{len(c.contours)}: no area, kept only as the voxel centres "
                f"{'they pass' if dropped > 1 else 'it passes'} through")
    slice_z = ct.origin_cm[2] + ct.spacing_cm[2] * np.arange(ct.shape[2])
    masks = {roi: rasterize_roi(c, grid, slice_z, where) for roi, c in rois.items()}
    body = masks.get("body")
    if body is None:
        body = body_from_ct(hu[ref], grid_cfg.body_threshold_hu)
        masks["body"] = body
    ctv = masks["CTV"] & body
    if not ctv.any():
        raise IpaoError(f"{where}: ROI '{rois['CTV'].name}' lies outside the body")
    lung = tumour_lung(masks, ctv, {k: c.name for k, c in rois.items()}, grid.voxel_size_cm,
                       where)
    masks["CTV"] = ctv
    masks["CTV+1cm"] = expand_mask(ctv, 1.0, grid.voxel_size_cm) & body
    masks["healthy lung"] = masks[lung] & ~ctv
    itv_source = "structure set" if "ITV" in masks else "registration"
    if "ITV" not in masks:
        masks["ITV"] = ctv.copy()  # the CTV until the registration maps it over the phases
    densities = [calibration.density(v).astype(np.float32) for v in hu]
    rsps = [calibration.rsp(v).astype(np.float32) for v in hu]
    zero = np.zeros((*grid.shape, 3))
    patient = ImportedPatient(name=name, grid=grid, reference_phase=ref, densities=densities,
                              rsps=rsps, masks=masks, forward_cm=[zero] * len(hu), quality=[],
                              tumour_lung=lung, itv_source=itv_source,
                              calibration={"hu_calibration": calibration.name,
                                           "resampled": int(resampled)})
    patient.hu = hu
    return patient


def register_imported_patient(patient: ImportedPatient, reg_cfg: RegistrationConfig,
                              progress=None) -> ImportedPatient:
    """Register the reference phase to every phase (the pull maps, their quality) and, when
    the structure set had no ITV, map the CTV over the phases into one (in place)."""
    grid, ref, hu = patient.grid, patient.reference_phase, patient.hu
    ctv = patient.masks["CTV"]
    forward, backward, quality = register_phases(hu, (grid.voxel_size_cm,) * 3, grid.origin_cm,
                                                 ref, patient.masks["body"], reg_cfg,
                                                 progress=progress, rois=patient.masks)
    if patient.itv_source == "registration":
        itv = ctv.copy()
        idx = np.stack(np.meshgrid(*[np.arange(n, dtype=float) for n in grid.shape],
                                   indexing="ij"), axis=-1).reshape(-1, 3)
        for s in range(len(hu)):
            if s == ref:
                continue
            # phase-s voxel y holds the reference tissue at y + v_s(y)
            v = backward[s] if backward[s] is not None else _invert(forward[s], grid)
            src = idx + v.reshape(-1, 3) / grid.voxel_size_cm
            itv |= ndimage.map_coordinates(ctv.astype(np.float32), src.T, order=1,
                                           mode="constant").reshape(grid.shape) >= 0.5
        patient.masks["ITV"] = itv
    patient.forward_cm = forward
    patient.quality = quality
    patient.hu = None  # the CT numbers are not needed past the registration
    return patient


def build_imported_patient(name: str, ct: FourDct, calibration: HuCalibration,
                           synonyms: dict[str, list[str]], grid_cfg: GridConfig,
                           reg_cfg: RegistrationConfig, progress=None, warn=None
                           ) -> ImportedPatient:
    """ROIs, densities and registration of an imported 4DCT (both steps of the module
    docstring)."""
    patient = prepare_imported_patient(name, ct, calibration, synonyms, grid_cfg, warn=warn)
    return register_imported_patient(patient, reg_cfg, progress=progress)


def _invert(u_cm: np.ndarray, grid: Grid, iterations: int = 20) -> np.ndarray:
    """Fixed-point inverse of a displacement field: v(y) = -u(y + v(y))."""
    idx = np.stack(np.meshgrid(*[np.arange(n, dtype=float) for n in grid.shape],
                               indexing="ij"), axis=-1).reshape(-1, 3)
    v = -u_cm.reshape(-1, 3).copy()
    for _ in range(iterations):
        v = -sample_field(u_cm, idx + v / grid.voxel_size_cm)
    return v.reshape(u_cm.shape)
