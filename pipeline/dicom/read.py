"""Reading a DICOM 4DCT (one CT series per phase) and its RT Structure Set, with checks.

:func:`read_4dct` scans a directory tree (files that are not DICOM are skipped), groups the CT
images by series, tells each series' breathing phase from its Series Description (the first
``NN %`` in it, phase = NN / 10: ``"CT 4D 30%"``, ``"Gated, 30.0%"``, ``"T=30%"``) or from the
``[phases]`` map of the import TOML (Series Description or Series Instance UID -> phase), and
builds one HU volume per phase on ipao's axes. It refuses, with one line naming the series or
file, anything it cannot read unambiguously:

* a modality other than CT and RTSTRUCT (RTPLAN and RTDOSE files are passed over: `ipao import
  --plan` reads a plan, :mod:`ipao.dicom.plan_import`); none or several structure sets;
* a missing or duplicate phase, a series without a phase while fewer than 10 phases are found
  (once the 10 phase series are there, series without a phase, such as the average CT or the
  MIP that clinical 4DCT exports carry, are left out and named in :attr:`FourDct.notes`; a
  description naming an average or intensity projection, ``AVG``, ``Average``, ``MIP``,
  ``MinIP``, ``AIP``, has no phase even if it quotes a percent range);
* slices that are not axial head-first-supine (ImageOrientationPatient 1\\0\\0\\0\\1\\0), or
  orientations that differ between slices or series;
* a series with a missing slice (a gap above 1.5 slice spacings), two slices at one position
  or uneven spacing; series whose grids (size, spacing, position) differ;
* CT series of different Frames of Reference, or a structure set of another Frame of
  Reference than the CT (another study's contours);
* (for the ROIs the import uses, :func:`check_roi`) a contour that is open (``OPEN_PLANAR``,
  ``OPEN_NONPLANAR``), crosses itself, is not planar or not on a CT slice, or an ROI without
  contours. Degenerate contours (fewer than 3 points, or no area: the 1-2 point slivers that
  mask-to-contour tools write as ``CLOSED_PLANAR``) enclose no area, but a tracer that runs
  through the boundary pixels' centres (rt-utils) writes a one- or two-voxel slice that way:
  :func:`drop_degenerate_contours` sets them aside as lines, which count only as the voxel
  centres they pass through, and the import says how many per ROI.

Axes: ipao's (cm; x right -> left, y posterior -> anterior, z inferior -> superior) are DICOM's
patient coordinates (mm; +x left, +y posterior, +z superior) divided by 10 with y negated.
"""

from __future__ import annotations

import hashlib
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..core.errors import IpaoError
from .export import AXIAL_ORIENTATION

N_PHASES = 10
_PERCENT = re.compile(r"(\d{1,3}(?:\.\d+)?)\s*%")
#: Series Descriptions of derived (phase-less) CTs of a 4DCT: average and intensity projections.
_DERIVED = re.compile(r"(?<![a-z])(avg|average|ave|aip|mip|minip|max ?ip|min ?ip|mean)(?![a-z])", re.I)
#: Points this close to one line (cm, 1e-4 mm: the second singular value of the centred
#: points) enclose no area.
COLLINEAR_TOL_CM = 1e-5
POSITION_TOL_MM = 0.01


def _pydicom():
    try:
        import pydicom
    except ImportError:  # pragma: no cover - the dependency is declared
        raise IpaoError("DICOM needs pydicom: pip install 'ipao[dicom]'") from None
    return pydicom


@dataclass
class CtSeries:
    """One phase's CT series, on ipao's axes."""

    phase: int
    series_uid: str
    study_uid: str
    frame_uid: str
    description: str
    files: list[Path]
    sha256: str                 # of the sorted per-file digests
    hu: np.ndarray              # float32 (nx, ny, nz)
    origin_cm: np.ndarray       # centre of voxel (0, 0, 0)
    spacing_cm: np.ndarray      # (3,)


@dataclass
class RoiContours:
    """One ROI of a structure set: name and closed planar contours (z mm, (n, 2) x, y cm)."""

    name: str
    number: int
    contours: list[tuple[float, np.ndarray]] = field(default_factory=list)
    kinds: list[str] = field(default_factory=list)
    n_points: list[int] = field(default_factory=list)
    nonplanar: list[bool] = field(default_factory=list)
    # degenerate closed contours (fewer than 3 points, or no area), set aside by
    # drop_degenerate_contours: they count only as the voxel centres they pass through
    lines: list[tuple[float, np.ndarray]] = field(default_factory=list)


@dataclass
class StructureSet:
    path: Path
    sop_uid: str
    frame_uid: str
    study_uid: str
    sha256: str
    rois: dict[str, RoiContours]


@dataclass
class FourDct:
    """The 10 phases (index = phase) and the structure set."""

    directory: Path
    series: list[CtSeries]
    structure_set: StructureSet
    skipped_files: int = 0
    notes: list[str] = field(default_factory=list)   # what was left out, one line each

    @property
    def shape(self) -> tuple[int, int, int]:
        return tuple(int(n) for n in self.series[0].hu.shape)

    @property
    def origin_cm(self) -> np.ndarray:
        return self.series[0].origin_cm

    @property
    def spacing_cm(self) -> np.ndarray:
        return self.series[0].spacing_cm


def phase_of_description(description: str) -> int | None:
    """Phase 0-9 of a Series Description's ``NN %`` (NN a multiple of 10 up to 90), else None
    (also for an average or intensity projection: ``AVG``, ``MIP``, ...)."""
    if _DERIVED.search(description or ""):
        return None
    m = _PERCENT.search(description or "")
    if m is None:
        return None
    pct = float(m.group(1))
    if pct % 10 != 0 or not 0 <= pct <= 90:
        return None
    return int(pct // 10)


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _get(ds, key: str, where: str):
    value = getattr(ds, key, None)
    if value is None or value == "":
        raise IpaoError(f"{where}: DICOM attribute {key} is missing")
    return value


def _scan(directory: Path):
    pydicom = _pydicom()
    from pydicom.errors import InvalidDicomError

    if not directory.is_dir():
        raise IpaoError(f"{directory}: not a directory (expected a folder of DICOM files)")
    headers = []
    skipped = 0
    for path in sorted(p for p in directory.rglob("*") if p.is_file()):
        try:
            ds = pydicom.dcmread(path, stop_before_pixels=True)
        except InvalidDicomError:
            skipped += 1
            continue
        except Exception as exc:  # noqa: BLE001 - a corrupt file is the user's input
            raise IpaoError(f"{path}: unreadable DICOM file ({type(exc).__name__}: {exc})") from None
        headers.append((path, ds))
    if not headers:
        raise IpaoError(f"{directory}: no DICOM files found")
    return headers, skipped


def read_4dct(directory: str | Path, phase_map: dict[str, int] | None = None) -> FourDct:
    """Read and check the 4DCT and structure set in ``directory`` (see the module docstring).

    ``phase_map``: Series Description or Series Instance UID -> phase (0-9), taking precedence
    over the description's percent."""
    directory = Path(directory)
    headers, skipped = _scan(directory)
    ct: dict[str, list] = {}
    rtstructs = []
    for path, ds in headers:
        modality = str(getattr(ds, "Modality", "") or "")
        if modality == "CT":
            ct.setdefault(str(_get(ds, "SeriesInstanceUID", str(path))), []).append((path, ds))
        elif modality == "RTSTRUCT":
            rtstructs.append((path, ds))
        elif modality in ("RTPLAN", "RTDOSE"):
            continue  # plans and doses beside the CT: ipao import --plan reads a plan
        else:
            raise IpaoError(f"{path}: modality '{modality or 'none'}' (series "
                            f"'{getattr(ds, 'SeriesDescription', '')}'); the import reads CT "
                            "series and one RT Structure Set only")
    if not ct:
        raise IpaoError(f"{directory}: no CT series found")
    if not rtstructs:
        raise IpaoError(f"{directory}: no RT Structure Set (RTSTRUCT) found")
    if len(rtstructs) > 1:
        names = ", ".join(p.name for p, _ in rtstructs)
        raise IpaoError(f"{directory}: {len(rtstructs)} RT Structure Sets ({names}); keep one")

    # ---- orientation: the same for every slice, and the one supported -----------------
    first_iop = None
    for items in ct.values():
        for path, ds in items:
            iop = np.asarray([float(v) for v in _get(ds, "ImageOrientationPatient", str(path))])
            if iop.shape != (6,):
                raise IpaoError(f"{path}: ImageOrientationPatient must have 6 values")
            if first_iop is None:
                first_iop = (iop, path)
            elif np.max(np.abs(iop - first_iop[0])) > 1e-4:
                raise IpaoError(f"{path}: mixed orientations: ImageOrientationPatient "
                                f"{_fmt(iop)} differs from {_fmt(first_iop[0])} of "
                                f"{first_iop[1].name}")
    if np.max(np.abs(first_iop[0] - np.asarray(AXIAL_ORIENTATION))) > 1e-4:
        raise IpaoError(f"{first_iop[1]}: orientation {_fmt(first_iop[0])} is not supported "
                        "(only axial slices of a head-first-supine scan, 1\\0\\0\\0\\1\\0)")

    # ---- phases ---------------------------------------------------------------------------
    phase_map = dict(phase_map or {})
    by_phase: dict[int, tuple[str, list]] = {}
    unphased: list[tuple[str, list]] = []
    for uid, items in ct.items():
        desc = str(getattr(items[0][1], "SeriesDescription", "") or "")
        phase = phase_map.get(uid, phase_map.get(desc))
        if phase is None:
            phase = phase_of_description(desc)
        if phase is None:
            unphased.append((desc, items))
            continue
        if phase in by_phase:
            other = str(getattr(by_phase[phase][1][0][1], "SeriesDescription", ""))
            raise IpaoError(f"{directory}: duplicate phase {phase}: series '{other}' and "
                            f"'{desc}'")
        by_phase[phase] = (uid, items)
    missing = [p for p in range(N_PHASES) if p not in by_phase]
    if unphased and missing:
        desc, items = unphased[0]
        raise IpaoError(f"{items[0][0].parent}: cannot tell the breathing phase of CT series "
                        f"'{desc}' (no '0%'..'90%' in its Series Description); map it in "
                        "[phases] of the import TOML")
    notes = []
    if unphased:
        # the 10 phases are there: an average CT or MIP beside them adds nothing the import uses
        names = ", ".join(f"'{d or 'no description'}' ({len(it)} slices)" for d, it in unphased)
        notes.append(f"left out {len(unphased)} CT series without a breathing phase: {names}")
    if missing:
        raise IpaoError(f"{directory}: missing phase(s) {', '.join(map(str, missing))} "
                        f"(found {len(by_phase)} CT series, phases "
                        f"{', '.join(map(str, sorted(by_phase)))}); the import needs 10")

    series = [_read_series(p, *by_phase[p]) for p in range(N_PHASES)]
    ref = series[0]
    for s in series[1:]:
        if s.frame_uid != ref.frame_uid:
            raise IpaoError(f"{s.files[0].parent}: phase {s.phase} has Frame of Reference "
                            f"{s.frame_uid}, phase 0 {ref.frame_uid}: the phases are not of "
                            "one 4DCT")
        if (s.hu.shape != ref.hu.shape or np.max(np.abs(s.spacing_cm - ref.spacing_cm)) > 1e-5
                or np.max(np.abs(s.origin_cm - ref.origin_cm)) > POSITION_TOL_MM / 10):
            raise IpaoError(f"{s.files[0].parent}: mixed grids: phase {s.phase} is "
                            f"{_grid_text(s)}, phase 0 {_grid_text(ref)}; all phases must share "
                            "one grid")
    path, ds = rtstructs[0]
    sset = _read_structure_set(path, ds)
    if sset.frame_uid != ref.frame_uid:
        raise IpaoError(f"{path}: the structure set's Frame of Reference {sset.frame_uid} is not "
                        f"the CT's ({ref.frame_uid}): it belongs to another scan")
    return FourDct(directory=directory, series=series, structure_set=sset, skipped_files=skipped,
                   notes=notes)


def _fmt(v) -> str:
    return "\\".join(f"{x:g}" for x in v)


def _grid_text(s: CtSeries) -> str:
    shape = "x".join(str(n) for n in s.hu.shape)
    sp = "x".join(f"{10 * v:g}" for v in s.spacing_cm)
    o = ", ".join(f"{10 * v:g}" for v in s.origin_cm)
    return f"{shape} voxels of {sp} mm at ({o}) mm"


def _read_series(phase: int, uid: str, items: list) -> CtSeries:
    pydicom = _pydicom()
    folder = items[0][0].parent
    desc = str(getattr(items[0][1], "SeriesDescription", "") or "")
    where = f"{folder} (phase {phase}, '{desc}')"
    rows = {int(_get(ds, "Rows", str(p))) for p, ds in items}
    cols = {int(_get(ds, "Columns", str(p))) for p, ds in items}
    spacing = {tuple(round(float(v), 6) for v in _get(ds, "PixelSpacing", str(p))) for p, ds in items}
    if len(rows) > 1 or len(cols) > 1 or len(spacing) > 1:
        raise IpaoError(f"{where}: mixed grids: slices of different size or pixel spacing")
    frames = {str(_get(ds, "FrameOfReferenceUID", str(p))) for p, ds in items}
    if len(frames) > 1:
        raise IpaoError(f"{where}: slices of different Frames of Reference")
    pos = np.asarray([[float(v) for v in _get(ds, "ImagePositionPatient", str(p))]
                      for p, ds in items])
    order = np.argsort(pos[:, 2], kind="stable")
    pos = pos[order]
    items = [items[i] for i in order]
    if np.max(np.ptp(pos[:, :2], axis=0)) > POSITION_TOL_MM:
        raise IpaoError(f"{where}: mixed grids: slices are shifted in-plane (ImagePositionPatient "
                        "x, y differ)")
    nz = len(items)
    if nz < 2:
        raise IpaoError(f"{where}: a single slice; a 3-D CT series is needed")
    dz = np.diff(pos[:, 2])
    if np.any(dz < POSITION_TOL_MM):
        k = int(np.argmax(dz < POSITION_TOL_MM))
        raise IpaoError(f"{where}: two slices at z = {pos[k, 2]:g} mm")
    step = float(np.median(dz))
    if np.any(dz > 1.5 * step):
        k = int(np.argmax(dz > 1.5 * step))
        raise IpaoError(f"{where}: missing slice between z = {pos[k, 2]:g} and "
                        f"{pos[k + 1, 2]:g} mm (spacing {step:g} mm)")
    if np.max(np.abs(dz - step)) > max(POSITION_TOL_MM, 1e-3 * step):
        raise IpaoError(f"{where}: uneven slice spacing ({dz.min():g}-{dz.max():g} mm)")
    (n_rows,), (n_cols,), ((dr, dc),) = rows, cols, spacing
    hu = np.empty((n_cols, n_rows, nz), np.float32)
    digests = []
    for k, (path, _) in enumerate(items):
        try:
            ds = pydicom.dcmread(path)
            px = ds.pixel_array
        except Exception as exc:  # noqa: BLE001 - a corrupt file is the user's input
            raise IpaoError(f"{path}: unreadable pixel data ({type(exc).__name__}: {exc})") from None
        if px.shape != (n_rows, n_cols):
            raise IpaoError(f"{path}: pixel data of shape {px.shape}, expected ({n_rows}, {n_cols})")
        slope = float(getattr(ds, "RescaleSlope", 1.0) or 1.0)
        intercept = float(getattr(ds, "RescaleIntercept", 0.0) or 0.0)
        hu[:, :, k] = (px.astype(np.float32) * slope + intercept)[::-1, :].T
        digests.append(_sha256(path))
    first = items[0][1]
    origin = np.array([pos[0, 0], -(pos[0, 1] + (n_rows - 1) * dr), pos[0, 2]]) / 10.0
    return CtSeries(
        phase=phase, series_uid=uid, study_uid=str(getattr(first, "StudyInstanceUID", "")),
        frame_uid=frames.pop(), description=desc, files=[p for p, _ in items],
        sha256=hashlib.sha256("".join(sorted(digests)).encode()).hexdigest(), hu=hu,
        origin_cm=origin, spacing_cm=np.array([dc, dr, step]) / 10.0)


def _read_structure_set(path: Path, ds) -> StructureSet:
    pydicom = _pydicom()
    ds = pydicom.dcmread(path)
    frame = ""
    seq = getattr(ds, "ReferencedFrameOfReferenceSequence", None)
    if seq:
        frame = str(getattr(seq[0], "FrameOfReferenceUID", "") or "")
    if not frame:
        frame = str(getattr(ds, "FrameOfReferenceUID", "") or "")
    if not frame:
        raise IpaoError(f"{path}: the structure set names no Frame of Reference")
    rois: dict[str, RoiContours] = {}
    numbers: dict[int, RoiContours] = {}
    for item in getattr(ds, "StructureSetROISequence", None) or []:
        name = str(getattr(item, "ROIName", "") or "").strip()
        ref_frame = str(getattr(item, "ReferencedFrameOfReferenceUID", "") or frame)
        if ref_frame != frame:
            raise IpaoError(f"{path}: ROI '{name}' refers to Frame of Reference {ref_frame}, the "
                            f"structure set to {frame}")
        roi = RoiContours(name=name, number=int(getattr(item, "ROINumber", -1)))
        rois[name] = roi
        numbers[roi.number] = roi
    if not rois:
        raise IpaoError(f"{path}: the structure set has no ROIs")
    for rc in getattr(ds, "ROIContourSequence", None) or []:
        roi = numbers.get(int(getattr(rc, "ReferencedROINumber", -1)))
        if roi is None:
            continue
        for c in getattr(rc, "ContourSequence", None) or []:
            kind = str(getattr(c, "ContourGeometricType", "") or "")
            data = np.asarray([float(v) for v in (getattr(c, "ContourData", None) or [])])
            n = data.size // 3 if data.size % 3 == 0 else -1
            pts = data.reshape(-1, 3) if n > 0 else np.zeros((0, 3))
            roi.kinds.append(kind)
            roi.n_points.append(n)
            planar = len(pts) == 0 or float(np.ptp(pts[:, 2])) <= POSITION_TOL_MM
            roi.nonplanar.append(not planar)
            z = float(pts[:, 2].mean()) if len(pts) else float("nan")
            roi.contours.append((z, np.stack([pts[:, 0], -pts[:, 1]], axis=1) / 10.0))
    return StructureSet(path=path, sop_uid=str(getattr(ds, "SOPInstanceUID", "")), frame_uid=frame,
                        study_uid=str(getattr(ds, "StudyInstanceUID", "")), sha256=_sha256(path),
                        rois=rois)


def drop_degenerate_contours(roi: RoiContours) -> tuple[RoiContours, int]:
    """``roi`` with its degenerate contours set aside as ``lines``, and how many there were.

    Degenerate: closed planar with fewer than 3 points, or all on one line (no area). Such a
    contour encloses no voxel centre by the even-odd rule; it counts only where it passes
    through a voxel centre (:func:`ipao.dicom.contours.fill_contours`), which is how a tracer
    through pixel centres writes a one- or two-voxel slice (on another grid it covers nothing).
    Open, non-planar or untyped contours are kept for :func:`check_roi` to refuse: they may
    enclose area."""
    keep = []
    for k, ((_z, xy), kind, n) in enumerate(zip(roi.contours, roi.kinds, roi.n_points, strict=True)):
        closed = kind == "CLOSED_PLANAR"
        degenerate = closed and (n < 3 or _collinear(xy))
        if not degenerate:
            keep.append(k)
    dropped = len(roi.contours) - len(keep)
    if not dropped:
        return roi, 0
    kept = set(keep)
    out = RoiContours(name=roi.name, number=roi.number,
                      contours=[roi.contours[k] for k in keep], kinds=[roi.kinds[k] for k in keep],
                      n_points=[roi.n_points[k] for k in keep],
                      nonplanar=[roi.nonplanar[k] for k in keep],
                      lines=roi.lines + [roi.contours[k] for k in range(len(roi.contours))
                                         if k not in kept])
    return out, dropped


def _collinear(xy: np.ndarray) -> bool:
    """True when the points lie on one line (within 1e-4 mm): no area whatever their order (a
    zero signed area is not enough: a figure-eight has one)."""
    p = np.asarray(xy, float)
    if len(p) < 3:
        return True
    sv = np.linalg.svd(p - p.mean(axis=0), compute_uv=False)
    return bool(sv[-1] < COLLINEAR_TOL_CM)


def self_crossing(xy: np.ndarray) -> tuple[float, float] | None:
    """A point (x, y cm) where the closed polygon ``xy`` (n, 2) crosses itself, else None.

    Only proper crossings count (two non-adjacent edges meeting at an interior point of both):
    edges that merely touch or run along each other, as tracers' outlines of one-voxel-wide
    parts do, leave the even-odd fill well defined."""
    p = np.asarray(xy, float)
    n = len(p)
    if n < 4:
        return None
    a, b = p, np.roll(p, -1, axis=0)
    lo, hi = np.minimum(a, b), np.maximum(a, b)
    d = b - a
    idx = np.arange(n)
    block = 512  # pairs in blocks: n^2 tests without an n^2 array for long outlines
    for i0 in range(0, n, block):
        i = idx[i0:i0 + block, None]
        j = idx[None, :]
        near = ((lo[i, 0] <= hi[j, 0]) & (lo[j, 0] <= hi[i, 0]) & (lo[i, 1] <= hi[j, 1])
                & (lo[j, 1] <= hi[i, 1]) & (j > i + 1) & ~((i == 0) & (j == n - 1)))
        ii, jj = np.nonzero(near)
        if not ii.size:
            continue
        ii = ii + i0
        den = d[ii, 0] * d[jj, 1] - d[ii, 1] * d[jj, 0]
        ok = np.abs(den) > 1e-12
        ii, jj, den = ii[ok], jj[ok], den[ok]
        r = a[jj] - a[ii]
        t = (r[:, 0] * d[jj, 1] - r[:, 1] * d[jj, 0]) / den
        u = (r[:, 0] * d[ii, 1] - r[:, 1] * d[ii, 0]) / den
        eps = 1e-9
        hit = (t > eps) & (t < 1 - eps) & (u > eps) & (u < 1 - eps)
        if hit.any():
            k = int(np.argmax(hit))
            x = a[ii[k]] + t[k] * d[ii[k]]
            return float(x[0]), float(x[1])
    return None


def check_roi(roi: RoiContours, where: str) -> None:
    """One-line error unless every contour of ``roi`` is closed, planar, has >= 3 points and
    does not cross itself, and there is at least one (drop the degenerate ones first with
    :func:`drop_degenerate_contours`)."""
    if not roi.contours:
        raise IpaoError(f"{where}: ROI '{roi.name}' has no contours")
    for (z, xy), kind, n, nonplanar in zip(roi.contours, roi.kinds, roi.n_points, roi.nonplanar,
                                           strict=True):
        at = f"z = {z:g} mm" if np.isfinite(z) else "a contour"
        if kind != "CLOSED_PLANAR":
            raise IpaoError(f"{where}: ROI '{roi.name}': {kind or 'untyped'} contour at {at}; the "
                            "import needs closed planar outlines (CLOSED_PLANAR)")
        if n < 3:
            raise IpaoError(f"{where}: ROI '{roi.name}': contour of {max(n, 0)} points at {at}; "
                            "an outline needs 3 or more")
        if nonplanar:
            raise IpaoError(f"{where}: ROI '{roi.name}': contour at {at} is not in one axial plane")
        cross = self_crossing(xy)
        if cross is not None:
            raise IpaoError(f"{where}: ROI '{roi.name}': contour at {at} crosses itself near "
                            f"(x, y) = ({10 * cross[0]:.1f}, {-10 * cross[1]:.1f}) mm; redraw it as "
                            "a simple outline (holes as contours of their own)")
