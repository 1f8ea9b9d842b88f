"""A phantom as DICOM: one CT series per breathing phase and an RT Structure Set of its ROIs.

``ipao export-dicom`` writes, into a new directory::

    CT_phase_00/CT_000.dcm ...   one CT image per axial slice, phase 0 (Series Description
    ...                          "4DCT 0% phase", ..., phase 9 "4DCT 90% phase")
    CT_phase_09/...
    RS_reference.dcm             RT Structure Set of the reference phase's ROIs

The CT numbers are the phantom's density of each phase through the inverse of the HU
calibration (:mod:`ipao.dicom.hu_calibration`), rounded to integers (signed 16 bit, rescale
slope 1, intercept 0). All series share one Study and one Frame of Reference; the structure
set refers to the reference phase's series and holds, per ROI and axial slice, the outlines of
the ROI mask along the voxel edges (:func:`ipao.dicom.contours.mask_contours`), so importing
them back gives the voxel masks exactly.

Coordinates: DICOM patient coordinates (mm; +x patient left, +y posterior, +z superior, head
first supine) are ipao's (cm; x right -> left, y posterior -> anterior, z inferior -> superior)
times 10 with y negated; image rows run posterior-ward (ImageOrientationPatient
1\\0\\0\\0\\1\\0), so row r of a slice holds ipao's ``j = ny - 1 - r``.

UIDs are derived from the phantom's name and configuration hash (``pydicom.uid.generate_uid``
with those as entropy), so an export of the same phantom is reproducible. No person's name is
written: the Patient Name and ID are the phantom's name.

The whole tree is written into a temporary directory beside the target and renamed into place
at the end: a failed export leaves no directory behind.
"""

from __future__ import annotations

import contextlib
import datetime
import os
import shutil
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..core.errors import IpaoError
from .contours import mask_contours
from .hu_calibration import HuCalibration

CT_IMAGE_STORAGE = "1.2.840.10008.5.1.4.1.1.2"
RT_STRUCTURE_SET_STORAGE = "1.2.840.10008.5.1.4.1.1.481.3"
AXIAL_ORIENTATION = (1.0, 0.0, 0.0, 0.0, 1.0, 0.0)

#: ipao ROI -> (name written in the structure set, RT ROI Interpreted Type, colour). The
#: derived ROIs (CTV+1cm, healthy lung) are left out: the import derives them again.
EXPORT_ROIS = {
    "body": ("External", "EXTERNAL", (0, 255, 0)),
    "CTV": ("CTV", "CTV", (255, 0, 0)),
    "ITV": ("ITV", "ITV", (255, 128, 0)),
    "heart": ("Heart", "ORGAN", (255, 0, 255)),
    "esophagus": ("Esophagus", "ORGAN", (0, 128, 255)),
    "right lung": ("Lung_R", "ORGAN", (0, 255, 255)),
    "left lung": ("Lung_L", "ORGAN", (0, 200, 200)),
    "spine": ("Spine", "ORGAN", (255, 255, 0)),
    "liver": ("Liver", "ORGAN", (160, 80, 0)),
}


def series_description(phase: int) -> str:
    """The Series Description of phase ``phase``'s CT series (the import reads the percent)."""
    return f"4DCT {10 * phase}% phase"


@dataclass
class ExportReport:
    """What ``export-dicom`` wrote."""

    directory: Path
    n_phases: int
    n_slices: int
    rois: list[str]
    n_contours: int
    files: int
    hu_range: tuple[float, float]
    study_uid: str
    frame_of_reference_uid: str
    calibration: str
    extra: dict = field(default_factory=dict)

    def format_report(self) -> str:
        return (f"wrote {self.directory}: {self.n_phases} CT series x {self.n_slices} slices, "
                f"RT Structure Set with {len(self.rois)} ROIs ({', '.join(self.rois)}; "
                f"{self.n_contours} contours), {self.files} files; HU "
                f"{self.hu_range[0]:.0f}..{self.hu_range[1]:.0f} through '{self.calibration}'")


def _pydicom():
    try:
        import pydicom
    except ImportError:  # pragma: no cover - the dependency is declared
        raise IpaoError("DICOM needs pydicom: pip install 'ipao[dicom]'") from None
    return pydicom


def _uid(pydicom, *parts) -> str:
    return pydicom.uid.generate_uid(entropy_srcs=["ipao", *map(str, parts)])


def _common(pydicom, ds, name: str, study_uid: str, frame_uid: str, modality: str,
            series_uid: str, series_number: int, description: str, now: datetime.datetime):
    ds.PatientName = name
    ds.PatientID = name
    ds.PatientBirthDate = ""
    ds.PatientSex = ""
    ds.StudyInstanceUID = study_uid
    ds.StudyID = "ipao"
    ds.StudyDate = now.strftime("%Y%m%d")
    ds.StudyTime = now.strftime("%H%M%S")
    ds.StudyDescription = f"ipao phantom {name}"
    ds.AccessionNumber = ""
    ds.ReferringPhysicianName = ""
    ds.SeriesInstanceUID = series_uid
    ds.SeriesNumber = series_number
    ds.SeriesDescription = description
    ds.Modality = modality
    ds.Manufacturer = "ipao"
    ds.FrameOfReferenceUID = frame_uid
    ds.PositionReferenceIndicator = ""


def _file_meta(pydicom, sop_class: str, sop_uid: str):
    meta = pydicom.dataset.FileMetaDataset()
    meta.MediaStorageSOPClassUID = sop_class
    meta.MediaStorageSOPInstanceUID = sop_uid
    meta.TransferSyntaxUID = pydicom.uid.ExplicitVRLittleEndian
    meta.ImplementationClassUID = pydicom.uid.PYDICOM_IMPLEMENTATION_UID
    return meta


def check_new_directory(out: Path) -> Path:
    """IpaoError (one line) unless ``out`` is new or an empty directory whose parent can be
    created and written; returns the parent."""
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise IpaoError(f"{out}: exists and is not an empty directory; choose a new one")
    parent = out.parent if str(out.parent) else Path(".")
    try:
        parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise IpaoError(f"{parent}: cannot create directory ({exc.strerror})") from None
    if not os.access(parent, os.W_OK | os.X_OK):
        raise IpaoError(f"{parent}: directory is not writable")
    return parent


@contextlib.contextmanager
def new_directory(out: Path):
    """Yield a temporary directory beside ``out`` (checked by :func:`check_new_directory`);
    renamed onto ``out`` when the block ends, removed if it raises: a failed write leaves no
    directory behind."""
    parent = check_new_directory(out)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".tmp", dir=parent))
    try:
        yield tmp
        if out.exists():
            out.rmdir()
        os.replace(tmp, out)
    except BaseException:
        with contextlib.suppress(OSError):
            shutil.rmtree(tmp)
        raise


def export_phantom_dicom(phantom, out_dir: str | Path, calibration: HuCalibration,
                         identity: str = "") -> ExportReport:
    """Write ``phantom`` (an :class:`ipao.model.phantom.Phantom`) as DICOM into ``out_dir``
    (which must not exist, or be an empty directory); see the module docstring.

    ``identity``: a string that changes when the phantom changes (its configuration hash),
    mixed into the UIDs.
    """
    from ..core.store import N_PHASES

    grid = phantom.grid
    nx, ny, nz = grid.shape
    h_mm = 10.0 * float(grid.voxel_size_cm)
    o = np.asarray(grid.origin_cm, float) * 10.0

    def slices(s):
        hu = np.rint(calibration.hu_of_density(phantom.density(s)))
        hu = np.clip(hu, -32768, 32767).astype(np.int16)
        for k in range(nz):
            yield hu[:, :, k]

    masks = phantom.roi_masks(phantom.reference_phase)
    outlines = {}
    for roi in EXPORT_ROIS:
        if roi not in masks or not masks[roi].any():
            continue
        mask = masks[roi]
        outlines[roi] = [(int(k), o[:2] + h_mm * loop) for k in np.flatnonzero(mask.any(axis=(0, 1)))
                         for loop in mask_contours(mask[:, :, k])]
    return write_4dct(out_dir, phantom.name, identity, N_PHASES, slices, (nx, ny),
                      origin_mm=o, pixel_mm=h_mm, z_mm=o[2] + h_mm * np.arange(nz),
                      reference_phase=int(phantom.reference_phase), outlines=outlines,
                      calibration_name=calibration.name)


def write_4dct(out_dir: str | Path, name: str, identity: str, n_phases: int, slices,
               shape_xy: tuple[int, int], origin_mm, pixel_mm: float, z_mm: np.ndarray,
               reference_phase: int, outlines: dict[str, list], calibration_name: str = ""
               ) -> ExportReport:
    """Write a 4DCT and its structure set into the new (or empty) directory ``out_dir``.

    Parameters
    ----------
    name, identity : str
        Patient name and ID (no person's name), and a string mixed into the UIDs.
    slices : callable
        ``slices(s)`` yields phase ``s``'s axial slices, bottom to top, each int16 HU of shape
        ``shape_xy`` = (nx, ny) on ipao's axes (one slice at a time: a clinical-size 4DCT
        need not be held in memory).
    origin_mm : (3,) or (2,) float
        ipao position (mm) of voxel (0, 0) of the slices (x, y; a third value is ignored).
    pixel_mm : float
        In-plane pixel size (square pixels), mm.
    z_mm : (nz,) float
        Slice positions, mm, increasing evenly (they may be spaced unlike the pixels).
    outlines : dict
        ipao ROI (a key of :data:`EXPORT_ROIS`) -> list of ``(k, xy)``: slice index and an
        ``(n, 2)`` closed outline in ipao x, y mm, on the reference phase.
    """
    pydicom = _pydicom()
    out = Path(out_dir)
    check_new_directory(out)

    nx, ny = shape_xy
    z_mm = np.asarray(z_mm, float)
    nz = z_mm.size
    slice_mm = float(z_mm[1] - z_mm[0]) if nz > 1 else float(pixel_mm)
    now = datetime.datetime.now(datetime.UTC)
    study_uid = _uid(pydicom, name, identity, "study")
    frame_uid = _uid(pydicom, name, identity, "frame")
    ref = int(reference_phase)
    # top-left pixel of each slice: x of column 0, DICOM y of row 0 (= ipao j = ny - 1)
    x0 = float(origin_mm[0])
    y0 = -(float(origin_mm[1]) + (ny - 1) * pixel_mm)

    files = 0
    hu_lo, hu_hi = np.inf, -np.inf
    ref_images: list[tuple[str, float]] = []
    ref_series = ""
    with new_directory(out) as tmp:
        for s in range(n_phases):
            series_uid = _uid(pydicom, name, identity, "series", s)
            if s == ref:
                ref_series = series_uid
            folder = tmp / f"CT_phase_{s:02d}"
            folder.mkdir()
            for k, hu in enumerate(slices(s)):
                hu_lo, hu_hi = min(hu_lo, float(hu.min())), max(hu_hi, float(hu.max()))
                sop_uid = _uid(pydicom, name, identity, "ct", s, k)
                ds = pydicom.dataset.Dataset()
                ds.file_meta = _file_meta(pydicom, CT_IMAGE_STORAGE, sop_uid)
                ds.SOPClassUID = CT_IMAGE_STORAGE
                ds.SOPInstanceUID = sop_uid
                _common(pydicom, ds, name, study_uid, frame_uid, "CT", series_uid, s + 1,
                        series_description(s), now)
                ds.ImageType = ["DERIVED", "SECONDARY", "AXIAL"]
                ds.PatientPosition = "HFS"
                ds.InstanceNumber = k + 1
                ds.ImagePositionPatient = [x0, y0, float(z_mm[k])]
                ds.ImageOrientationPatient = list(AXIAL_ORIENTATION)
                ds.SliceLocation = float(z_mm[k])
                ds.SliceThickness = slice_mm
                ds.PixelSpacing = [float(pixel_mm), float(pixel_mm)]
                ds.Rows = ny
                ds.Columns = nx
                ds.SamplesPerPixel = 1
                ds.PhotometricInterpretation = "MONOCHROME2"
                ds.BitsAllocated = 16
                ds.BitsStored = 16
                ds.HighBit = 15
                ds.PixelRepresentation = 1
                ds.RescaleIntercept = 0
                ds.RescaleSlope = 1
                ds.RescaleType = "HU"
                ds.KVP = 120
                # row r = posterior-ward = ipao j = ny - 1 - r; column c = ipao i
                ds.PixelData = np.ascontiguousarray(hu[:, ::-1].T).astype(np.int16).tobytes()
                ds.save_as(folder / f"CT_{k:03d}.dcm", enforce_file_format=True)
                files += 1
                if s == ref:
                    ref_images.append((sop_uid, float(z_mm[k])))
        n_contours, rois = _write_rtstruct(
            pydicom, tmp / "RS_reference.dcm", name, identity, study_uid, frame_uid,
            ref_series, ref_images, now, ref, outlines)
        files += 1
    return ExportReport(directory=out, n_phases=n_phases, n_slices=nz, rois=rois,
                        n_contours=n_contours, files=files, hu_range=(hu_lo, hu_hi),
                        study_uid=study_uid, frame_of_reference_uid=frame_uid,
                        calibration=calibration_name)


def _write_rtstruct(pydicom, path: Path, name: str, identity: str, study_uid: str,
                    frame_uid: str, ref_series: str, ref_images: list[tuple[str, float]],
                    now, reference_phase: int, outlines: dict[str, list]) -> tuple[int, list[str]]:
    Dataset, Sequence = pydicom.dataset.Dataset, pydicom.sequence.Sequence
    sop_uid = _uid(pydicom, name, identity, "rtstruct")
    ds = Dataset()
    ds.file_meta = _file_meta(pydicom, RT_STRUCTURE_SET_STORAGE, sop_uid)
    ds.SOPClassUID = RT_STRUCTURE_SET_STORAGE
    ds.SOPInstanceUID = sop_uid
    _common(pydicom, ds, name, study_uid, frame_uid, "RTSTRUCT",
            _uid(pydicom, name, identity, "rtstruct-series"), 100, "ipao ROIs", now)
    ds.StructureSetLabel = "ipao"
    ds.StructureSetName = f"{name} reference phase {reference_phase}"
    ds.StructureSetDate = now.strftime("%Y%m%d")
    ds.StructureSetTime = now.strftime("%H%M%S")
    ds.InstanceNumber = 1

    contour_images = Sequence()
    for uid, _ in ref_images:
        item = Dataset()
        item.ReferencedSOPClassUID = CT_IMAGE_STORAGE
        item.ReferencedSOPInstanceUID = uid
        contour_images.append(item)
    series = Dataset()
    series.SeriesInstanceUID = ref_series
    series.ContourImageSequence = contour_images
    study = Dataset()
    study.ReferencedSOPClassUID = "1.2.840.10008.3.1.2.3.1"  # Detached Study Management
    study.ReferencedSOPInstanceUID = study_uid
    study.RTReferencedSeriesSequence = Sequence([series])
    frame = Dataset()
    frame.FrameOfReferenceUID = frame_uid
    frame.RTReferencedStudySequence = Sequence([study])
    ds.ReferencedFrameOfReferenceSequence = Sequence([frame])

    roi_seq, contour_seq, obs_seq = Sequence(), Sequence(), Sequence()
    n_contours = 0
    names = []
    for number, (roi, (label, kind, colour)) in enumerate(EXPORT_ROIS.items(), start=1):
        if not outlines.get(roi):
            continue
        names.append(label)
        item = Dataset()
        item.ROINumber = number
        item.ReferencedFrameOfReferenceUID = frame_uid
        item.ROIName = label
        item.ROIGenerationAlgorithm = "AUTOMATIC"
        roi_seq.append(item)
        obs = Dataset()
        obs.ObservationNumber = number
        obs.ReferencedROINumber = number
        obs.RTROIInterpretedType = kind
        obs.ROIInterpreter = ""
        obs_seq.append(obs)
        contours = Sequence()
        for k, xy in outlines[roi]:
            uid, z = ref_images[k]
            pts = np.stack([xy[:, 0], -xy[:, 1], np.full(len(xy), z)], axis=1)  # DICOM y = -ipao y
            c = Dataset()
            img = Dataset()
            img.ReferencedSOPClassUID = CT_IMAGE_STORAGE
            img.ReferencedSOPInstanceUID = uid
            c.ContourImageSequence = Sequence([img])
            c.ContourGeometricType = "CLOSED_PLANAR"
            c.NumberOfContourPoints = len(pts)
            c.ContourData = [float(f"{v:.4f}") for v in pts.ravel()]
            contours.append(c)
            n_contours += 1
        rc = Dataset()
        rc.ReferencedROINumber = number
        rc.ROIDisplayColor = list(colour)
        rc.ContourSequence = contours
        contour_seq.append(rc)
    ds.StructureSetROISequence = roi_seq
    ds.ROIContourSequence = contour_seq
    ds.RTROIObservationsSequence = obs_seq
    ds.save_as(path, enforce_file_format=True)
    return n_contours, names
