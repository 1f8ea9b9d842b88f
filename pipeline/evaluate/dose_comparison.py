"""Two dose distributions of one spot or plan compared: depth dose, range, width, gamma.

The numerics of ``ipao validate-dose`` (docs/method.md §4.3), plain functions on arrays on
ipao's grid (``dose[i, j, k]`` at voxel centre ``origin + h (i, j, k)``), cm and Gy:

* :class:`BeamFrame`: every voxel's depth along a parallel beam, measured from the grid's
  most upstream corner plane, and its beam's-eye-view offsets from a spot's central axis;
* :func:`integrated_depth_dose` (laterally integrated, Gy cm² per MU, in slabs one voxel thick)
  and :func:`central_axis_dose` (trilinear along the spot axis);
* :func:`r80` (distal 80 % point, linear between samples, flags a curve with two separate
  parts above 80 %), :func:`gaussian_sigma` (a Gaussian fitted to a lateral profile);
* :func:`gamma_index` (3-D gamma, global normalisation to the reference's maximum, a low-dose
  threshold, the evaluated dose interpolated trilinearly on a sub-voxel search grid);
* :func:`surface_depth` and :func:`depth_ratio` (a dose ratio by depth inside a structure).

Sampling: an analytical engine gives point doses at voxel centres, a Monte Carlo engine voxel
means. A Gaussian of width sigma averaged over voxels of width h is wider by h²/12 in quadrature
(+1.0 % at sigma = 6 mm, h = 3 mm), and its depth dose is averaged over the slab: this floor is
part of every comparison on a 3 mm grid and is not corrected here.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..model.geometry import Grid, beam_direction, beam_lateral_axes


def axis_origins(grid: Grid, gantry_deg: float, isocentre_cm, spot_y_cm, spot_z_cm) -> np.ndarray:
    """Where spots' central axes cross the plane through the grid's most upstream corner
    (depth 0 of :class:`BeamFrame`), (n, 3) cm."""
    d = beam_direction(gantry_deg)
    u, w = beam_lateral_axes(gantry_deg)
    iso = np.asarray(isocentre_cm, float)
    h = float(grid.voxel_size_cm)
    lo = np.asarray(grid.origin_cm, float) - 0.5 * h
    hi = lo + h * np.asarray(grid.shape, float)
    corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])
                        for z in (lo[2], hi[2])])
    start = float(np.min((corners - iso) @ d))
    y = np.asarray(spot_y_cm, float).reshape(-1, 1)
    z = np.asarray(spot_z_cm, float).reshape(-1, 1)
    return iso + y * u + z * w + start * d


@dataclass(frozen=True)
class BeamFrame:
    """Depth and lateral coordinates of a grid's voxel centres for one spot's central axis.

    ``depth_cm`` is the distance along the beam from the plane through the grid's most upstream
    corner (for a beam along a grid axis: from the entry face); ``u_cm`` and ``w_cm`` are the
    BEV offsets (ipao's ``u(theta)`` and ``w``) from the spot axis, all shaped like the grid."""

    grid: Grid
    gantry_deg: float
    axis_origin_cm: np.ndarray   # where the axis crosses the depth-0 plane
    direction: np.ndarray
    depth_cm: np.ndarray
    u_cm: np.ndarray
    w_cm: np.ndarray

    @classmethod
    def of(cls, grid: Grid, gantry_deg: float, isocentre_cm, spot_y_cm: float,
           spot_z_cm: float) -> BeamFrame:
        d = beam_direction(gantry_deg)
        u, w = beam_lateral_axes(gantry_deg)
        axis0 = axis_origins(grid, gantry_deg, isocentre_cm, [spot_y_cm], [spot_z_cm])[0]
        rel = grid.centres().reshape(*grid.shape, 3) - axis0
        return cls(grid=grid, gantry_deg=float(gantry_deg), axis_origin_cm=axis0, direction=d,
                   depth_cm=rel @ d, u_cm=rel @ u, w_cm=rel @ w)

    @property
    def n_slabs(self) -> int:
        return int(np.ceil(self.depth_cm.max() / self.grid.voxel_size_cm))

    def slab_index(self) -> np.ndarray:
        """Each voxel's depth slab (one voxel thick), shaped like the grid."""
        return np.floor(self.depth_cm / self.grid.voxel_size_cm).astype(np.int64)

    def slab_depths(self) -> np.ndarray:
        """Depths of the slab centres, cm."""
        return (np.arange(self.n_slabs) + 0.5) * self.grid.voxel_size_cm

    def axis_points(self, depths_cm) -> np.ndarray:
        """Points on the spot's central axis at the given depths, (n, 3) cm."""
        t = np.asarray(depths_cm, float).reshape(-1, 1)
        return self.axis_origin_cm + t * self.direction


def integrated_depth_dose(dose: np.ndarray, frame: BeamFrame) -> np.ndarray:
    """Laterally integrated depth dose: the dose of each one-voxel slab times its voxels' area,
    per slab thickness (Gy cm² for Gy), at :meth:`BeamFrame.slab_depths`."""
    h = float(frame.grid.voxel_size_cm)
    k = frame.slab_index().ravel()
    ok = (k >= 0) & (k < frame.n_slabs)
    return np.bincount(k[ok], weights=np.asarray(dose, float).ravel()[ok],
                       minlength=frame.n_slabs) * h * h


def sample_trilinear(volume: np.ndarray, grid: Grid, points_cm: np.ndarray) -> np.ndarray:
    """``volume`` at points (trilinear between voxel centres, the outer half voxel taking the
    nearest centre's value; 0 beyond the grid)."""
    from scipy.ndimage import map_coordinates

    idx = grid.to_index_coords(np.asarray(points_cm, float).reshape(-1, 3))
    out = map_coordinates(np.asarray(volume, float), idx.T, order=1, mode="nearest")
    beyond = np.any((idx < -0.5) | (idx > np.asarray(grid.shape) - 0.5), axis=1)
    return np.where(beyond, 0.0, out)


def central_axis_dose(dose: np.ndarray, frame: BeamFrame) -> np.ndarray:
    """The dose on the spot's central axis at the slab depths (trilinear)."""
    return sample_trilinear(dose, frame.grid, frame.axis_points(frame.slab_depths()))


@dataclass(frozen=True)
class RangeResult:
    """Distal 80 % point of a depth-dose curve: depth (cm, nan when undefined), the peak's
    depth and value, and whether the curve has more than one separate part above 80 %."""

    r80_cm: float
    peak_depth_cm: float
    peak: float
    double_peak: bool


def r80(depth_cm, dose) -> RangeResult:
    """Distal depth where ``dose`` falls to 80 % of its maximum (linear interpolation between
    the last sample at or above 80 % beyond the maximum and the next one)."""
    x = np.asarray(depth_cm, float)
    y = np.asarray(dose, float)
    if y.size == 0 or not np.any(y > 0):
        return RangeResult(np.nan, np.nan, 0.0, False)
    i = int(np.argmax(y))
    peak = float(y[i])
    level = 0.8 * peak
    above = y >= level
    parts = int(np.count_nonzero(np.diff(above.astype(np.int8)) == 1) + int(above[0]))
    j = i
    while j + 1 < y.size and y[j + 1] >= level:
        j += 1
    if j + 1 >= y.size:
        return RangeResult(np.nan, float(x[i]), peak, parts > 1)
    f = (y[j] - level) / (y[j] - y[j + 1])
    return RangeResult(float(x[j] + f * (x[j + 1] - x[j])), float(x[i]), peak, parts > 1)


def lateral_profiles(dose: np.ndarray, frame: BeamFrame, slab: int):
    """The dose of one slab binned on the two BEV lateral axes (integrated over the other):
    ``(u centres, profile_u, w centres, profile_w)``, bins one voxel wide centred on the axis."""
    h = float(frame.grid.voxel_size_cm)
    sel = frame.slab_index() == slab
    d = np.asarray(dose, float)[sel]
    out = []
    for c in (frame.u_cm[sel], frame.w_cm[sel]):
        b = np.floor(c / h + 0.5).astype(np.int64)
        if b.size == 0:
            out += [np.zeros(0), np.zeros(0)]
            continue
        lo = int(b.min())
        prof = np.bincount(b - lo, weights=d)
        out += [(np.arange(prof.size) + lo) * h, prof]
    return tuple(out)


def gaussian_sigma(x, profile, window_sigmas: float = 3.0) -> float:
    """Sigma (cm) of a Gaussian fitted (amplitude, centre, sigma) to a lateral profile, on the
    points within ``window_sigmas`` of the profile's second-moment sigma around its centroid
    (so the nuclear halo's tail and far noise do not drive it); nan without a profile."""
    from scipy.optimize import curve_fit

    x = np.asarray(x, float)
    p = np.asarray(profile, float)
    if p.size < 3 or not np.any(p > 0):
        return float("nan")
    pos = np.clip(p, 0.0, None)
    m = float(np.sum(x * pos) / pos.sum())
    s = float(np.sqrt(max(np.sum(pos * (x - m) ** 2) / pos.sum(), 1e-8)))
    win = np.abs(x - m) <= window_sigmas * s
    if np.count_nonzero(win) < 3:
        return s

    def model(t, a, mu, sig):
        return a * np.exp(-0.5 * ((t - mu) / sig) ** 2)

    try:
        (a, mu, sig), _ = curve_fit(model, x[win], p[win], p0=(p.max(), m, s), maxfev=2000)
    except (RuntimeError, ValueError):
        return s
    return float(abs(sig))


def gamma_index(reference: np.ndarray, evaluated: np.ndarray, voxel_cm: float,
                dose_percent: float, dta_cm: float, cutoff: float = 0.10,
                max_gamma: float = 1.0, steps_per_dta: int = 10,
                mask: np.ndarray | None = None) -> np.ndarray:
    """Global 3-D gamma of ``evaluated`` against ``reference`` (same grid).

    For every reference voxel at or above ``cutoff`` times the reference's maximum (and in
    ``mask`` when given): ``min over r of sqrt(|r|²/dta² + (E(x + r) - R(x))² / dD²)`` with
    ``dD = dose_percent / 100 * max(R)``, ``E`` the evaluated dose interpolated trilinearly,
    ``r`` on a cubic search grid of step ``dta / steps_per_dta`` within ``max_gamma * dta``.
    Values up to ``max_gamma`` are exact on that search grid; a larger value is the minimum
    within the search radius, an upper bound of a gamma that is above ``max_gamma`` either
    way. Offsets are visited nearest first and a voxel stops being searched once no farther
    offset can lower its value. Returns gamma at the selected voxels (1-D, C order)."""
    from scipy.ndimage import map_coordinates

    ref = np.asarray(reference, float)
    ev = np.asarray(evaluated, float)
    if ref.shape != ev.shape:
        raise ValueError("reference and evaluated dose must be on the same grid")
    rmax = float(ref.max())
    if rmax <= 0:
        return np.zeros(0)
    sel = ref >= cutoff * rmax
    if mask is not None:
        sel &= np.asarray(mask, bool)
    idx = np.argwhere(sel).astype(float)
    r0 = ref[sel]
    dd = dose_percent / 100.0 * rmax
    step = dta_cm / steps_per_dta / voxel_cm                  # in voxels
    n = int(np.ceil(max_gamma * steps_per_dta))
    g = np.arange(-n, n + 1) * step
    off = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
    dist2 = np.sum(off**2, axis=1) * (voxel_cm / dta_cm) ** 2  # (|r| / dta)^2
    keep = dist2 <= max_gamma**2 + 1e-12
    off, dist2 = off[keep], dist2[keep]
    order = np.argsort(dist2, kind="stable")
    off, dist2 = off[order], dist2[order]
    best = np.full(r0.size, np.inf)
    active = np.arange(r0.size)
    for o, d2 in zip(off, dist2, strict=True):
        if active.size == 0:
            break
        # points whose best cannot be beaten at this distance or beyond are settled
        active = active[best[active] > d2]
        if active.size == 0:
            break
        e = map_coordinates(ev, (idx[active] + o).T, order=1, mode="nearest")
        val = d2 + ((e - r0[active]) / dd) ** 2
        better = val < best[active]
        best[active[better]] = val[better]
    return np.sqrt(best)


def gamma_pass_rate(reference: np.ndarray, evaluated: np.ndarray, voxel_cm: float,
                    dose_percent: float, dta_mm: float, cutoff: float = 0.10,
                    mask: np.ndarray | None = None) -> float:
    """Percentage of the evaluated voxels (:func:`gamma_index`) with gamma <= 1."""
    g = gamma_index(reference, evaluated, voxel_cm, dose_percent, dta_mm / 10.0, cutoff,
                    mask=mask)
    return float(100.0 * np.mean(g <= 1.0)) if g.size else float("nan")


#: depth bins inside the CTV surface, mm (the last one open)
DEPTH_BINS_MM = (0.0, 3.0, 6.0, 9.0, np.inf)


def surface_depth(mask: np.ndarray, voxel_cm: float) -> np.ndarray:
    """Depth of each voxel of ``mask`` below its surface, cm: the distance from the voxel's
    centre to the nearest centre outside, less half a voxel (the surface lies between the two);
    nan outside the mask."""
    from scipy.ndimage import distance_transform_edt

    m = np.asarray(mask, bool)
    d = distance_transform_edt(m, sampling=voxel_cm) - 0.5 * voxel_cm
    return np.where(m, d, np.nan)


def depth_ratio(numerator: np.ndarray, denominator: np.ndarray, mask: np.ndarray,
                voxel_cm: float, bins_mm=DEPTH_BINS_MM) -> list[dict]:
    """``sum(numerator) / sum(denominator)`` over the voxels of ``mask`` in each depth bin
    below its surface (:func:`surface_depth`), with the bin's voxel count."""
    depth_mm = 10.0 * surface_depth(mask, voxel_cm)
    m = np.asarray(mask, bool)
    num = np.asarray(numerator, float)[m]
    den = np.asarray(denominator, float)[m]
    dep = depth_mm[m]
    rows = []
    for lo, hi in zip(bins_mm[:-1], bins_mm[1:], strict=True):
        sel = (dep >= lo) & (dep < hi)
        s = float(den[sel].sum())
        rows.append({"depth_lo_mm": float(lo), "depth_hi_mm": float(hi),
                     "voxels": int(sel.sum()),
                     "ratio": float(num[sel].sum() / s) if s > 0 else float("nan")})
    return rows
