"""Dose-influence matrices of one field against a direct per-voxel evaluation."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp

from ipao.core.errors import ConfigError
from ipao.dose import (
    bortfeld_idd,
    field_dose_influence,
    load_default_beam_model,
    sigma_mcs_cm,
    wepl_at_points,
)
from ipao.dose.influence import DEFAULT_REL_CUTOFF
from ipao.model.geometry import Grid, beam_lateral_axes

#: These tests check pencil-v1's point model against its closed form (v2 is tests/test_engine_v2.py).
V1 = "pencil-v1"


@pytest.fixture(scope="module")
def bm():
    return load_default_beam_model()


@pytest.fixture(scope="module")
def box():
    """A 6 x 8 x 6 cm water box of 0.25 cm voxels; beam at gantry 0 enters at y = +4."""
    grid = Grid((24, 32, 24), 0.25, (-2.875, -3.875, -2.875))
    rsp = np.ones(grid.shape)
    return grid, rsp


def _spots():
    y, z = np.meshgrid([-1.0, 0.0, 1.5], [-0.5, 0.75])
    e = np.array([70.0, 80.0, 90.0])
    n = y.size
    return np.tile(y.ravel(), 3), np.tile(z.ravel(), 3), np.repeat(e, n)


def _direct(points, iso, gantry, sy, sz, se, depth, bm):
    """Per-point, per-spot evaluation straight from the physics functions (no tables)."""
    u, w = beam_lateral_axes(gantry)
    rel = points - np.asarray(iso)
    out = np.zeros((len(points), len(sy)))
    for k in range(len(sy)):
        e = se[k]
        s2 = bm.sigma_air_at(e) ** 2 + sigma_mcs_cm(depth, e) ** 2
        r2 = (rel @ u - sy[k]) ** 2 + (rel @ w - sz[k]) ** 2
        idd = bortfeld_idd(depth, e, bm.sigma_e_at(e))
        out[:, k] = bm.protons_per_mu_at(e) * idd * np.exp(-r2 / (2 * s2)) / (2 * np.pi * s2)
    return out


@pytest.mark.parametrize("gantry", [0.0, 90.0])
def test_matches_direct_evaluation_without_cutoff(bm, box, gantry):
    grid, rsp = box
    pts = grid.centres()
    iso = np.array([0.1, -0.4, 0.2])
    sy, sz, se = _spots()
    d = field_dose_influence(rsp, grid, gantry, iso, sy, sz, se, pts, bm, rel_cutoff=0.0,
                             engine=V1)
    assert isinstance(d, sp.csc_array) and d.dtype == np.float32
    assert d.shape == (len(pts), len(sy))
    # water box: the WEPL is the geometric depth below the entrance face
    if gantry == 0.0:
        depth = (grid.origin_cm[1] + 31.5 * 0.25) - pts[:, 1]
    else:
        depth = (grid.origin_cm[0] + 23.5 * 0.25) - pts[:, 0]
    ref = _direct(pts, iso, gantry, sy, sz, se, depth, bm)
    dense = d.toarray()
    scale = ref.max(axis=0)
    assert np.all(np.abs(dense - ref) <= 2e-3 * scale + 1e-30)
    assert d.has_sorted_indices
    # Gy/MU of the right size: ~1e8 protons x ~2e-9 Gy cm² / (2 pi 0.6² cm²) ~ 0.1 at the peak
    assert 0.01 < dense.max() < 1.0


def test_cutoff_keeps_integral_dose(bm, box):
    grid, rsp = box
    pts = grid.centres()
    sy, sz, se = _spots()
    full = field_dose_influence(rsp, grid, 0.0, [0, 0, 0], sy, sz, se, pts, bm, rel_cutoff=0.0,
                                engine=V1)
    cut = field_dose_influence(rsp, grid, 0.0, [0, 0, 0], sy, sz, se, pts, bm, engine=V1)
    kept = cut.sum(axis=0) / full.sum(axis=0)
    assert np.all(kept >= 0.999), kept.min()
    assert cut.nnz < full.nnz
    # every kept entry equals the full one; every dropped one is below the threshold
    f = full.toarray()
    c = cut.toarray()
    mask = c > 0
    assert np.array_equal(c[mask], f[mask])
    thr = DEFAULT_REL_CUTOFF * f.max(axis=0)
    assert np.all(f[~mask] < np.broadcast_to(thr, f.shape)[~mask])


def test_precomputed_wepl_and_spot_position(bm):
    grid = Grid((30, 30, 20), 0.3, (-4.35, -4.35, -2.85))
    rsp = np.ones(grid.shape)
    rsp[:, 20:, :] = 0.3  # a low-density layer the beam crosses first
    pts = grid.centres()
    gantry = 90.0
    d1, wepl = field_dose_influence(
        rsp, grid, gantry, [0, 0, 0], [1.2], [-0.6], [100.0], pts, bm, return_wepl=True, engine=V1
    )
    assert np.allclose(wepl, wepl_at_points(rsp, grid, gantry, pts))
    d2 = field_dose_influence(
        None, None, gantry, [0, 0, 0], [1.2], [-0.6], [100.0], pts, bm, wepl_cm=wepl, engine=V1
    )
    assert (d1 != d2).nnz == 0
    # the dose centroid lies on the spot axis iso + y u + z w (u = (0, -1, 0) at 90°)
    col = d1.toarray()[:, 0]
    centroid = (pts * col[:, None]).sum(axis=0) / col.sum()
    assert centroid[1] == pytest.approx(-1.2, abs=0.05)
    assert centroid[2] == pytest.approx(-0.6, abs=0.05)


def test_bad_inputs(bm, box):
    grid, rsp = box
    pts = grid.centres()[:10]
    with pytest.raises(ValueError):
        field_dose_influence(rsp, grid, 0.0, [0, 0, 0], [0.0, 1.0], [0.0], [100.0], pts, bm)
    with pytest.raises(ValueError):
        field_dose_influence(None, None, 0.0, [0, 0, 0], [0.0], [0.0], [100.0], pts, bm)
    with pytest.raises(ConfigError):
        field_dose_influence(rsp, grid, 0.0, [0, 0, 0], [0.0], [0.0], [300.0], pts, bm)
    empty = field_dose_influence(rsp, grid, 0.0, [0, 0, 0], [], [], [], pts, bm)
    assert empty.shape == (10, 0)
