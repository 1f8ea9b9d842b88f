"""Water-equivalent path length (WEPL) along parallel beams through an RSP grid.

Method: the RSP grid is resampled (trilinear, ``scipy.ndimage.map_coordinates`` order 1) onto a
beam-aligned lattice ``X = a u + b w + t d`` (``d`` the beam direction, ``u``, ``w`` the BEV
axes, all from :mod:`ipao.model.geometry`) with spacing ``step_cm`` (default: the voxel size), the
lattice anchored at the centre of voxel (0, 0, 0) so that for gantry angles that are multiples
of 90° the samples fall on voxel centres. The samples are integrated along ``t`` with the
trapezoid rule from a plane in front of the grid, which gives WEPL(a, b, t) on the lattice; it
is then interpolated trilinearly at the requested points. Outside the grid RSP is 0 (vacuum;
air would add ~1e-3 cm per cm). With trilinear resampling the half-voxel in front of the first
voxel centre contributes exactly half a voxel of that voxel's RSP, as a step function would.

Only the part of the lattice laterally covering the points (plus one sample) and up to the
deepest point is built, in slabs, so memory stays at a few tens of MB for clinical grids.

:func:`beam_lattice` returns the lattice itself (:class:`BeamLattice`: the cumulative WEPL,
optionally the resampled RSP and other per-voxel maps, and the points' lattice coordinates),
which the engine ``pencil-v2`` integrates further (:mod:`ipao.dose.fermi_eyges`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.ndimage import map_coordinates

from ..model.geometry import Grid, beam_direction, beam_lateral_axes

_SLAB_SAMPLES = 2_000_000  # lattice samples resampled per map_coordinates call


def _grid_corners(grid: Grid) -> np.ndarray:
    h = grid.voxel_size_cm
    lo = np.asarray(grid.origin_cm, dtype=float) - 0.5 * h
    hi = lo + h * np.asarray(grid.shape, dtype=float)
    return np.array(
        [[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])]
    )


@dataclass(frozen=True, eq=False)
class BeamLattice:
    """A field's beam-aligned lattice over some points (see the module docstring).

    Sample ``(i, j, m)`` of the arrays sits at ``o + h ((lo0 + i) u + (lo1 + j) w + (lo2 + m) d)``
    with ``o`` the centre of voxel (0, 0, 0); depth index ``m`` runs along the beam from a plane
    in front of the grid.

    Attributes
    ----------
    cum : ndarray, float32, shape (na, nb, nt)
        WEPL from the first sample of each ray (trapezoid rule), cm.
    samples : tuple of ndarray, float32, shape (na, nb, nt)
        The resampled maps asked for (``keep``), in order.
    q : ndarray, shape (n, 3)
        The points' continuous lattice indices into the arrays.
    lo : ndarray of int, shape (3,)
        Lattice index of sample (0, 0, 0).
    step_cm : float
        Lattice spacing ``h``, cm.
    basis : ndarray, shape (3, 3)
        Rows ``u``, ``w``, ``d``.
    anchor : ndarray, shape (3,)
        ``basis @ o``.
    """

    cum: np.ndarray
    samples: tuple
    q: np.ndarray
    lo: np.ndarray
    step_cm: float
    basis: np.ndarray
    anchor: np.ndarray

    def index_of(self, points_cm: np.ndarray) -> np.ndarray:
        """Continuous lattice indices (into the arrays) of positions, cm, shape (n, 3)."""
        p = np.asarray(points_cm, dtype=float).reshape(-1, 3)
        return (p @ self.basis.T - self.anchor) / self.step_cm - self.lo


def beam_lattice(
    rsp: np.ndarray,
    grid: Grid,
    gantry_deg: float,
    points_cm: np.ndarray,
    step_cm: float | None = None,
    keep: tuple = (),
) -> BeamLattice:
    """The beam-aligned lattice of :func:`wepl_at_points`, with the cumulative WEPL.

    Parameters
    ----------
    rsp, grid, gantry_deg, points_cm, step_cm
        As :func:`wepl_at_points` (``points_cm`` must not be empty).
    keep : tuple of ndarray or None, each shape ``grid.shape``
        Per-voxel maps to resample onto the lattice as well (trilinear, 0 outside the grid);
        ``None`` stands for ``rsp`` itself.

    Returns
    -------
    BeamLattice
    """
    rsp = np.asarray(rsp)
    if rsp.shape != tuple(grid.shape):
        raise ValueError(f"rsp shape {rsp.shape} does not match grid shape {grid.shape}")
    pts = np.asarray(points_cm, dtype=float).reshape(-1, 3)
    h = float(step_cm or grid.voxel_size_cm)
    d = beam_direction(gantry_deg)
    u, w = beam_lateral_axes(gantry_deg)
    basis = np.stack([u, w, d])  # rows: lattice axes
    o = np.asarray(grid.origin_cm, dtype=float)
    anchor = basis @ o  # lattice passes through the centre of voxel (0, 0, 0)

    # point coordinates on the lattice (continuous sample index)
    q = (pts @ basis.T - anchor) / h  # (n, 3)
    corners_q = (_grid_corners(grid) @ basis.T - anchor) / h
    lo = np.floor(q.min(axis=0)).astype(int) - 1
    hi = np.ceil(q.max(axis=0)).astype(int) + 1
    # depth: start in front of the grid (RSP 0 there), stop just past the deepest point
    lo[2] = int(np.floor(corners_q[:, 2].min())) - 1
    hi[2] = max(hi[2], lo[2] + 1)
    # lateral: no need to go beyond the grid either side
    for ax in (0, 1):
        lo[ax] = max(lo[ax], int(np.floor(corners_q[:, ax].min())) - 1)
        hi[ax] = min(hi[ax], int(np.ceil(corners_q[:, ax].max())) + 1)
        hi[ax] = max(hi[ax], lo[ax] + 1)
    na, nb, nt = (hi - lo + 1).tolist()

    ia = lo[0] + np.arange(na)
    ib = lo[1] + np.arange(nb)
    it = lo[2] + np.arange(nt)
    # lattice sample (a, b, t) sits at o + h (a u + b w + t d), i.e. at voxel-index coordinates
    # (h / voxel size) (a u + b w + t d)
    scale = h / grid.voxel_size_cm
    cum = np.empty((na, nb, nt), dtype=np.float32)
    rsp_f = np.ascontiguousarray(rsp, dtype=np.float32)
    kept = [rsp_f if m is None else np.ascontiguousarray(m, dtype=np.float32) for m in keep]
    for m in kept:
        if m.shape != tuple(grid.shape):
            raise ValueError(f"map shape {m.shape} does not match grid shape {grid.shape}")
    out_kept = [np.empty((na, nb, nt), dtype=np.float32) for _ in kept]
    rows = max(1, _SLAB_SAMPLES // (nb * nt))
    part_b = scale * ib[None, :, None] * w[:, None, None]  # (3, nb, 1)
    part_t = scale * it[None, None, :] * d[:, None, None]  # (3, 1, nt)
    part_bt = part_b + part_t  # (3, nb, nt)
    for a0 in range(0, na, rows):
        a_idx = ia[a0 : a0 + rows]
        coords = (
            part_bt[:, None, :, :] + (scale * a_idx)[None, :, None, None] * u[:, None, None, None]
        )
        samples = map_coordinates(
            rsp_f, coords, order=1, mode="grid-constant", cval=0.0, prefilter=False
        )
        c = np.cumsum(samples, axis=2, dtype=np.float64)
        # trapezoid from the first sample: sum_{j<=m} r_j - (r_0 + r_m)/2
        c -= 0.5 * (samples[:, :, :1] + samples)
        cum[a0 : a0 + len(a_idx)] = (c * h).astype(np.float32)
        for m, dst in zip(kept, out_kept, strict=True):
            dst[a0 : a0 + len(a_idx)] = samples if m is rsp_f else map_coordinates(
                m, coords, order=1, mode="grid-constant", cval=0.0, prefilter=False)
    return BeamLattice(cum=cum, samples=tuple(out_kept), q=q - lo, lo=lo, step_cm=h,
                       basis=basis, anchor=anchor)


def wepl_at_points(
    rsp: np.ndarray,
    grid: Grid,
    gantry_deg: float,
    points_cm: np.ndarray,
    step_cm: float | None = None,
) -> np.ndarray:
    """Water-equivalent depth of points along a parallel beam.

    Parameters
    ----------
    rsp : ndarray, shape ``grid.shape``
        Relative stopping power per voxel (water = 1).
    grid : Grid
        Geometry of ``rsp``.
    gantry_deg : float
        Gantry angle, degrees (beam direction from :func:`ipao.geometry.beam_direction`).
    points_cm : ndarray, shape (n, 3)
        Positions in patient coordinates, cm.
    step_cm : float, optional
        Spacing of the beam-aligned lattice, cm (default: the voxel size).

    Returns
    -------
    ndarray, shape (n,)
        WEPL from outside the grid along the beam up to each point, cm (g/cm² of water).
    """
    rsp = np.asarray(rsp)
    if rsp.shape != tuple(grid.shape):
        raise ValueError(f"rsp shape {rsp.shape} does not match grid shape {grid.shape}")
    pts = np.asarray(points_cm, dtype=float).reshape(-1, 3)
    if len(pts) == 0:
        return np.zeros(0)
    lat = beam_lattice(rsp, grid, gantry_deg, pts, step_cm)
    return lattice_wepl(lat)


def lattice_wepl(lat: BeamLattice) -> np.ndarray:
    """WEPL (cm) at the lattice's points, trilinear in its cumulative WEPL."""
    out = map_coordinates(lat.cum, lat.q.T, order=1, mode="nearest", prefilter=False)
    return out.astype(np.float64)
