"""Physics of the pencil-beam engine in water and through a lung slab."""

from __future__ import annotations

import numpy as np
import pytest

from ipao.core.errors import ConfigError
from ipao.dose import (
    MEV_PER_G_TO_GY,
    BeamModel,
    bortfeld_idd,
    csda_range_cm,
    energy_from_range,
    field_dose_influence,
    load_default_beam_model,
    pencil_beam_table,
    range_straggling_sigma_cm,
    rsp_from_density,
    water_beam_summary,
    water_depth_dose_curve,
    wepl_at_points,
)
from ipao.dose.water import distal_depth_cm
from ipao.model.geometry import Grid, beam_direction

# NIST PSTAR CSDA ranges in liquid water, g/cm². 230 MeV is not on PSTAR's default grid:
# integrating PSTAR's total stopping power from 225 MeV (31.74 g/cm², S = 4.170 MeV cm²/g) to
# 230 MeV (S ~ 4.11) adds 1.208 g/cm², i.e. 32.95 g/cm² (the brief's "about 32.89" is 0.6 mm low).
PSTAR_RANGE = {
    70.0: 4.080,
    100.0: 7.718,
    150.0: 15.77,
    200.0: 25.96,
    225.0: 31.74,
    230.0: 32.95,
    250.0: 37.94,
}


@pytest.fixture(scope="module")
def bm() -> BeamModel:
    return load_default_beam_model()


# ---------------------------------------------------------------- range and depth dose
@pytest.mark.parametrize("energy", [70.0, 100.0, 150.0, 200.0, 230.0])
def test_r80_matches_pstar_csda_range(bm, energy):
    s = water_beam_summary(energy, bm)
    err_mm = s.r80_mm - 10.0 * PSTAR_RANGE[energy]
    assert abs(err_mm) < 1.0, f"R80 {s.r80_mm:.2f} mm vs PSTAR {10 * PSTAR_RANGE[energy]} mm"
    assert s.peak_depth_mm < s.r80_mm < s.r20_mm
    assert 0.5 < s.distal_falloff_mm < 8.0


def test_range_energy_table_and_inverse():
    for e, r in PSTAR_RANGE.items():
        assert csda_range_cm(e) == pytest.approx(r, rel=2e-3)
    e = np.linspace(70.0, 250.0, 37)
    assert np.allclose(energy_from_range(csda_range_cm(e)), e, rtol=1e-9)
    # Bortfeld's power law is a ~3 % approximation of the same relation
    assert np.allclose(csda_range_cm(e), 0.0022 * e**1.77, rtol=0.04)
    with pytest.raises(ValueError):
        csda_range_cm(400.0)


@pytest.mark.parametrize("energy", [70.0, 150.0, 230.0])
def test_energy_deposited_per_proton(bm, energy):
    t = pencil_beam_table(energy, bm)
    deposited_mev = np.trapezoid(t.idd_gy_cm2, t.depth_cm) / MEV_PER_G_TO_GY * 1.0  # × 1 g/cm³
    frac = deposited_mev / energy
    assert 0.8 < frac < 1.0, frac


def test_bortfeld_numerics_are_guarded():
    # far proximal (zeta > 30), near peak and far distal, with no and large spreads
    for e, se in [(70.0, 0.0), (230.0, 0.0), (230.0, 3.0), (100.0, 0.5)]:
        r0 = csda_range_cm(e)
        sig = range_straggling_sigma_cm(e, se)
        z = np.linspace(-1.0, r0 + 10.0 * sig, 20001)
        d = bortfeld_idd(z, e, se)
        assert np.all(np.isfinite(d)) and np.all(d >= 0.0)
        assert np.all(d[z < 0] == 0.0)
        assert d[-1] < 1e-12 * d.max()
        # continuity across the switch to the unstraggled curve at zeta = 30
        zs = r0 - 30.0 * sig
        if zs > 0:
            a, b = bortfeld_idd(np.array([zs - 1e-7, zs + 1e-7]), e, se)
            assert a == pytest.approx(b, rel=2e-3)
    # energy spread widens the range spread
    assert range_straggling_sigma_cm(150.0, 1.0) > range_straggling_sigma_cm(150.0, 0.0)


def test_water_curve_units_and_grid(bm):
    depth_mm, idd_mm2 = water_depth_dose_curve(150.0, bm, step_mm=0.5)
    t = pencil_beam_table(150.0, bm)
    assert np.allclose(np.diff(depth_mm), 0.5)
    assert idd_mm2 == pytest.approx(100.0 * t.idd_at(depth_mm / 10.0))
    # entrance: the power-law stopping power E0 / (p R0) = 5.37 MeV cm²/g (PSTAR 5.445) plus
    # Bortfeld's locally deposited nuclear term, (1 + (beta + gamma beta p) R0) / (1 + beta R0)
    entrance_mev_cm2_g = idd_mm2[0] / 100.0 / MEV_PER_G_TO_GY
    expected = (
        150.0 / (1.77 * 15.77) * (1 + (0.012 + 0.6 * 0.012 * 1.77) * 15.77) / (1 + 0.012 * 15.77)
    )
    assert entrance_mev_cm2_g == pytest.approx(expected, rel=0.01)


# ---------------------------------------------------------------- lateral spread
@pytest.mark.parametrize("depth_frac", [0.0, 0.5, 0.9, 0.99])
def test_gaussian_spot_integrates_to_idd(bm, depth_frac):
    energy = 180.0
    t = pencil_beam_table(energy, bm)
    depth = depth_frac * t.csda_range_cm
    h = 0.05
    grid = Grid((3, 3, 3), 1.0, (-1.0, -1.0, -1.0))  # unused: WEPL is given
    x = np.arange(-6.0, 6.0 + 1e-9, h)
    xx, zz = np.meshgrid(x, x, indexing="ij")
    pts = np.stack([xx.ravel(), np.zeros(xx.size), zz.ravel()], axis=1)
    wepl = np.full(len(pts), depth)
    d = field_dose_influence(
        None, grid, 0.0, [0.0, 0.0, 0.0], [0.3], [-0.2], [energy], pts, bm, wepl_cm=wepl,
        engine="pencil-v1",  # the WEPL is given: v1's model, whose formula this checks
    )
    integral = d.sum() * h * h / bm.protons_per_mu_at(energy)  # Gy cm² per proton
    assert integral == pytest.approx(float(t.idd_at(depth)), rel=0.01)
    # the width grows with depth from sigma_air
    assert t.sigma_at(depth) >= bm.sigma_air_at(energy) - 1e-12


def test_mcs_width_at_end_of_range(bm):
    # Preston-Koehler: sigma_MCS at the end of range ~ 0.0294 R^0.896 cm; within 15 %
    for e in (100.0, 150.0, 200.0):
        t = pencil_beam_table(e, bm)
        r = t.csda_range_cm
        assert t.sigma_mcs_at(r) == pytest.approx(0.0294 * r**0.896, rel=0.15)
        assert t.sigma_mcs_at(0.0) == 0.0


# ---------------------------------------------------------------- stopping power
def test_rsp_from_density_reference_tissues():
    rsp = rsp_from_density(np.array([-0.1, 0.0012, 0.26, 1.0, 1.04, 1.85, 2.5]))
    assert rsp[0] == 0.0
    assert rsp[1] == pytest.approx(0.00107, rel=0.05)
    assert rsp[2] == pytest.approx(0.26, abs=0.01)
    assert rsp[3] == pytest.approx(1.0)
    assert rsp[4] == pytest.approx(1.04, abs=0.01)
    assert rsp[5] == pytest.approx(1.70, abs=0.02)
    assert np.all(np.diff(rsp) > 0)
    assert rsp_from_density(np.ones((2, 2), np.float32)).dtype == np.float32


# ---------------------------------------------------------------- ray tracing
@pytest.mark.parametrize("gantry", [0.0, 90.0, 180.0, 270.0])
def test_wepl_uniform_box_axis_aligned(gantry):
    grid = Grid((16, 20, 6), 0.5, (-4.0, -5.0, -1.0))
    rsp = np.full(grid.shape, 1.5)
    pts = grid.centres()
    lo = np.asarray(grid.origin_cm) - 0.25
    hi = lo + 0.5 * np.asarray(grid.shape)
    d = beam_direction(gantry)
    # geometric depth from the entrance face
    entry = np.where(d < -0.5, hi, lo)
    ax = int(np.argmax(np.abs(d)))
    depth = np.abs(pts[:, ax] - entry[ax])
    assert wepl_at_points(rsp, grid, gantry, pts) == pytest.approx(1.5 * depth, abs=1e-5)


def _slab_phantom(gantry, lung_thickness, voxel=0.2, size=(30.0, 26.0)):
    """Water box with a lung slab perpendicular to the beam, its proximal face 3 cm in."""
    nx, ny = int(size[0] / voxel), int(size[1] / voxel)
    grid = Grid(
        (nx, ny, 5), voxel, (-size[0] / 2 + voxel / 2, -size[1] / 2 + voxel / 2, -2 * voxel)
    )
    d = beam_direction(gantry)
    # central ray through the origin; its entry point into the box
    lo = np.array([-size[0] / 2, -size[1] / 2])
    hi = -lo
    with np.errstate(divide="ignore"):
        s_entry = np.min(np.where(d[:2] < 0, hi / -d[:2], np.where(d[:2] > 0, lo / -d[:2], np.inf)))
    entry = -s_entry * d  # position where the central ray enters
    # partial-volume slab: fraction of each voxel (4 x 4 sub-samples in the axial plane) whose
    # depth along the beam lies inside the slab, so oblique faces are not staircased
    centres = grid.centres()
    sub = (np.arange(4) - 1.5) * voxel / 4
    frac = np.zeros(grid.n_voxels)
    for a in sub:
        for b in sub:
            t = (centres + np.array([a, b, 0.0]) - entry) @ d
            frac += ((t >= 3.0) & (t < 3.0 + lung_thickness)) / 16.0
    rsp_lung, rsp_water = rsp_from_density(np.array([0.26, 1.0]))
    rsp = frac * rsp_lung + (1.0 - frac) * rsp_water
    return grid, rsp.reshape(grid.shape), entry, d


@pytest.mark.parametrize("gantry", [0.0, 45.0, 270.0])
def test_lung_slab_shifts_r80_by_water_equivalent_thickness(bm, gantry):
    energy = 150.0
    table = pencil_beam_table(energy, bm)
    s = np.arange(0.0, 30.0, 0.01)  # geometric depth along the central ray, cm
    r80 = {}
    for lung in (0.0, 10.0):
        grid, rsp, entry, d = _slab_phantom(gantry, lung)
        pts = entry[None, :] + s[:, None] * d[None, :]
        w = wepl_at_points(rsp, grid, gantry, pts)
        dose = table.idd_at(w)
        i = int(np.argmax(dose))
        j = i + int(np.argmax(dose[i:] < 0.8 * dose[i]))
        a, b = dose[j - 1], dose[j]
        r80[lung] = s[j - 1] + (a - 0.8 * dose[i]) / (a - b) * (s[j] - s[j - 1])
    expected = 10.0 * (1.0 - float(rsp_from_density(0.26)))
    assert abs((r80[10.0] - r80[0.0]) - expected) < 0.1, (r80, expected)
    # in water the geometric R80 along the ray is the water R80 (no air gap in the box)
    assert abs(r80[0.0] - distal_depth_cm(table, 0.8)) < 0.05


# ---------------------------------------------------------------- beam model file
def test_default_beam_model_values(bm):
    lo, hi = bm.energy_range_mev
    assert lo <= 70.0 and hi >= 230.0
    n = bm.protons_per_mu_at(np.array([100.0, 140.0, 175.0]))
    assert 0.85e8 < n[0] < n[1] < n[2] < 1.35e8
    assert 0.5 <= bm.sigma_air_at(70.0) <= 0.8
    assert 0.3 <= bm.sigma_air_at(200.0) <= 0.4 and 0.3 <= bm.sigma_air_at(230.0) <= 0.4
    assert np.all(bm.sigma_e_mev >= 0)
    with pytest.raises(ConfigError, match="outside"):
        bm.sigma_air_at(250.0)


_GOOD = """
name = "t"
energy_mev = [70.0, 150.0, 230.0]
sigma_air_cm = [0.6, 0.4, 0.3]
sigma_e_mev = [0.5, 0.8, 1.0]
protons_per_mu = [7e7, 1.2e8, 1.5e8]
"""


def _write(tmp_path, text):
    p = tmp_path / "machine.toml"
    p.write_text(text)
    return p


def test_beam_model_toml_roundtrip(tmp_path):
    m = BeamModel.from_toml(_write(tmp_path, _GOOD))
    assert m.name == "t"
    assert m.sigma_air_at(110.0) == pytest.approx(0.5)
    assert m.sigma_e_at(190.0) == pytest.approx(0.9)
    assert m.protons_per_mu_at(70.0) == pytest.approx(7e7)


@pytest.mark.parametrize(
    "old, new, key",
    [
        ("sigma_air_cm = [0.6, 0.4, 0.3]", "sigma_air_cm = [0.6, -0.4, 0.3]", "sigma_air_cm"),
        ("energy_mev = [70.0, 150.0, 230.0]", "energy_mev = [70.0, 250.0, 230.0]", "energy_mev"),
        ("energy_mev = [70.0, 150.0, 230.0]", "energy_mev = [70.0, 150.0, 400.0]", "energy_mev"),
        ("sigma_e_mev = [0.5, 0.8, 1.0]", 'sigma_e_mev = [0.5, "x", 1.0]', "sigma_e_mev"),
        (
            "protons_per_mu = [7e7, 1.2e8, 1.5e8]",
            "protons_per_mu = [7e7, 0, 1.5e8]",
            "protons_per_mu",
        ),
        ("protons_per_mu = [7e7, 1.2e8, 1.5e8]", "protons_per_mu = [7e7, 1.2e8]", "protons_per_mu"),
        ('name = "t"', 'name = "t"\nsigma_air_mm = [6.0]', "sigma_air_mm"),
        ("sigma_e_mev = [0.5, 0.8, 1.0]", "", "sigma_e_mev"),
        ('name = "t"', "name = 3", "name"),
    ],
)
def test_beam_model_toml_errors_name_key(tmp_path, old, new, key):
    p = _write(tmp_path, _GOOD.replace(old, new))
    with pytest.raises(ConfigError) as info:
        BeamModel.from_toml(p)
    msg = str(info.value)
    assert key in msg and "machine.toml" in msg and "\n" not in msg


def test_beam_model_missing_or_broken_file(tmp_path):
    with pytest.raises(ConfigError, match="not found"):
        BeamModel.from_toml(tmp_path / "nope.toml")
    with pytest.raises(ConfigError, match="cannot read"):
        BeamModel.from_toml(_write(tmp_path, "energy_mev = [1, 2"))
