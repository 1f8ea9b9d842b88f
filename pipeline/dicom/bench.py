"""``ipao bench --dicom``: importing a clinical-size 4DCT, stage by stage (issue 25, item 8).

The issue's budget: a 10-phase 4DCT of 512 x 512 x 120 voxels imports in <= 10 min on 2 cores
and <= 6 GB. No such patient ships with ipao, so the benchmark builds one:

1. set-up (not timed against the budget): the phantom (default P101) is built on its own
   grid, and every phase's CT numbers (its density through the inverse HU calibration) are
   interpolated trilinearly onto a clinical grid, ``shape`` voxels of ``pixel_mm`` in-plane
   (a 500 mm field of view at 512 x 0.977 mm) and ``slice_mm`` between slices, centred on the
   phantom, air outside it in-plane and its edge slices repeated beyond it in z; the
   structure set gets the phantom's outlines, each CT slice those of the nearest phantom
   slice. Written with :func:`ipao.dicom.export.write_4dct` into a temporary folder.
2. the import, as ``ipao import`` runs it (:func:`ipao.dicom.spot_import.import_dicom`, the
   packaged import configuration with ``[grid] voxel_size_cm`` = ``voxel_size_cm``, since a
   clinical CT's voxels are not cubes), through the dose matrices, in a fresh process so that
   its peak memory is its own. Reported: wall time of reading, of the ROIs + resampling, of
   each phase's registration, of plan + dose, in total, and the peak resident memory.

Baselines from the same run: ``read_floor_s``, the time to decode every slice's pixel data
once (what any import must do), and the budget; each stage is reported as a ratio to both.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np
from scipy import ndimage

CLINICAL_SHAPE = (512, 512, 120)
BUDGET_S = 600.0
BUDGET_MB = 6144.0


def require_dicom_extra() -> None:
    """One-line error unless pydicom and SimpleITK (the ``dicom`` extra) are installed."""
    from .read import _pydicom
    from .registration import _sitk
    _pydicom()
    _sitk()


def _clinical_slices(phantom, calibration, shape, pixel_mm, slice_mm):
    """``slices(s)`` for :func:`write_4dct` and the clinical grid's origin (mm) and slice
    positions (mm): the phantom's CT numbers interpolated onto the clinical grid."""
    g = phantom.grid
    h = 10.0 * g.voxel_size_cm
    o = 10.0 * np.asarray(g.origin_cm, float)
    centre = o + h * (np.asarray(g.shape) - 1) / 2.0
    nx, ny, nz = shape
    origin = centre - np.array([(nx - 1) * pixel_mm, (ny - 1) * pixel_mm, (nz - 1) * slice_mm]) / 2
    z_mm = origin[2] + slice_mm * np.arange(nz)
    # coarse-grid index coordinates of the clinical voxel centres, axis by axis (the grid is
    # axis-aligned, so trilinear interpolation is three 1-D ones)
    cx = (origin[0] + pixel_mm * np.arange(nx) - o[0]) / h
    cy = (origin[1] + pixel_mm * np.arange(ny) - o[1]) / h
    cz = np.clip((z_mm - o[2]) / h, 0.0, g.shape[2] - 1.0)
    mx, my = np.meshgrid(cx, cy, indexing="ij")

    def slices(s):
        hu = calibration.hu_of_density(phantom.density(s)).astype(np.float32)
        for k in range(nz):
            k0 = int(np.floor(cz[k]))
            k1 = min(k0 + 1, g.shape[2] - 1)
            w = cz[k] - k0
            plane = (1 - w) * hu[:, :, k0] + w * hu[:, :, k1]
            fine = ndimage.map_coordinates(plane, [mx, my], order=1, mode="constant", cval=-1000.0)
            yield np.clip(np.rint(fine), -32768, 32767).astype(np.int16)

    return slices, origin, z_mm, np.rint(cz).astype(int)


def write_clinical_4dct(out_dir: Path, phantom, calibration, shape=CLINICAL_SHAPE,
                        pixel_mm: float = 500.0 / 512, slice_mm: float = 2.5):
    """The synthetic clinical-size 4DCT of the module docstring, written into ``out_dir``."""
    from ..core.store import N_PHASES
    from .contours import mask_contours
    from .export import EXPORT_ROIS, write_4dct

    slices, origin, z_mm, nearest = _clinical_slices(phantom, calibration, shape, pixel_mm,
                                                     slice_mm)
    g = phantom.grid
    h = 10.0 * g.voxel_size_cm
    o = 10.0 * np.asarray(g.origin_cm, float)
    masks = phantom.roi_masks(phantom.reference_phase)
    outlines = {}
    for roi in EXPORT_ROIS:
        if roi not in masks or not masks[roi].any():
            continue
        loops = {kc: [o[:2] + h * lp for lp in mask_contours(masks[roi][:, :, kc])]
                 for kc in np.unique(nearest)}
        outlines[roi] = [(k, xy) for k, kc in enumerate(nearest) for xy in loops[kc]]
    return write_4dct(out_dir, f"{phantom.name}-clinical", "bench", N_PHASES, slices,
                      shape[:2], origin_mm=origin, pixel_mm=pixel_mm, z_mm=z_mm,
                      reference_phase=int(phantom.reference_phase), outlines=outlines,
                      calibration_name=calibration.name)


def read_floor_s(dicom_dir: Path) -> float:
    """Seconds to read and decode every CT slice's pixel data once (pydicom)."""
    import pydicom

    t0 = time.perf_counter()
    for f in sorted(dicom_dir.glob("CT_phase_*/*.dcm")):
        pydicom.dcmread(f).pixel_array.sum()
    return time.perf_counter() - t0


def _import_child(dicom_dir: str, patient_toml: str, out_dir: str, import_toml: str) -> dict:
    """The import in a fresh process: stage times and this process's peak memory."""
    from ..bench import _vm_hwm_mb
    from ..core.blas import pin_blas_threads
    from .spot_import import import_dicom

    pin_blas_threads()
    t0 = time.perf_counter()
    path, report = import_dicom(dicom_dir, patient_toml, out_dir, import_toml=import_toml)
    total = time.perf_counter() - t0
    reg = [q.seconds for q in report.quality if q.phase != report.patient.reference_phase]
    sec = dict(report.seconds)
    # "read + checks" holds the ROIs and the resampling too (they run before the registration)
    return {"total_s": total, "read_s": sec["read + checks"], "registration_s": float(sum(reg)),
            "registration_per_phase_s": reg,
            "rois_resample_s": sec["registration"] - float(sum(reg)),
            "plan_dose_s": sec["plan + dose"], "peak_memory_mb": _vm_hwm_mb(),
            "grid_shape": list(report.grid_shape), "voxel_size_cm": report.voxel_size_cm,
            "n_rows": report.n_rows, "n_spots": report.n_spots, "file_mb": report.file_bytes / 1e6,
            "inverse_consistency": all(np.isfinite(q.inverse_consistency_mean_mm)
                                       for q in report.quality)}


def run_dicom_bench(phantom_name: str = "P101", shape=CLINICAL_SHAPE, voxel_size_cm: float = 0.3,
                    fov_mm: float = 500.0, slice_mm: float = 2.5,
                    workdir: str | Path | None = None, progress=print) -> dict:
    """Build, write and import the clinical-size 4DCT (module docstring); the report dict.

    ``shape`` CT voxels, pixels of ``fov_mm / shape[0]``, slices ``slice_mm`` apart; the
    import resamples to cubes of ``voxel_size_cm``."""
    pixel_mm = fov_mm / shape[0]
    from ..bench import _in_subprocess, machine
    from ..core.config import load_phantom_config
    from ..model.phantom import build_phantom
    from .hu_calibration import load_calibration

    cfg = load_phantom_config(phantom_name)
    cal = load_calibration()
    with tempfile.TemporaryDirectory(prefix="ipao-bench-dicom-", dir=workdir) as tmp:
        tmp = Path(tmp)
        t0 = time.perf_counter()
        ph = build_phantom(cfg)
        progress(f"dicom bench: phantom {cfg.name} built ({time.perf_counter() - t0:.0f} s); "
                 f"writing a {'x'.join(map(str, shape))} x 10-phase 4DCT")
        t1 = time.perf_counter()
        exp = write_clinical_4dct(tmp / "dicom", ph, cal, shape, pixel_mm, slice_mm)
        write_s = time.perf_counter() - t1
        disk_mb = sum(f.stat().st_size for f in (tmp / "dicom").rglob("*")) / 1e6
        del ph
        progress(f"dicom bench: wrote {exp.files} files ({disk_mb:.0f} MB) in {write_s:.0f} s; "
                 "measuring the read floor")
        floor = read_floor_s(tmp / "dicom")
        (tmp / "import.toml").write_text(f"[grid]\nvoxel_size_cm = {voxel_size_cm}\n")
        (tmp / "out").mkdir()
        progress(f"dicom bench: read floor {floor:.0f} s; importing (fresh process)")
        res = _in_subprocess(_import_child, str(tmp / "dicom"), str(cfg.source), str(tmp / "out"),
                             str(tmp / "import.toml"))
    stages = {k: res[k] for k in ("read_s", "rois_resample_s", "registration_s", "plan_dose_s",
                                  "total_s")}
    return {"phantom": cfg.name, "ct_shape": list(shape), "n_phases": 10,
            "ct_voxel_mm": [round(pixel_mm, 4), round(pixel_mm, 4), slice_mm],
            "machine": machine(), "set_up_write_s": write_s, "dicom_mb": disk_mb,
            "read_floor_s": floor, **res,
            "ratio_to_read_floor": {k: v / floor for k, v in stages.items()},
            "ratio_to_budget": {"time": res["total_s"] / BUDGET_S,
                                "memory": res["peak_memory_mb"] / BUDGET_MB},
            "budget": {"seconds": BUDGET_S, "memory_mb": BUDGET_MB}}


def format_dicom_bench(rep: dict) -> str:
    m = rep["machine"]
    shape = "x".join(map(str, rep["ct_shape"]))
    grid = "x".join(map(str, rep["grid_shape"]))
    lines = [f"dicom import of a {shape} x {rep['n_phases']}-phase 4DCT ({rep['dicom_mb']:.0f} MB) "
             f"— {m['cpu']}, {m['cores']} cores",
             f"  resampled to {grid} voxels of {10 * rep['voxel_size_cm']:g} mm; "
             f"{rep['n_rows']} dose rows, {rep['n_spots']} spots; read floor "
             f"{rep['read_floor_s']:.1f} s"]
    for key, label in (("read_s", "read + checks"), ("rois_resample_s", "resample + ROIs + ITV"),
                       ("registration_s", "registration (9 phases)"),
                       ("plan_dose_s", "plan + dose matrices"), ("total_s", "total")):
        lines.append(f"  {label:<26s} {rep[key]:8.1f} s = {rep['ratio_to_read_floor'][key]:6.1f} x "
                     "read floor")
    lines.append(f"  budget: time {100 * rep['ratio_to_budget']['time']:.0f} % of "
                 f"{rep['budget']['seconds']:.0f} s, memory {rep['peak_memory_mb']:.0f} MB = "
                 f"{100 * rep['ratio_to_budget']['memory']:.0f} % of {rep['budget']['memory_mb']:.0f} MB")
    return "\n".join(lines)
