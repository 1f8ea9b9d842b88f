"""Deformable registration of the reference phase to every phase (SimpleITK demons, or B-spline).

The dose engine needs, per phase ``s``, the *pull map*: where the tissue of each reference-
phase voxel sits in phase ``s``. A registration with the reference phase as the fixed image
and phase ``s`` as the moving one gives exactly that: its displacement field ``u_s`` lives on
the reference grid and maps a reference point ``x`` to ``x + u_s(x)`` in phase ``s``
(ITK's transforms map fixed-image points to moving-image points).

Method (``[registration]`` of the import TOML, :class:`RegistrationConfig`): symmetric-forces
demons (Thirion's demons with the symmetric gradient of Vercauteren et al.; SimpleITK's
``FastSymmetricForcesDemonsRegistrationFilter``), on the CT numbers clipped to
``intensity_window_hu``, multi-resolution over ``shrink_factors`` with ``iterations`` per
level; every update is smoothed by a Gaussian of ``update_smoothing_mm`` (fluid-like
regularisation) and the displacement field by one of ``smoothing_mm`` (elastic). The field of
a coarse level, resampled, starts the next. The default window clips the lung to -600 HU:
lung density changes with the breathing (mass is conserved as the lung expands), and demons
would read those HU changes as motion; the lung's edges, vessels, the tumour and the
diaphragm drive the registration instead. The defaults were chosen on the tiny phantom's
export (tests/test_dicom.py: mean error 0.8 mm, 95th percentile 1.2 mm inside the ITV at the
largest motion, 4 mm voxels); with ``smoothing_mm = 4`` and no update smoothing the tumour's
motion was underestimated by ~20 %.

Sliding lungs (``sliding_lungs = true``, :func:`lung_region`, :func:`_sliding`): the lung
slides along the chest wall and the mediastinum, which one smooth field cannot follow: the
fluid smoothing drags the chest wall along with the lung. With the option the inside of the
lungs (tumour included) and the outside are registered apart, each image seeing the other side
as a constant (soft tissue at the window's top for the lungs' registration, lung at its bottom
for the rest), and the two fields are joined at the reference phase's lung boundary; twice
the time. The lungs are found in each phase's CT (below ``lung_threshold_hu``, not the air
around the body, holes filled slice by slice), not taken from the contours, which exist on
the reference phase only.

Clinical grids (:func:`registration_domain`). A grid above ``max_voxels`` (1 million) is
cropped to the body's bounding box + ``crop_margin_mm``, and if the box is still larger the
finest level is left out: the field of the finest level whose shrunk box fits is resampled
trilinearly onto the import grid. Measured reason: importing a 512 x 512 x 120, 10-phase 4DCT
resampled to 3 mm (167 x 167 x 100 voxels; ``ipao bench --dicom``) spent most of its time in
demons at full resolution, and the finest level is ~3/4 of a registration's time (on tiny:
6.1 of 8.2 s; the per-iteration Gaussian smoothing of a 3-vector field with kernels of the
update's 16 mm). Without it tiny's error inside the ITV (all phases pooled, mean / p95) goes
from 0.75 / 1.29 mm to 0.90 / 1.83 mm, ~4x faster. Registering instead on voxels enlarged by
a non-integer factor (images resampled, field upsampled) was tried and rejected: the field
changed erratically with the factor (tiny, phase 5: ITV error 0.57 mm at 1.2x, 4.4 mm at
1.46x, with folds), as did shrink factors (8, 4, 2) (2.8 mm). P101 (120 x 87 x 93 = 0.97
million voxels) stays below the limit and is registered whole.

Quality reported per phase (:class:`RegistrationQuality`), inside the body:

* residual: RMS HU difference between the reference and phase ``s`` before and after warping
  phase ``s`` by the field;
* inverse consistency (``inverse_consistency = true``): phase ``s`` is registered back to the
  reference independently, giving ``v_s``, and ``|u_s(x) + v_s(x + u_s(x))|`` (mean, 95th
  percentile and max, mm) measures how far the two are from being each other's inverse; where
  it is large is named by the ROI holding most of the voxels at or above its 95th percentile
  (each voxel counted in the first of :data:`IC_REGIONS` that contains it, else 'elsewhere in
  the body') and that ROI's share of them;
* the range of the Jacobian determinant of ``x -> x + u_s(x)`` (a value <= 0 is a fold).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np
from scipy import ndimage

from ..core.config import check
from ..core.errors import IpaoError


def _sitk():
    try:
        import SimpleITK as sitk
    except ImportError:  # pragma: no cover - the dependency is declared
        raise IpaoError("the registration needs SimpleITK: pip install 'ipao[dicom]'") from None
    return sitk


#: Where a large inverse-consistency error is reported, in this order of precedence.
IC_REGIONS = ("CTV", "heart", "esophagus", "right lung", "left lung")
#: The parameters each method uses (the others are recorded as not used).
METHOD_PARAMETERS = {
    "demons": ("shrink_factors", "iterations", "smoothing_mm", "update_smoothing_mm"),
    "bspline": ("shrink_factors", "iterations", "bspline_spacing_mm", "sampling_fraction"),
}


@dataclass(frozen=True)
class RegistrationConfig:
    """The ``[registration]`` table of the import TOML."""

    method: str = field(default="demons", metadata=check(choices=("demons", "bspline")))
    shrink_factors: tuple[int, ...] = field(default=(4, 2, 1), metadata=check(1, 16))
    iterations: tuple[int, ...] = field(default=(80, 60, 40), metadata=check(1, 2000))
    smoothing_mm: float = field(default=3.0, metadata=check(0.0, 50.0))
    update_smoothing_mm: float = field(default=16.0, metadata=check(0.0, 100.0))
    intensity_window_hu: tuple[float, ...] = field(default=(-600.0, 100.0),
                                                  metadata=check(-2000.0, 5000.0))
    inverse_consistency: bool = True
    # register inside the lungs and outside them separately and join the fields at the
    # reference phase's lung boundary (lets the lung slide along the chest wall; twice the time)
    sliding_lungs: bool = False
    lung_threshold_hu: float = field(default=-350.0, metadata=check(-1000.0, 0.0))
    # bspline: control-point spacing of the finest grid, mm; optimiser iterations per level
    bspline_spacing_mm: float = field(default=20.0, metadata=check(2.0, 200.0))
    sampling_fraction: float = field(default=0.25, metadata=check(0.01, 1.0))
    # a grid above max_voxels is cropped to the body (+ crop_margin_mm) and, if still above,
    # registered down to the finest level that fits, the field upsampled (module docstring)
    max_voxels: int = field(default=1_000_000, metadata=check(1000, 10**9))
    crop_margin_mm: float = field(default=20.0, metadata=check(0.0, 200.0))

    def used_parameters(self) -> dict:
        """The parameters of the method actually used (and the shared ones), for provenance:
        a demons registration records no B-spline parameters and vice versa."""
        own = {k for ks in METHOD_PARAMETERS.values() for k in ks} - set(METHOD_PARAMETERS[self.method])
        if not self.sliding_lungs:
            own.add("lung_threshold_hu")
        return {k: v for k, v in vars(self).items() if k not in own}

    def validate(self) -> str | None:
        if len(self.shrink_factors) != len(self.iterations) or not self.shrink_factors:
            return "shrink_factors and iterations must have the same, non-zero length"
        if list(self.shrink_factors) != sorted(self.shrink_factors, reverse=True):
            return "shrink_factors must not increase (coarse to fine)"
        if len(self.intensity_window_hu) != 2 or self.intensity_window_hu[0] >= self.intensity_window_hu[1]:
            return "intensity_window_hu: expected [low, high] with low < high"
        return None


@dataclass
class RegistrationQuality:
    phase: int
    residual_before_hu: float
    residual_after_hu: float
    inverse_consistency_mean_mm: float
    inverse_consistency_max_mm: float
    jacobian_min: float
    jacobian_max: float
    seconds: float
    voxel_mm: float = 0.0          # the registration's voxel (the import grid's unless coarsened)
    box_voxels: int = 0            # voxels of the registration's box on the import grid
    inverse_consistency_p95_mm: float = float("nan")
    inverse_consistency_p95_region: str = ""   # the ROI holding most voxels >= the p95
    inverse_consistency_p95_share: float = 0.0  # its share of those voxels, 0-1
    forward_seconds: float = 0.0       # wall time of the forward registration alone, s
    forward_cpu_seconds: float = 0.0   # CPU time of this process during it (all threads), s

    def line(self) -> str:
        ic = ("" if not np.isfinite(self.inverse_consistency_mean_mm) else
              f", inverse consistency {self.inverse_consistency_mean_mm:.2f} mean / "
              f"{self.inverse_consistency_p95_mm:.2f} p95 / "
              f"{self.inverse_consistency_max_mm:.2f} mm max"
              + (f" (p95 and above: {100 * self.inverse_consistency_p95_share:.0f} % in "
                 f"{self.inverse_consistency_p95_region})"
                 if self.inverse_consistency_p95_region else ""))
        return (f"phase {self.phase}: residual {self.residual_before_hu:.1f} -> "
                f"{self.residual_after_hu:.1f} HU RMS{ic}, det J {self.jacobian_min:.3f}.."
                f"{self.jacobian_max:.3f} ({self.seconds:.1f} s"
                + (f", on {self.voxel_mm:.2f} mm voxels" if self.voxel_mm else "") + ")")


def _image(sitk, volume: np.ndarray, spacing_mm, origin_mm):
    """A SimpleITK image of an ipao-axes array [x, y, z] (ITK's arrays are [z, y, x])."""
    img = sitk.GetImageFromArray(np.ascontiguousarray(np.asarray(volume, np.float32).transpose(2, 1, 0)))
    img.SetSpacing([float(v) for v in spacing_mm])
    img.SetOrigin([float(v) for v in origin_mm])
    return img


def _field_array(sitk, field_img) -> np.ndarray:
    """ITK displacement field -> (nx, ny, nz, 3) mm on ipao's axes."""
    return sitk.GetArrayFromImage(field_img).transpose(2, 1, 0, 3).astype(np.float64)


def _field_image(sitk, u_mm: np.ndarray, like):
    img = sitk.GetImageFromArray(np.ascontiguousarray(u_mm.transpose(2, 1, 0, 3)), isVector=True)
    img.CopyInformation(like)
    return sitk.Cast(img, sitk.sitkVectorFloat64)


def _demons(sitk, fixed, moving, cfg: RegistrationConfig):
    field_img = None
    for shrink, iters in zip(cfg.shrink_factors, cfg.iterations, strict=True):
        if shrink > 1:
            sigma = [0.5 * shrink * s for s in fixed.GetSpacing()]
            f = sitk.Shrink(sitk.SmoothingRecursiveGaussian(fixed, sigma), [shrink] * 3)
            m = sitk.Shrink(sitk.SmoothingRecursiveGaussian(moving, sigma), [shrink] * 3)
        else:
            f, m = fixed, moving
        if field_img is None:
            init = sitk.Image(f.GetSize(), sitk.sitkVectorFloat64, 3)
            init.CopyInformation(f)
        else:
            init = sitk.Resample(field_img, f, sitk.Transform(), sitk.sitkLinear,
                                 0.0, sitk.sitkVectorFloat64)
        demons = sitk.FastSymmetricForcesDemonsRegistrationFilter()
        demons.SetNumberOfIterations(int(iters))
        demons.SetSmoothDisplacementField(cfg.smoothing_mm > 0)
        # ITK takes the standard deviation in voxels of the level's image
        demons.SetStandardDeviations(max(cfg.smoothing_mm / min(f.GetSpacing()), 1e-3))
        demons.SetUseImageSpacing(True)
        if cfg.update_smoothing_mm > 0:  # fluid-like: the update is smoothed too
            demons.SetSmoothUpdateField(True)
            demons.SetUpdateFieldStandardDeviations(cfg.update_smoothing_mm / min(f.GetSpacing()))
        field_img = demons.Execute(f, m, init)
    if field_img.GetSize() != fixed.GetSize():
        field_img = sitk.Resample(field_img, fixed, sitk.Transform(), sitk.sitkLinear, 0.0,
                                  sitk.sitkVectorFloat64)
    return field_img


def _bspline(sitk, fixed, moving, cfg: RegistrationConfig):
    size_mm = [sz * sp for sz, sp in zip(fixed.GetSize(), fixed.GetSpacing(), strict=True)]
    mesh = [max(1, int(round(L / cfg.bspline_spacing_mm))) for L in size_mm]
    tx = sitk.BSplineTransformInitializer(fixed, mesh, order=3)
    reg = sitk.ImageRegistrationMethod()
    reg.SetMetricAsMeanSquares()
    reg.SetMetricSamplingStrategy(reg.RANDOM)
    reg.SetMetricSamplingPercentage(cfg.sampling_fraction, seed=1)
    reg.SetInterpolator(sitk.sitkLinear)
    reg.SetOptimizerAsLBFGSB(gradientConvergenceTolerance=1e-6,
                             numberOfIterations=int(max(cfg.iterations)),
                             maximumNumberOfCorrections=7, maximumNumberOfFunctionEvaluations=4000)
    reg.SetShrinkFactorsPerLevel([int(f) for f in cfg.shrink_factors])
    reg.SetSmoothingSigmasPerLevel([0.5 * (f - 1) for f in cfg.shrink_factors])
    reg.SmoothingSigmasAreSpecifiedInPhysicalUnitsOff()
    reg.SetInitialTransform(tx, inPlace=True)
    reg.Execute(fixed, moving)
    to_field = sitk.TransformToDisplacementFieldFilter()
    to_field.SetReferenceImage(fixed)
    to_field.SetOutputPixelType(sitk.sitkVectorFloat64)
    return to_field.Execute(tx)


def _register(sitk, fixed, moving, cfg: RegistrationConfig):
    return (_bspline if cfg.method == "bspline" else _demons)(sitk, fixed, moving, cfg)


def lung_region(hu: np.ndarray, threshold_hu: float) -> np.ndarray:
    """The lungs of a CT, tumour included: below ``threshold_hu``, not connected to the air
    around the body, holes filled slice by slice (a tumour in the lung is a hole of it), parts
    under 5 % of the largest left out (gas in the bowel)."""
    low = hu < threshold_hu
    lab, n = ndimage.label(low)
    if n == 0:
        return low
    # the air around the body touches the grid's edge
    edge = np.unique(np.concatenate([lab[[0, -1]].ravel(), lab[:, [0, -1]].ravel(),
                                     lab[:, :, [0, -1]].ravel()]))
    sizes = ndimage.sum_labels(low, lab, index=np.arange(1, n + 1))
    sizes[edge[edge > 0] - 1] = 0
    keep = np.flatnonzero(sizes >= 0.05 * max(sizes.max(), 1)) + 1
    lung = np.isin(lab, keep) & (sizes.max() > 0)
    for k in range(lung.shape[2]):
        lung[:, :, k] = ndimage.binary_fill_holes(lung[:, :, k])
    return lung


def _sliding(sitk, fixed_hu, moving_hu, spacing_mm, origin_mm, cfg: RegistrationConfig):
    """Displacement field (mm, ipao axes) of a registration inside the lungs and one outside
    them, joined at the fixed image's lung boundary: each side sees the other as a constant
    (soft tissue for the lung's registration, lung for the rest), so neither drags the other
    across the sliding interface through the smoothing."""
    lo, hi = cfg.intensity_window_hu
    f = np.clip(fixed_hu, lo, hi)
    m = np.clip(moving_hu, lo, hi)
    lf = lung_region(fixed_hu, cfg.lung_threshold_hu)
    lm = lung_region(moving_hu, cfg.lung_threshold_hu)
    inside = [_image(sitk, np.where(mask, v, hi), spacing_mm, origin_mm)
              for v, mask in ((f, lf), (m, lm))]
    outside = [_image(sitk, np.where(mask, lo, v), spacing_mm, origin_mm)
               for v, mask in ((f, lf), (m, lm))]
    u_in = _field_array(sitk, _register(sitk, *inside, cfg))
    u_out = _field_array(sitk, _register(sitk, *outside, cfg))
    return np.where(lf[..., None], u_in, u_out)


def sample_field(u: np.ndarray, index_coords: np.ndarray) -> np.ndarray:
    """Trilinear samples (n, 3) of a vector field ``u`` (nx, ny, nz, 3) at continuous voxel-
    index coordinates (n, 3); outside the grid the nearest edge value."""
    c = np.asarray(index_coords, float).T
    return np.stack([ndimage.map_coordinates(u[..., d], c, order=1, mode="nearest")
                     for d in range(3)], axis=1)


def registration_domain(shape, spacing_mm, body: np.ndarray, cfg: RegistrationConfig
                        ) -> tuple[tuple[slice, ...], int]:
    """Where and how finely the registration runs: the index box (slices) of the import grid
    and the finest shrink factor of ``cfg.shrink_factors`` it goes down to (1: the box itself).

    A grid of at most ``cfg.max_voxels`` is registered whole, on every level. A larger one is
    cropped to the bounding box of the body grown by ``cfg.crop_margin_mm`` (a clinical field
    of view is mostly air, and only the body's voxels become dose rows); if the box still has
    more voxels, the registration stops at the finest level whose shrunk box has at most
    ``max_voxels`` (the coarsest level when none has), and that level's field is resampled
    trilinearly onto the import grid."""
    n = int(np.prod(shape))
    full = tuple(slice(0, int(k)) for k in shape)
    finest = min(cfg.shrink_factors)
    if n <= cfg.max_voxels or not body.any():
        return full, int(finest)
    margin = np.ceil(cfg.crop_margin_mm / np.asarray(spacing_mm, float)).astype(int)
    idx = np.nonzero(body)
    box = tuple(slice(max(int(i.min()) - m, 0), min(int(i.max()) + 1 + m, int(k)))
                for i, m, k in zip(idx, margin, shape, strict=True))
    n_box = int(np.prod([b.stop - b.start for b in box]))
    fits = [f for f in cfg.shrink_factors if n_box / f ** 3 <= cfg.max_voxels]
    return box, int(min(fits) if fits else max(cfg.shrink_factors))


def _levels(cfg: RegistrationConfig, finest: int) -> RegistrationConfig:
    """``cfg`` without the levels finer than shrink factor ``finest``."""
    keep = [(f, i) for f, i in zip(cfg.shrink_factors, cfg.iterations, strict=True) if f >= finest]
    return replace(cfg, shrink_factors=tuple(f for f, _ in keep),
                   iterations=tuple(i for _, i in keep))


def large_error_region(err: np.ndarray, region_of: np.ndarray, names: list[str]
                       ) -> tuple[float, str, float]:
    """95th percentile of ``err`` (per body voxel), the region holding most of the voxels at
    or above it and that region's share of them. ``region_of``: each voxel's index in
    ``names``."""
    p95 = float(np.percentile(err, 95))
    top = region_of[err >= p95]
    counts = np.bincount(top, minlength=len(names))
    k = int(np.argmax(counts))
    return p95, names[k], float(counts[k] / max(top.size, 1))


def register_phases(hu: list[np.ndarray], spacing_cm, origin_cm, reference_phase: int,
                    body: np.ndarray, cfg: RegistrationConfig, progress=None,
                    rois: dict[str, np.ndarray] | None = None, phases=None
                    ) -> tuple[list[np.ndarray], list[np.ndarray | None], list[RegistrationQuality]]:
    """Register the reference phase to every phase.

    ``rois`` (ipao names -> masks on the grid, optional) name where the inverse-consistency
    error is large (:data:`IC_REGIONS`, module docstring). ``phases`` (optional): register
    only these phases (a probe's subset, :mod:`ipao.dicom.registration_compare`); the others
    get None as both fields and no quality entry.

    Returns ``(forward, backward, quality)``: per phase the displacement field (nx, ny, nz, 3)
    in cm on the reference grid (reference -> phase ``s``; zeros for the reference phase), the
    independent backward field (phase ``s`` -> reference, on the same grid; None unless
    ``cfg.inverse_consistency``) and the quality numbers. The registration runs on
    :func:`registration_domain`; outside its box the fields take the box's edge values, and
    the quality numbers are computed on the whole import grid, inside the body.
    """
    import time

    sitk = _sitk()
    lo, hi = cfg.intensity_window_hu
    sp_mm = np.asarray(spacing_cm, float) * 10.0
    o_mm = np.asarray(origin_cm, float) * 10.0
    shape = hu[reference_phase].shape
    box, finest = registration_domain(shape, sp_mm, body, cfg)
    run_cfg = _levels(cfg, finest)
    start = np.array([b.start for b in box])
    pad = [(b.start, int(k) - b.stop) for b, k in zip(box, shape, strict=True)]
    imgs = [_image(sitk, np.clip(v[box], lo, hi), sp_mm, o_mm + start * sp_mm) for v in hu]
    reg_voxel_mm = float(sp_mm.max() * finest)
    n_box = int(np.prod([b.stop - b.start for b in box]))
    full_like = _image(sitk, np.zeros(shape, np.float32), sp_mm, o_mm)

    def field(fixed, moving):
        if cfg.sliding_lungs:
            a, b = (hu[next(i for i, im in enumerate(imgs) if im is which)][box]
                    for which in (fixed, moving))
            u = _sliding(sitk, a, b, sp_mm, o_mm + start * sp_mm, run_cfg)
        else:
            u = _field_array(sitk, _register(sitk, fixed, moving, run_cfg))
        return np.pad(u, [*pad, (0, 0)], mode="edge") if any(p != (0, 0) for p in pad) else u

    idx = np.stack(np.meshgrid(*[np.arange(n, dtype=float) for n in shape], indexing="ij"), axis=-1)
    ref_clip = np.clip(hu[reference_phase], lo, hi)
    regions = [r for r in IC_REGIONS if rois and r in rois]
    names = [f"'{r}'" for r in regions] + ["the body outside them"]
    region_of = np.full(int(body.sum()), len(regions), np.int64)
    for k in reversed(range(len(regions))):  # the first region listed wins
        region_of[rois[regions[k]][body]] = k
    wanted = set(range(len(imgs)) if phases is None else (int(p) for p in phases))
    forward, backward, quality = [], [], []
    for s, img in enumerate(imgs):
        t0 = time.perf_counter()
        if s != reference_phase and s not in wanted:
            forward.append(None)
            backward.append(None)
            continue
        if s == reference_phase:
            forward.append(np.zeros((*shape, 3)))
            backward.append(np.zeros((*shape, 3)) if cfg.inverse_consistency else None)
            quality.append(RegistrationQuality(s, 0.0, 0.0, 0.0 if cfg.inverse_consistency
                                               else float("nan"), 0.0 if cfg.inverse_consistency
                                               else float("nan"), 1.0, 1.0, 0.0,
                                               reg_voxel_mm, n_box))
            continue
        c0 = time.process_time()
        u_mm = field(imgs[reference_phase], img)
        t_fwd, c_fwd = time.perf_counter() - t0, time.process_time() - c0
        mov = np.clip(hu[s], lo, hi)
        warped = ndimage.map_coordinates(mov, (idx + u_mm / sp_mm).reshape(-1, 3).T, order=1,
                                         mode="nearest").reshape(shape)
        before = float(np.sqrt(np.mean((mov - ref_clip)[body] ** 2)))
        after = float(np.sqrt(np.mean((warped - ref_clip)[body] ** 2)))
        f_img = _field_image(sitk, u_mm, full_like)
        jac = sitk.GetArrayFromImage(sitk.DisplacementFieldJacobianDeterminant(f_img)).transpose(2, 1, 0)
        ic_mean = ic_max = float("nan")
        v_cm = None
        if cfg.inverse_consistency:
            v_mm = field(img, imgs[reference_phase])
            pts = idx[body] + u_mm[body] / sp_mm
            err = np.linalg.norm(u_mm[body] + sample_field(v_mm, pts), axis=1)
            ic_mean, ic_max = float(err.mean()), float(err.max())
            p95, where, share = large_error_region(err, region_of, names)
            v_cm = v_mm / 10.0
        forward.append(u_mm / 10.0)
        backward.append(v_cm)
        quality.append(RegistrationQuality(s, before, after, ic_mean, ic_max,
                                           float(jac[body].min()), float(jac[body].max()),
                                           time.perf_counter() - t0, reg_voxel_mm, n_box,
                                           forward_seconds=t_fwd, forward_cpu_seconds=c_fwd))
        if cfg.inverse_consistency:
            q = quality[-1]
            q.inverse_consistency_p95_mm = p95
            q.inverse_consistency_p95_region = where
            q.inverse_consistency_p95_share = share
        if progress is not None:
            progress(quality[-1])
    return forward, backward, quality
