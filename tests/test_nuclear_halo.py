"""The nuclear halo of ``pencil-v2-halo`` (issue 35 item 2): Bortfeld's nuclear part of the
depth dose spread on a wider Gaussian. Checked against the closed form of the unstraggled
curve and against the invariants of a two-Gaussian mixture (laterally integrated dose kept,
variance raised by the nuclear share times sigma_n^2), and the cut-off radius against no
cut-off."""

from __future__ import annotations

import numpy as np
import pytest

from ipao.core.errors import ConfigError
from ipao.dose import field_dose_influence, load_default_beam_model, pencil_beam_table
from ipao.dose.bragg import BETA_NUCLEAR, BORTFELD_P, GAMMA_LOCAL, bortfeld_idd
from ipao.dose.engine import engine_options
from ipao.dose.influence_v2 import _depth_dose
from ipao.dose.range_energy import csda_range_cm
from ipao.model.geometry import Grid

HALO = engine_options("pencil-v2-halo")
V2 = engine_options("pencil-v2")


@pytest.fixture(scope="module")
def bm():
    return load_default_beam_model()


def test_nuclear_part_follows_the_unstraggled_closed_form():
    # far from the peak eq. 26 holds: nuclear / total = g b p x / (1 + (b + g b p) x), x = R0 - z
    e = 150.0
    r0 = float(csda_range_cm(e))
    z = np.array([0.0, 2.0, 5.0, 7.5])   # (R0 - z) / sigma > 30: the unstraggled branch
    tot = bortfeld_idd(z, e, 0.9)
    nuc = bortfeld_idd(z, e, 0.9, part="nuclear")
    x = r0 - z
    gbp = GAMMA_LOCAL * BETA_NUCLEAR * BORTFELD_P
    assert np.allclose(nuc / tot, gbp * x / (1.0 + (BETA_NUCLEAR + gbp) * x), rtol=1e-9)
    # everywhere a part of the total, and nothing beyond the range
    zz = np.linspace(0.0, r0 + 2.0, 400)
    t, n = bortfeld_idd(zz, e, 0.9), bortfeld_idd(zz, e, 0.9, part="nuclear")
    assert np.all(n >= 0.0) and np.all(n <= t)
    assert n[-1] <= 1e-12 * t.max()
    with pytest.raises(ValueError, match="part must be"):
        bortfeld_idd(zz, e, part="halo")


def _box(h=0.2, shape=(71, 60, 71)):
    grid = Grid(shape=shape, voxel_size_cm=h, origin_cm=(-0.5 * h * (shape[0] - 1), 0.0,
                                                         -0.5 * h * (shape[2] - 1)))
    return grid, grid.centres(np.arange(grid.n_voxels))


@pytest.mark.parametrize("energy", [90.0, 140.0])
def test_halo_keeps_the_integrated_dose_and_adds_the_nuclear_variance(bm, energy):
    """Per depth slab in water (gantry 180: the beam along +y): the laterally integrated dose
    is the same with and without the halo, and the lateral variance grows by f_n sigma_n^2,
    f_n the slab's nuclear share (two-Gaussian mixture with the same centre)."""
    grid, pts = _box()
    rsp = np.ones(grid.shape, np.float32)
    args = (rsp, grid, 180.0, [0.0, 0.0, 0.0], [0.0], [0.0], [energy], pts, bm)
    plain, wepl = field_dose_influence(*args, rel_cutoff=0.0, engine=V2, return_wepl=True)
    halo = field_dose_influence(*args, rel_cutoff=0.0, engine=HALO)
    plain = plain.toarray().ravel().reshape(grid.shape)
    halo = halo.toarray().ravel().reshape(grid.shape)
    wepl = wepl.reshape(grid.shape)
    t = pencil_beam_table(energy, bm)
    sn2 = (HALO.nuclear_halo * t.csda_range_cm) ** 2
    c = grid.centres(np.arange(grid.n_voxels)).reshape(*grid.shape, 3)
    r2 = c[..., 0] ** 2 + c[..., 2] ** 2
    n = len(t.idd_gy_cm2)
    checked = 0
    for j in range(grid.shape[1]):
        w = float(wepl[0, j, 0])
        if not 1.0 < w < 0.8 * t.csda_range_cm:
            continue
        a, b = plain[:, j, :], halo[:, j, :]
        assert b.sum() == pytest.approx(a.sum(), rel=1e-3)
        h = grid.voxel_size_cm
        f_n = _depth_dose(w, h, t.step_cm, t.nuclear_idd_gy_cm2, t.nuclear_cumulative, n) / \
            _depth_dose(w, h, t.step_cm, t.idd_gy_cm2, t.idd_cumulative, n)
        var_a = float((a * r2[:, j, :]).sum() / a.sum())
        var_b = float((b * r2[:, j, :]).sum() / b.sum())
        # 2-D variance: both axes, so 2 f_n sigma_n^2; tolerance for the finite box (+-7 cm)
        assert var_b - var_a == pytest.approx(2.0 * f_n * sn2, rel=0.03)
        checked += 1
    assert checked >= 10


@pytest.mark.parametrize("rsp_value", [1.0, 0.26])
def test_halo_search_radius_keeps_every_entry_above_the_cutoff(bm, rsp_value):
    """The cut-off drops entries below 3e-4 of the spot's maximum; the search radius, widened
    for the halo, must not drop any entry above it (water, and a lung-density box where the
    core is widest)."""
    grid, pts = _box(h=0.3, shape=(51, 60, 51))
    rsp = np.full(grid.shape, rsp_value, np.float32)
    args = (rsp, grid, 180.0, [0.0, 0.0, 0.0], [0.3, -0.6], [0.0, 0.4], [80.0, 120.0], pts, bm)
    full = field_dose_influence(*args, rel_cutoff=0.0, engine=HALO).toarray()
    cut = field_dose_influence(*args, rel_cutoff=3e-4, engine=HALO).toarray()
    for k in range(full.shape[1]):
        above = full[:, k] >= 3e-4 * full[:, k].max() * (1 + 1e-6)
        assert np.array_equal(cut[above, k], full[above, k])
        assert np.all(cut[~above, k] == 0.0) or cut[:, k].max() == full[:, k].max()


def test_halo_engine_name_and_record():
    assert HALO.geometric_mcs and HALO.voxel_mean and HALO.nuclear_halo == pytest.approx(0.10)
    assert "nuclear_halo=0.1" in HALO.provenance()["dose_engine_options"]
    # files made without a halo keep the record they had
    assert "nuclear_halo" not in V2.provenance()["dose_engine_options"]
    assert V2.nuclear_halo == 0.0 and not HALO.is_v1
    with pytest.raises(ConfigError, match="nuclear_halo"):
        V2.with_(nuclear_halo=-0.1)


def test_ring_shares_of_a_gaussian_follow_the_closed_form():
    """ring_shares (the halo's commissioning) on a radially symmetric Gaussian spot on a fine
    grid: a ring's share is exp(-a^2/2s^2) - exp(-b^2/2s^2) to the grid's discretisation."""
    from ipao.evaluate.dose_comparison import BeamFrame
    from ipao.halo_commissioning import RING_EDGES_CM, ring_shares, ring_summary

    grid, _ = _box(h=0.1, shape=(121, 40, 121))
    frame = BeamFrame.of(grid, 180.0, [0.0, 0.0, 0.0], 0.0, 0.0)
    s = 0.7
    dose = np.exp(-(frame.u_cm**2 + frame.w_cm**2) / (2 * s * s))
    shares = ring_shares(dose, frame, peak_slab=20)
    a, b = RING_EDGES_CM[:-1], RING_EDGES_CM[1:]
    ref = np.exp(-a**2 / (2 * s * s)) - np.exp(-b**2 / (2 * s * s))
    assert shares.shape == (3, len(a))
    assert np.allclose(shares, ref[None, :], atol=0.01)
    # the same dose against itself: zero residual; a wider one: a core deficit
    assert ring_summary(np.zeros((2, 3, len(a))))["rms"] == 0.0
    wide = np.exp(-(frame.u_cm**2 + frame.w_cm**2) / (2 * 0.8 * 0.8))
    d = 100.0 * (ring_shares(wide, frame, 20) - shares)[None]
    assert all(c < 0 for c in ring_summary(d)["core"])


def test_halo_commissioning_refuses_bad_values(capsys):
    from ipao.halo_commissioning import main

    assert main(["data/missing.h5", "--values", "0.1,-2"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--values" in err[0]
