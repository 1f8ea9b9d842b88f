"""Tiny synthetic lung 4DCTs written with pydicom directly, as another tool would write them.

Not ipao's exporter (:mod:`ipao.dicom.export`): the importer is checked against DICOM it did
not write. The anatomy is analytic (ellipsoids), the structure set's contours are polygons
sampled on the ellipses' cross-sections (as a planning system draws them), the tumour moves
along z over the phases, so the ROIs, the motion and the CT numbers are known exactly.

Layouts (:func:`write_case`):

* ``"tcia"``: nested folders ``<patient>/<study>/<n>.000000-...Gated, 30.0%-xxxx/1-01.dcm``,
  explicit VR, signed pixels, -3024 HU padding outside the reconstruction circle, an average
  CT and a MIP series beside the 10 phases;
* ``"flat"``: one folder of UID-named files in no order, implicit VR, unsigned pixels with a
  rescale intercept of -3024 and -2000 HU padding.

Options edit the structure set: degenerate contours (1-2 points, collinear), lungs drawn
without the CTV (a hole, or a hole with a gap), a CTV far from any lung.
"""

from __future__ import annotations

import random
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pydicom
from pydicom.dataset import Dataset, FileMetaDataset
from pydicom.sequence import Sequence
from pydicom.uid import ExplicitVRLittleEndian, ImplicitVRLittleEndian, generate_uid

CT_STORAGE = "1.2.840.10008.5.1.4.1.1.2"
RTSTRUCT_STORAGE = "1.2.840.10008.5.1.4.1.1.481.3"

#: an import configuration that registers this grid in well under a second per phase
FAST = """
[registration]
inverse_consistency = false
shrink_factors = [2, 1]
iterations = [30, 20]
"""

#: a patient TOML for the synthetic case (one lateral field)
PATIENT = """
name = "syn"
[patient]
mean_period_s = 3.7
sd_period_s = 0.4
[plan]
gantry_deg = [270.0]
spot_spacing_cm = 0.6
layer_spacing_cm = 0.6
target_margin_cm = 0.3
"""

#: 24 x 24 x 16 voxels of 6 mm: 14.4 x 14.4 x 9.6 cm
SHAPE = (24, 24, 16)
VOXEL_MM = 6.0


@dataclass
class Anatomy:
    """Ellipsoids in DICOM patient mm (x: patient left, y: posterior, z: superior), centred on
    the grid's middle. The tumour's z centre moves by ``motion_mm * (1 - cos(2 pi s/10))/2``."""

    body: tuple = (0.0, 0.0, 68.0, 60.0)              # x, y centre, semi-axes (cylinder)
    lungs: dict = field(default_factory=lambda: {
        "Lung Right": (-30.0, 0.0, 0.0, 22.0, 35.0, 40.0),
        "Lung Left": (30.0, 0.0, 0.0, 22.0, 35.0, 40.0)})
    heart: tuple = (8.0, -30.0, -5.0, 15.0, 12.0, 18.0)
    esophagus: tuple = (0.0, 22.0, 0.0, 6.0, 6.0, 60.0)
    tumour: tuple = (-30.0, 0.0, 0.0, 11.0, 11.0, 11.0)
    motion_mm: float = 6.0
    hu_body: float = 0.0
    hu_lung: float = -780.0
    hu_heart: float = 40.0
    hu_tumour: float = 30.0


def _axes():
    n = np.asarray(SHAPE)
    origin = -0.5 * (n - 1) * VOXEL_MM   # the first voxel centre, mm
    return [origin[d] + VOXEL_MM * np.arange(n[d]) for d in range(3)], origin


def _inside(xyz, e):
    cx, cy, cz, ax, ay, az = e
    x, y, z = xyz
    return ((x - cx) / ax) ** 2 + ((y - cy) / ay) ** 2 + ((z - cz) / az) ** 2 <= 1.0


def tumour_at(an: Anatomy, s: int) -> tuple:
    dz = an.motion_mm * 0.5 * (1.0 - np.cos(2.0 * np.pi * s / 10.0))
    t = list(an.tumour)
    t[2] += dz
    return tuple(t)


def hu_volume(an: Anatomy, s: int) -> np.ndarray:
    """HU on DICOM axes [x, y, z] (x left, y posterior) of phase ``s``."""
    (ax, ay, az), _ = _axes()
    x, y, z = np.meshgrid(ax, ay, az, indexing="ij")
    bx, by, sx, sy = an.body
    hu = np.full(SHAPE, -1000.0)
    hu[((x - bx) / sx) ** 2 + ((y - by) / sy) ** 2 <= 1.0] = an.hu_body
    for e in an.lungs.values():
        hu[_inside((x, y, z), e)] = an.hu_lung
    hu[_inside((x, y, z), an.heart)] = an.hu_heart
    hu[_inside((x, y, z), tumour_at(an, s))] = an.hu_tumour
    return hu


def _ellipse_polygon(e, z, n=24):
    """The cross-section of ellipsoid ``e`` at height ``z`` (mm) as an (n, 3) polygon, or None."""
    cx, cy, cz, ax, ay, az = e
    f = 1.0 - ((z - cz) / az) ** 2
    if f <= 0.05:
        return None
    t = np.linspace(0, 2 * np.pi, n, endpoint=False)
    r = np.sqrt(f)
    return np.stack([cx + ax * r * np.cos(t), cy + ay * r * np.sin(t), np.full(n, z)], axis=1)


def _grow(e, mm):
    cx, cy, cz, ax, ay, az = e
    return (cx, cy, cz, ax + mm, ay + mm, az + mm)


def _file_meta(sop_class, sop_uid, implicit):
    meta = FileMetaDataset()
    meta.MediaStorageSOPClassUID = sop_class
    meta.MediaStorageSOPInstanceUID = sop_uid
    meta.TransferSyntaxUID = ImplicitVRLittleEndian if implicit else ExplicitVRLittleEndian
    return meta


def _ct_slice(hu_slice, z_mm, k, series, study_uid, frame_uid, layout):
    """One CT image: ``hu_slice`` is [x, y] (columns x, rows y)."""
    (ax, ay, _), origin = _axes()
    implicit = layout == "flat"
    ds = Dataset()
    sop = generate_uid()
    ds.file_meta = _file_meta(CT_STORAGE, sop, implicit)
    ds.SOPClassUID, ds.SOPInstanceUID = CT_STORAGE, sop
    ds.Modality = "CT"
    ds.PatientName, ds.PatientID = "Synthetic^Lung", "SYN001"
    ds.StudyInstanceUID, ds.SeriesInstanceUID = study_uid, series["uid"]
    ds.StudyDate, ds.StudyTime, ds.StudyID = "20000101", "120000", "1"   # general study (type 2)
    ds.FrameOfReferenceUID = frame_uid
    ds.SeriesDescription = series["description"]
    ds.SeriesNumber, ds.InstanceNumber = series["number"], k + 1
    ds.ImageOrientationPatient = [1, 0, 0, 0, 1, 0]
    ds.ImagePositionPatient = [float(origin[0]), float(origin[1]), float(z_mm)]
    ds.SliceThickness = VOXEL_MM
    ds.PixelSpacing = [VOXEL_MM, VOXEL_MM]
    ds.Rows, ds.Columns = SHAPE[1], SHAPE[0]
    ds.SamplesPerPixel, ds.PhotometricInterpretation = 1, "MONOCHROME2"
    ds.BitsAllocated, ds.BitsStored, ds.HighBit = 16, 16, 15
    # a reconstruction circle: outside it the scanner's padding value
    x, y = np.meshgrid(ax, ay, indexing="ij")
    outside = x ** 2 + y ** 2 > (0.5 * SHAPE[0] * VOXEL_MM - 1.0) ** 2
    hu = np.where(outside, -3024.0 if layout == "tcia" else -2000.0, hu_slice)
    if layout == "tcia":   # signed, HU as stored
        ds.PixelRepresentation = 0x0001
        ds.RescaleIntercept, ds.RescaleSlope = 0, 1
        px = np.rint(hu).astype(np.int16)
        ds.PixelPaddingValue = -3024
    else:                  # unsigned with an intercept
        ds.PixelRepresentation = 0
        ds.RescaleIntercept, ds.RescaleSlope = -3024, 1
        px = np.rint(hu + 3024).astype(np.uint16)
    ds.PixelData = np.ascontiguousarray(px.T).tobytes()   # rows = y, columns = x
    return ds


def _save(ds, path: Path, implicit: bool):
    path.parent.mkdir(parents=True, exist_ok=True)
    ds.save_as(path, enforce_file_format=True, implicit_vr=implicit, little_endian=True)


def _structure_set(an, study_uid, frame_uid, options):
    _, origin = _axes()
    zs = origin[2] + VOXEL_MM * np.arange(SHAPE[2])
    ds = Dataset()
    sop = generate_uid()
    ds.file_meta = _file_meta(RTSTRUCT_STORAGE, sop, options.get("layout") == "flat")
    ds.SOPClassUID, ds.SOPInstanceUID = RTSTRUCT_STORAGE, sop
    ds.Modality = "RTSTRUCT"
    ds.PatientName, ds.PatientID = "Synthetic^Lung", "SYN001"
    ds.StudyInstanceUID, ds.SeriesInstanceUID = study_uid, generate_uid()
    ds.FrameOfReferenceUID = frame_uid
    ds.StructureSetLabel = "synthetic"
    ref = Dataset()
    ref.FrameOfReferenceUID = frame_uid
    ds.ReferencedFrameOfReferenceSequence = Sequence([ref])
    tumour0 = tumour_at(an, 0)
    rois = {"BODY": ("body",), "CTV_1": tumour0, "Heart": an.heart, "Esophagus": an.esophagus}
    rois.update(an.lungs)
    hole = options.get("lungs_without_ctv")   # None, "hole" (exact) or "gap" (+ 2 mm)
    degenerate = options.get("degenerate", {})   # ROI -> number of 1-2 point contours
    ssr, rcs = [], []
    for number, (name, e) in enumerate(rois.items(), start=1):
        item = Dataset()
        item.ROINumber, item.ROIName = number, name
        item.ReferencedFrameOfReferenceUID = frame_uid
        item.ROIGenerationAlgorithm = "MANUAL"
        ssr.append(item)
        contours = []
        for z in zs:
            if name == "BODY":
                bx, by, sx, sy = an.body
                polys = [_ellipse_polygon((bx, by, z, sx, sy, 1e9), z, 40)]
            else:
                polys = [_ellipse_polygon(e, z)]
                if hole and name.startswith("Lung") and _inside(
                        (tumour0[0], tumour0[1], tumour0[2]), e):
                    polys.append(_ellipse_polygon(_grow(tumour0, 0.0 if hole == "hole" else 2.0), z))
            contours.extend(p for p in polys if p is not None)
        n_bad = degenerate.get(name, 0)
        for k in range(n_bad):   # slivers: 1, 2 points or collinear, as mask tracers write them
            z = float(zs[2 + k % (len(zs) - 4)])
            pts = [[e[0], e[1], z], [e[0] + 3.0, e[1], z], [e[0] + 6.0, e[1], z]][: 1 + k % 3]
            contours.append(np.asarray(pts, float))
        rc = Dataset()
        rc.ReferencedROINumber = number
        rc.ROIDisplayColor = [255, 0, 0]
        seq = []
        for p in contours:
            c = Dataset()
            c.ContourGeometricType = "CLOSED_PLANAR"
            c.NumberOfContourPoints = len(p)
            c.ContourData = [float(round(v, 3)) for v in p.ravel()]
            seq.append(c)
        rc.ContourSequence = Sequence(seq)
        rcs.append(rc)
    ds.StructureSetROISequence = Sequence(ssr)
    ds.ROIContourSequence = Sequence(rcs)
    return ds


def write_case(root: str | Path, layout: str = "tcia", anatomy: Anatomy | None = None,
               derived_series: bool = True, **options) -> Path:
    """Write a synthetic 4DCT + structure set under ``root`` (see the module docstring);
    returns ``root``."""
    root = Path(root)
    an = anatomy or Anatomy()
    rng = random.Random(7)
    study_uid, frame_uid = generate_uid(), generate_uid()
    _, origin = _axes()
    zs = origin[2] + VOXEL_MM * np.arange(SHAPE[2])
    series = [{"uid": generate_uid(), "number": 300 + s,
               "description": f"P4^SYN^S300^I00{s}, Gated, {10 * s:.1f}%", "hu": hu_volume(an, s)}
              for s in range(10)]
    if derived_series and layout == "tcia":
        stack = np.stack([s["hu"] for s in series])
        series.append({"uid": generate_uid(), "number": 400, "description": "AVG 0-90%",
                       "hu": stack.mean(axis=0)})
        series.append({"uid": generate_uid(), "number": 401, "description": "MIP",
                       "hu": stack.max(axis=0)})
    implicit = layout == "flat"
    for i, se in enumerate(series):
        folder = (root / "SYN001" / f"01-01-2000-NA-4DCT-{study_uid[-5:]}"
                  / f"{se['number']}.000000-{se['description'].replace('^', '').replace('%', '')}-"
                    f"{rng.randint(10000, 99999)}")
        for k, z in enumerate(zs):
            ds = _ct_slice(se["hu"][:, :, k], z, k, se, study_uid, frame_uid, layout)
            if layout == "tcia":
                path = folder / f"1-{k + 1:02d}.dcm"
            else:
                path = root / f"{ds.SOPInstanceUID}.dcm"
            _save(ds, path, implicit)
        del i
    rs = _structure_set(an, study_uid, frame_uid, {"layout": layout, **options})
    if layout == "tcia":
        path = root / "SYN001" / f"01-01-2000-NA-4DCT-{study_uid[-5:]}" / "1.000000-RTSTRUCT-1" / "1-1.dcm"
    else:
        path = root / f"{rs.SOPInstanceUID}.dcm"
    _save(rs, path, implicit)
    return root


def read_back_hu(path: Path) -> np.ndarray:
    """HU of one written slice, as the file says (pixels x slope + intercept), [rows, cols]."""
    ds = pydicom.dcmread(path)
    return ds.pixel_array.astype(float) * float(ds.RescaleSlope) + float(ds.RescaleIntercept)
