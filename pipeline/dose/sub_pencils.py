"""The quadrature of the fine sub-pencils (engines ``pencil-v2-fine``, ``pencil-v2-fine-halo``;
results/notes/sub-pencils-expectation.md).

A spot's Gaussian fluence in air (variance ``sigma_air^2`` per lateral axis) is written as a sum
of narrow Gaussian sub-pencils on a square grid of axes:

* spacing ``d = c sigma_air`` and intrinsic width ``sigma_sub = d`` (a sum of Gaussians as wide
  as their spacing is smooth: the ripple is ``~2 exp(-2 pi^2)``, 5e-9);
* the axes' offsets carry the rest of the variance, ``s^2 = sigma_air^2 - d^2``: the weights are
  the 2-D Gaussian of variance ``s^2`` at the nodes within ``radius s`` of the spot's axis,
  normalised to sum 1, and the nodes are then scaled by ``sqrt(s^2 / m2)`` (``m2 = sum w x^2``,
  the same along both axes by the grid's symmetry) so that the offsets' second moment is ``s^2``
  exactly: the sum has the single beam's integral and its variance ``sigma_air^2`` in air.

The narrower the sub-pencils (``c`` smaller), the closer the sum is to "every ray of the air
fluence with its own water-equivalent path"; ``c`` is chosen by the convergence of the plan dose
between two refinements (results/notes/sub-pencils.md), not by agreement with Monte Carlo.
"""

from __future__ import annotations

import math

import numpy as np

#: Nodes are kept within this many ``s`` of the spot's axis (0.22 % of a 2-D Gaussian beyond).
FINE_GRID_RADIUS = 3.5
#: A sub-pencil is evaluated out to where its Gaussian is this fraction of its centre value
#: (the 2-D Gaussian's mass beyond is exactly this), the kept part divided by ``1 - eps``.
FINE_EPS = 1e-3


def fine_grid(spacing: float, radius: float = FINE_GRID_RADIUS
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """Sub-pencil axes of a unit spot (``sigma_air = 1``) at spacing ``spacing`` (= ``c``).

    Returns
    -------
    dy, dz : ndarray
        Offsets of the axes in units of ``sigma_air``.
    weight : ndarray
        Weights, summing to 1.
    sub_var : float
        Each sub-pencil's variance in air in units of ``sigma_air^2`` (``c^2``); with the
        offsets' second moment ``1 - c^2`` per axis, exactly.
    """
    c = float(spacing)
    if not 0.0 < c < 1.0:
        raise ValueError(f"fine sub-pencil spacing must be in (0, 1) sigma_air, got {c}")
    s2 = 1.0 - c * c
    rmax = radius * math.sqrt(s2)
    n = int(math.ceil(rmax / c))
    x = c * np.arange(-n, n + 1, dtype=float)
    gy, gz = np.meshgrid(x, x, indexing="ij")
    r2 = gy**2 + gz**2
    keep = r2 <= rmax * rmax * (1.0 + 1e-12)
    gy, gz, r2 = gy[keep], gz[keep], r2[keep]
    w = np.exp(-r2 / (2.0 * s2))
    w /= w.sum()
    m2 = float(np.sum(w * gy * gy))
    scale = math.sqrt(s2 / m2)
    return gy * scale, gz * scale, w, c * c
