"""An outside reader of ipao's DICOM: D98 and D2 of an ROI from an RT Dose and an RT Structure
Set, with pydicom, SimpleITK, matplotlib and numpy only.

It imports nothing from ipao (tests/test_rt_plan.py checks this), so that it checks ipao's
RT Dose, structure set and geometry rather than repeating ipao's own code: the RT Dose is
read with pydicom (pixels x ``DoseGridScaling``, its ``ImagePositionPatient``,
``PixelSpacing`` and ``GridFrameOffsetVector``), resampled (linear) by SimpleITK onto the
reference CT series as SimpleITK reads it, and the ROI is filled from its contours at the CT's
pixel centres (matplotlib's point-in-polygon test, holes by the even-odd rule). ``D_x`` is the
lowest dose of the hottest x % of the ROI's voxels.
"""

from __future__ import annotations

import numpy as np


def roi_dose_at_volumes(rd_path, ct_dir, rs_path, roi_name: str,
                        percents=(98.0, 2.0)) -> tuple[float, ...]:
    """``D_x`` (Gy) for each x of ``percents`` of ROI ``roi_name``."""
    import pydicom
    import SimpleITK as sitk
    from matplotlib.path import Path as PolyPath

    rd = pydicom.dcmread(rd_path)
    dose = rd.pixel_array.astype(np.float64) * float(rd.DoseGridScaling)   # (frames, rows, cols)
    if dose.ndim == 2:
        dose = dose[None]
    img = sitk.GetImageFromArray(dose)
    offsets = [float(v) for v in rd.GridFrameOffsetVector]
    dz = offsets[1] - offsets[0] if len(offsets) > 1 else float(rd.SliceThickness)
    img.SetSpacing((float(rd.PixelSpacing[1]), float(rd.PixelSpacing[0]), dz))
    img.SetOrigin(tuple(float(v) for v in rd.ImagePositionPatient))
    reader = sitk.ImageSeriesReader()
    ct = sitk.ReadImage(reader.GetGDCMSeriesFileNames(str(ct_dir)))
    on_ct = sitk.GetArrayFromImage(sitk.Resample(img, ct, sitk.Transform(), sitk.sitkLinear, 0.0))
    rs = pydicom.dcmread(rs_path)
    number = next(r.ROINumber for r in rs.StructureSetROISequence if r.ROIName == roi_name)
    contours = next(c for c in rs.ROIContourSequence if c.ReferencedROINumber == number)
    nz, ny, nx = on_ct.shape
    ox, oy, oz = ct.GetOrigin()
    sx, sy, sz = ct.GetSpacing()
    cols, rows = np.meshgrid(ox + sx * np.arange(nx), oy + sy * np.arange(ny))
    centres = np.stack([cols.ravel(), rows.ravel()], axis=1)
    mask = np.zeros(on_ct.shape, bool)
    for c in getattr(contours, "ContourSequence", []):
        pts = np.asarray(c.ContourData, float).reshape(-1, 3)
        k = int(round((pts[0, 2] - oz) / sz))
        if 0 <= k < nz:
            mask[k] ^= PolyPath(pts[:, :2]).contains_points(centres).reshape(ny, nx)
    d = np.sort(on_ct[mask])[::-1]
    if d.size == 0:
        return tuple(float("nan") for _ in percents)
    return tuple(float(d[max(int(np.ceil(x / 100.0 * d.size)) - 1, 0)]) for x in percents)
