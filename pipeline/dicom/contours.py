"""Planar contours of voxel masks, and masks of planar contours (even-odd rule).

:func:`mask_contours` traces the outline of a 2-D boolean mask along the pixel edges (crack
following): every edge between a pixel inside and one outside is used exactly once, oriented
with the inside on its left, and the edges are linked into closed loops (outer outlines turn
counter-clockwise, holes clockwise; at a vertex where two inside pixels touch only at a corner
the loop turns left, so such pixels get separate loops). Collinear vertices are dropped.
Because the loops run along pixel edges, filling them again at the pixel centres by the
even-odd rule (:func:`fill_contours`, what DICOM RT structure sets mean by several contours
on one slice) gives back the mask exactly: export and import of an ROI lose no voxel.

Coordinates are continuous pixel-index coordinates: pixel ``(i, j)`` covers
``[i - 0.5, i + 0.5] x [j - 0.5, j + 0.5]``.
"""

from __future__ import annotations

import numpy as np
from matplotlib.path import Path as _MplPath

# the four edge kinds of a pixel (i, j) as (start corner, end corner) offsets, corners (a, b)
# standing for (a - 0.5, b - 0.5): bottom (+x), right (+y), top (-x), left (-y)
_EDGES = (((0, 0), (1, 0), (0, -1)), ((1, 0), (1, 1), (1, 0)),
          ((1, 1), (0, 1), (0, 1)), ((0, 1), (0, 0), (-1, 0)))


def mask_contours(mask: np.ndarray) -> list[np.ndarray]:
    """Closed outlines of a 2-D boolean mask, each an ``(n, 2)`` float array of vertices in
    pixel-index coordinates (the last vertex is not repeated)."""
    m = np.asarray(mask, bool)
    if m.ndim != 2:
        raise ValueError("mask_contours needs a 2-D mask")
    pad = np.pad(m, 1)
    starts, ends = [], []
    ii, jj = np.nonzero(m)
    for (s, e, (di, dj)) in _EDGES:
        nb = pad[ii + 1 + di, jj + 1 + dj]
        sel = ~nb
        starts.append(np.stack([ii[sel] + s[0], jj[sel] + s[1]], axis=1))
        ends.append(np.stack([ii[sel] + e[0], jj[sel] + e[1]], axis=1))
    if not starts or sum(len(s) for s in starts) == 0:
        return []
    start = np.concatenate(starts)
    end = np.concatenate(ends)
    out_edges: dict[tuple[int, int], list[int]] = {}
    for k, (a, b) in enumerate(start.tolist()):
        out_edges.setdefault((a, b), []).append(k)
    used = np.zeros(len(start), bool)
    loops = []
    for k0 in range(len(start)):
        if used[k0]:
            continue
        loop = []
        k = k0
        while not used[k]:
            used[k] = True
            loop.append(start[k])
            v = (int(end[k, 0]), int(end[k, 1]))
            cand = [c for c in out_edges[v] if not used[c]]
            if not cand:
                break
            if len(cand) > 1:  # two loops touch at this corner: turn left
                d_in = end[k] - start[k]
                left = np.array([-d_in[1], d_in[0]])
                cand.sort(key=lambda c: -int(np.dot(end[c] - start[c], left)))
            k = cand[0]
        loops.append(_drop_collinear(np.asarray(loop, float) - 0.5))
    return loops


def _drop_collinear(p: np.ndarray) -> np.ndarray:
    prev = np.roll(p, 1, axis=0)
    nxt = np.roll(p, -1, axis=0)
    cross = (p[:, 0] - prev[:, 0]) * (nxt[:, 1] - p[:, 1]) - (p[:, 1] - prev[:, 1]) * (nxt[:, 0] - p[:, 0])
    return p[np.abs(cross) > 1e-12]


#: A pixel centre closer than this to a contour's edge (pixels) lies on the contour.
ON_CONTOUR_TOL_PX = 1e-3


def fill_contours(contours: list[np.ndarray], shape: tuple[int, int], lines=()) -> np.ndarray:
    """Boolean mask of ``shape`` whose pixel centres lie inside the contours by the even-odd
    rule (a pixel inside two contours, e.g. a hole drawn as its own contour, is outside), or on
    any of them. Contours are ``(n, 2)`` vertex arrays in pixel-index coordinates, n >= 3.

    A centre *on* a contour belongs to the structure, whether the contour is an outline or a
    hole's: tools that trace masks through the boundary pixels' centres (rt-utils with
    OpenCV, for outlines and holes alike) would otherwise lose every boundary pixel, which on
    a 6 mm grid took 44 % of a 2.2 cm CTV (tests/test_dicom_synthetic.py). Contours along
    pixel edges (ipao's own, :func:`mask_contours`) pass through no centre, so their fill is
    unchanged. ``lines``: contours without area (1-2 points, or collinear), which count only
    as the centres they pass through."""
    out = np.zeros(shape, bool)
    edge = np.zeros(shape, bool)
    for c in lines:
        _mark_centres_on(np.asarray(c, float).reshape(-1, 2), edge)
    for c in contours:
        c = np.asarray(c, float)
        lo = np.maximum(np.floor(c.min(axis=0)).astype(int), 0)
        hi = np.minimum(np.ceil(c.max(axis=0)).astype(int) + 1, shape)
        if np.any(hi <= lo):
            continue
        gi, gj = np.meshgrid(np.arange(lo[0], hi[0]), np.arange(lo[1], hi[1]), indexing="ij")
        pts = np.stack([gi.ravel(), gj.ravel()], axis=1).astype(float)
        inside = _MplPath(c, closed=False).contains_points(pts).reshape(gi.shape)
        out[lo[0]:hi[0], lo[1]:hi[1]] ^= inside
        _mark_centres_on(c, edge)
    return out | edge


def _mark_centres_on(c: np.ndarray, edge: np.ndarray) -> None:
    """Set ``edge`` at the pixel centres (integer coordinates) within
    :data:`ON_CONTOUR_TOL_PX` of the closed polygon ``c``'s edges: the lattice points near each
    edge, from samples every half pixel along it, tested by their distance to it."""
    if len(c) == 1:   # a single point: the centre it sits on, if any
        cand = np.rint(c).astype(np.int64)
        hit = cand[(np.hypot(*(cand - c).T) <= ON_CONTOUR_TOL_PX)
                   & np.all((cand >= 0) & (cand < np.asarray(edge.shape)), axis=1)]
        edge[hit[:, 0], hit[:, 1]] = True
        return
    a = c
    b = np.roll(c, -1, axis=0)
    d = b - a
    length = np.hypot(d[:, 0], d[:, 1])
    for k in np.flatnonzero(length > 0):
        n = int(np.ceil(2.0 * length[k])) + 1
        t = np.linspace(0.0, 1.0, n)
        cand = np.unique(np.rint(a[k] + t[:, None] * d[k]).astype(np.int64), axis=0)
        rel = cand - a[k]
        u = np.clip(rel @ d[k] / length[k] ** 2, 0.0, 1.0)
        dist = np.hypot(*(rel - u[:, None] * d[k]).T)
        hit = cand[(dist <= ON_CONTOUR_TOL_PX)
                   & (cand[:, 0] >= 0) & (cand[:, 0] < edge.shape[0])
                   & (cand[:, 1] >= 0) & (cand[:, 1] < edge.shape[1])]
        edge[hit[:, 0], hit[:, 1]] = True


def polygon_area(c: np.ndarray) -> float:
    """Signed area of a closed polygon (positive counter-clockwise)."""
    c = np.asarray(c, float)
    x, y = c[:, 0], c[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))
