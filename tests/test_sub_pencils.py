"""Fine sub-pencils (engines ``pencil-v2-fine``, ``pencil-v2-fine-halo``; issue 35 item 2):
the quadrature's moments, the sum against the single beam in water, conservation in a layered
box, and that each sub-pencil follows its own axis at a lateral lung/tissue interface."""

from __future__ import annotations

import numpy as np
import pytest

from ipao.core.errors import ConfigError
from ipao.dose import field_dose_influence, load_default_beam_model
from ipao.dose.engine import ENGINES, engine_options
from ipao.dose.sub_pencils import fine_grid
from ipao.model.geometry import Grid

H = 0.3
FINE = engine_options("pencil-v2-fine")
V2 = engine_options("pencil-v2")


@pytest.fixture(scope="module")
def bm():
    return load_default_beam_model()


@pytest.mark.parametrize("c", [0.5, 0.35, 0.25])
def test_weights_sum_to_one_and_second_moment_is_sigma_air_squared(c):
    dy, dz, w, sub_var = fine_grid(c)
    assert sub_var == pytest.approx(c * c, rel=1e-15)
    assert w.sum() == pytest.approx(1.0, abs=1e-13)
    assert np.all(w > 0)
    # first moments vanish, second moments plus the sub-pencil's own variance = sigma_air^2
    assert abs(np.sum(w * dy)) < 1e-13 and abs(np.sum(w * dz)) < 1e-13
    assert np.sum(w * dy * dy) + sub_var == pytest.approx(1.0, abs=1e-13)
    assert np.sum(w * dz * dz) + sub_var == pytest.approx(1.0, abs=1e-13)
    assert abs(np.sum(w * dy * dz)) < 1e-13
    # the spacing is c sigma_air (nodes scaled by < 1 % to make the moment exact: the 3.5 s
    # truncation takes 0.2 % of the mass from the tail)
    steps = np.diff(np.unique(np.round(dy, 12)))
    assert steps == pytest.approx(np.full(steps.size, c), rel=1e-2)


def test_sum_of_sub_pencils_in_air_is_the_spot_gaussian():
    # the air fluence: sum of sub-pencil Gaussians against the unit 2-D Gaussian
    dy, dz, w, v = fine_grid(0.5)
    x = np.linspace(-3.5, 3.5, 71)
    gy, gz = np.meshgrid(x, x, indexing="ij")
    s = sum(wj * np.exp(-((gy - a) ** 2 + (gz - b) ** 2) / (2 * v)) / (2 * np.pi * v)
            for a, b, wj in zip(dy, dz, w, strict=True))
    g = np.exp(-(gy**2 + gz**2) / 2) / (2 * np.pi)
    assert np.abs(s - g).max() < 0.01 * g.max()      # measured 0.6 % (the 3.5 s truncation)
    assert s.sum() * (x[1] - x[0]) ** 2 == pytest.approx(1.0, abs=1e-3)


def test_engine_names_and_options():
    assert {"pencil-v2-fine", "pencil-v2-fine-halo"} <= set(ENGINES)
    assert FINE.fine_spacing == 0.5 and FINE.nuclear_halo == 0.0 and FINE.geometric_mcs
    assert engine_options("pencil-v2-fine-halo").nuclear_halo == 0.10
    assert "fine_spacing=0.5" in FINE.provenance()["dose_engine_options"]
    assert "fine_spacing" not in V2.provenance()["dose_engine_options"]
    assert not FINE.is_v1
    with pytest.raises(ConfigError):
        V2.with_(fine_spacing=0.05)
    with pytest.raises(ConfigError):
        V2.with_(fine_spacing=0.5, sub_beams=3)


def _box(shape=(30, 60, 30)):
    grid = Grid(shape=shape, voxel_size_cm=H,
                origin_cm=(-H * (shape[0] // 2), 0.0, -H * (shape[2] // 2)))
    return grid, grid.centres(np.arange(grid.n_voxels))


SY = np.array([0.0, 0.9, -0.6])
SZ = np.array([0.0, -0.45, 0.75])
E = np.array([80.0, 100.0, 115.0])


def _energy(m, rsp):
    return np.asarray(m.T @ rsp.ravel().astype(float)).ravel()


@pytest.mark.parametrize("engine", ["pencil-v2-fine", "pencil-v2-fine-halo"])
def test_sum_equals_single_beam_in_water(bm, engine):
    grid, pts = _box()
    rsp = np.ones(grid.shape, np.float32)
    single = "pencil-v2-halo" if engine.endswith("halo") else "pencil-v2"
    m1 = field_dose_influence(rsp, grid, 180.0, [0, 8, 0], SY, SZ, E, pts, bm,
                              rel_cutoff=3e-4, engine=single).toarray()
    mf = field_dose_influence(rsp, grid, 180.0, [0, 8, 0], SY, SZ, E, pts, bm,
                              rel_cutoff=3e-4, engine=engine).toarray()
    # within 1 % of each spot's maximum (measured 0.5-0.75 %), energy within 0.1 %
    assert np.all(np.abs(mf - m1).max(axis=0) < 0.01 * m1.max(axis=0))
    assert _energy(mf, rsp) == pytest.approx(_energy(m1, rsp), rel=1e-3)


def test_energy_conserved_in_a_layered_box(bm):
    # slabs across the beam (water, lung, tissue, bone-like, water): every sub-pencil crosses
    # the same materials, so each keeps the depth-dose integral: the energy (sum of dose x RSP)
    # is the water box's, as for the single beam
    grid, pts = _box()
    rsp = np.ones(grid.shape, np.float32)
    rsp[:, 6:20] = 0.26
    rsp[:, 20:26] = 1.04
    rsp[:, 26:29] = 1.6
    water = np.ones(grid.shape, np.float32)
    ew = _energy(field_dose_influence(water, grid, 180.0, [0, 8, 0], SY, SZ, E, pts, bm,
                                      rel_cutoff=3e-4, engine=FINE), water)
    ef = _energy(field_dose_influence(rsp, grid, 180.0, [0, 8, 0], SY, SZ, E, pts, bm,
                                      rel_cutoff=3e-4, engine=FINE), rsp)
    e2 = _energy(field_dose_influence(rsp, grid, 180.0, [0, 8, 0], SY, SZ, E, pts, bm,
                                      rel_cutoff=3e-4, engine=V2), rsp)
    assert ef == pytest.approx(ew, rel=3e-3)
    assert ef == pytest.approx(e2, rel=3e-3)


def _interface_box():
    # beam along +y (gantry 180, u = -x); water to y = 1.5 cm, then 6 cm of lung (x < 0) beside
    # tissue (x > 0), then water; a 100 MeV spot on the interface
    shape = (40, 64, 16)
    grid = Grid(shape=shape, voxel_size_cm=H, origin_cm=(-H * 19.5, 0.0, -H * 7.5))
    rsp = np.ones(shape, np.float32)
    x = grid.origin_cm[0] + H * np.arange(shape[0])
    rsp[x < 0, 5:25, :] = 0.26
    rsp[x > 0, 5:25, :] = 1.04
    return grid, rsp, x


def test_sub_pencils_follow_their_own_axis_at_a_lateral_interface(bm):
    grid, rsp, x = _interface_box()
    pts = grid.centres(np.arange(grid.n_voxels))
    args = (rsp, grid, 180.0, [0, 8, 0], np.zeros(1), np.zeros(1), np.array([100.0]), pts, bm)
    d2 = field_dose_influence(*args, rel_cutoff=3e-4, engine=V2).toarray().reshape(grid.shape)
    df = field_dose_influence(*args, rel_cutoff=3e-4, engine=FINE).toarray().reshape(grid.shape)
    iz = 7                                  # z = 0
    y = H * np.arange(grid.shape[1])
    ix_t = int(np.argmin(np.abs(x - 0.15)))  # first voxel on the tissue side
    ix_far = int(np.argmin(np.abs(x - 1.65)))  # ~3 sigma_air into the tissue side

    def r80(prof):
        i = int(np.argmax(prof))
        j = i + int(np.argmax(prof[i:] < 0.8 * prof[i]))
        return y[j - 1] + H * (prof[j - 1] - 0.8 * prof[i]) / (prof[j - 1] - prof[j])

    # far from the interface the tissue's range: both engines within 1 mm
    assert r80(df[ix_far, :, iz]) == pytest.approx(r80(d2[ix_far, :, iz]), abs=0.1)
    # just beyond the tissue's range next to the interface, v2 (one Gaussian, the point's own
    # ray) has nothing; the sub-pencils whose axes crossed the lung carry protons there
    deep = (y > r80(d2[ix_far, :, iz]) + 1.0) & (y < r80(d2[ix_far, :, iz]) + 2.0)
    peak = df.max()
    assert d2[ix_t, deep, iz].max() < 0.01 * peak
    assert df[ix_t, deep, iz].min() > 0.05 * peak
