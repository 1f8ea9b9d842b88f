"""A dose on ipao's grid as DICOM RT Dose (SOP Class 1.2.840.10008.5.1.4.1.1.481.2).

One multi-frame image, a frame per axial slice of the grid (bottom to top, ``GridFrameOffsetVector``
from the first), rows posterior-ward as in the 4DCT (:mod:`ipao.dicom.export`: row r of a frame
holds ipao's ``j = ny - 1 - r``), unsigned 32-bit pixels times ``DoseGridScaling`` = Gy;
``DoseUnits`` GY, ``DoseType`` PHYSICAL, ``DoseSummationType`` PLAN, referencing its RT Ion
Plan. ipao computes dose on the rows of its dose matrices (the ROIs' voxels on the reference
phase); every other voxel is 0.
"""

from __future__ import annotations

import datetime

import numpy as np

from .rt_plan import DicomContext, common_module, ds_value, file_meta

RT_DOSE_STORAGE = "1.2.840.10008.5.1.4.1.1.481.2"
RT_ION_PLAN_STORAGE = "1.2.840.10008.5.1.4.1.1.481.8"
PIXEL_MAX = 2**32 - 1


def build_rt_dose(dose_gy: np.ndarray, origin_cm, voxel_size_cm: float, ctx: DicomContext,
                  plan_uid: str, sop_uid: str, series_uid: str, description: str = "",
                  now: datetime.datetime | None = None):
    """The RT Dose dataset of ``dose_gy`` (nx, ny, nz) on ipao's grid (``origin_cm``: centre
    of voxel (0, 0, 0), ipao cm) that references the RT Ion Plan ``plan_uid``."""
    from .rt_plan import _pydicom

    pydicom = _pydicom()
    Dataset, Sequence = pydicom.dataset.Dataset, pydicom.sequence.Sequence
    now = now or datetime.datetime.now(datetime.UTC)
    d = np.asarray(dose_gy, np.float64)
    nx, ny, nz = d.shape
    h = 10.0 * float(voxel_size_cm)
    o = 10.0 * np.asarray(origin_cm, float)
    dmax = float(d.max()) if d.size else 0.0
    scale = dmax / PIXEL_MAX if dmax > 0 else 1.0
    # the scaling as written (a decimal string) is the one the pixels are divided by
    scale = float(ds_value(scale))
    pix = np.rint(np.clip(d, 0.0, None) / scale)
    pix = np.minimum(pix, PIXEL_MAX).astype(np.uint32)
    ds = Dataset()
    ds.file_meta = file_meta(RT_DOSE_STORAGE, sop_uid)
    ds.SOPClassUID = RT_DOSE_STORAGE
    ds.SOPInstanceUID = sop_uid
    common_module(ds, ctx, "RTDOSE", series_uid, 300, description or "ipao dose", now)
    ds.InstanceNumber = 1
    ds.ContentDate = now.strftime("%Y%m%d")
    ds.ContentTime = now.strftime("%H%M%S")
    # Image Plane / Image Pixel / Multi-frame
    ds.ImagePositionPatient = [ds_value(o[0]), ds_value(-(o[1] + (ny - 1) * h)), ds_value(o[2])]
    ds.ImageOrientationPatient = [1, 0, 0, 0, 1, 0]
    ds.PixelSpacing = [ds_value(h), ds_value(h)]
    ds.SliceThickness = ds_value(h)
    ds.Rows = ny
    ds.Columns = nx
    ds.NumberOfFrames = nz
    ds.FrameIncrementPointer = pydicom.tag.Tag("GridFrameOffsetVector")
    ds.GridFrameOffsetVector = [ds_value(h * k) for k in range(nz)]
    ds.SamplesPerPixel = 1
    ds.PhotometricInterpretation = "MONOCHROME2"
    ds.BitsAllocated = 32
    ds.BitsStored = 32
    ds.HighBit = 31
    ds.PixelRepresentation = 0
    # RT Dose
    ds.DoseUnits = "GY"
    ds.DoseType = "PHYSICAL"
    ds.DoseSummationType = "PLAN"
    ds.DoseGridScaling = ds_value(scale)
    ds.TissueHeterogeneityCorrection = "IMAGE"
    ref = Dataset()
    ref.ReferencedSOPClassUID = RT_ION_PLAN_STORAGE
    ref.ReferencedSOPInstanceUID = plan_uid
    ds.ReferencedRTPlanSequence = Sequence([ref])
    # frames bottom to top; in a frame row r = ipao j = ny-1-r, column c = ipao i
    frames = np.ascontiguousarray(np.transpose(pix[:, ::-1, :], (2, 1, 0)))
    ds.PixelData = frames.astype("<u4").tobytes()
    return ds


def read_rt_dose_gy(path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(dose (nx, ny, nz) Gy on ipao's axes, ipao origin cm of voxel (0, 0, 0), spacing cm)
    of an RT Dose written by :func:`build_rt_dose` (axial, rows posterior-ward)."""
    from .rt_plan import _pydicom

    ds = _pydicom().dcmread(path)
    arr = ds.pixel_array.astype(np.float64) * float(ds.DoseGridScaling)
    if arr.ndim == 2:
        arr = arr[None]
    d = np.transpose(arr, (2, 1, 0))[:, ::-1, :]
    h = float(ds.PixelSpacing[0])
    ny = int(ds.Rows)
    pos = [float(v) for v in ds.ImagePositionPatient]
    origin = np.array([pos[0], -(pos[1]) - (ny - 1) * h, pos[2]]) / 10.0
    dz = np.diff([float(v) for v in ds.GridFrameOffsetVector])
    return d, origin, np.array([h, h, dz[0] if dz.size else h]) / 10.0
