"""Voxel grid and beam geometry shared by the phantoms, the dose engine and the pictures.

Axes: index ``[i, j, k]`` of a grid array is the voxel centred at
``origin_cm + (i, j, k) * voxel_size_cm``; axis 0 = x (patient right -> left), axis 1 = y
(posterior -> anterior), axis 2 = z (inferior -> superior). See docs/architecture.md.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Grid:
    """A regular grid of cubic voxels.

    Parameters
    ----------
    shape : tuple of int
        ``(nx, ny, nz)`` number of voxels per axis.
    voxel_size_cm : float
        Edge length of a voxel, cm.
    origin_cm : tuple of float
        Position of the centre of voxel ``(0, 0, 0)``, cm.
    """

    shape: tuple[int, int, int]
    voxel_size_cm: float
    origin_cm: tuple[float, float, float]

    @property
    def n_voxels(self) -> int:
        return int(np.prod(self.shape))

    @property
    def voxel_volume_cm3(self) -> float:
        return float(self.voxel_size_cm) ** 3

    def axis_cm(self, axis: int) -> np.ndarray:
        """Voxel-centre coordinates along one axis, cm, shape ``(shape[axis],)``."""
        return self.origin_cm[axis] + self.voxel_size_cm * np.arange(self.shape[axis])

    def centres(self, flat_index: np.ndarray | None = None) -> np.ndarray:
        """Voxel-centre positions, cm, shape ``(n, 3)``, for all voxels or the given flat indices."""
        if flat_index is None:
            flat_index = np.arange(self.n_voxels)
        ijk = np.stack(np.unravel_index(np.asarray(flat_index), self.shape), axis=1)
        return np.asarray(self.origin_cm) + self.voxel_size_cm * ijk

    def to_index_coords(self, points_cm: np.ndarray) -> np.ndarray:
        """Continuous voxel-index coordinates of positions, shape ``(n, 3)``."""
        return (np.asarray(points_cm, dtype=float) - np.asarray(self.origin_cm)) / self.voxel_size_cm


def beam_direction(gantry_deg: float) -> np.ndarray:
    """Unit vector along which a coplanar beam travels, shape ``(3,)``.

    Gantry 0 enters from anterior, 90 from the patient's left, 180 from posterior, 270 from the
    patient's right (patient supine).
    """
    th = np.deg2rad(gantry_deg)
    return np.array([-np.sin(th), -np.cos(th), 0.0])


def beam_lateral_axes(gantry_deg: float) -> tuple[np.ndarray, np.ndarray]:
    """Beam's-eye-view axes ``(u, w)``: spot coordinate y (fast scan) along u, z along w."""
    th = np.deg2rad(gantry_deg)
    return np.array([np.cos(th), -np.sin(th), 0.0]), np.array([0.0, 0.0, 1.0])


def box_indices(grid: Grid, centre: np.ndarray, reach_cm: float) -> np.ndarray:
    """Flat grid indices of the voxels within a cube of half-width ``reach_cm`` about centre."""
    h = grid.voxel_size_cm
    o = np.asarray(grid.origin_cm)
    lo = np.clip(np.floor((centre - reach_cm - o) / h).astype(int), 0, grid.shape)
    hi = np.clip(np.ceil((centre + reach_cm - o) / h).astype(int) + 1, 0, grid.shape)
    ijk = np.meshgrid(*[np.arange(lo[d], hi[d]) for d in range(3)], indexing="ij")
    return np.ravel_multi_index([g.ravel() for g in ijk], grid.shape)
