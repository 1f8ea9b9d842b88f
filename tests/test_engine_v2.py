"""The dose engine ``pencil-v2`` against analytical references and against ``pencil-v1`` in water
(issue 35 item 2): geometric Fermi–Eyges spread by material, voxel-mean depth dose, sub-beams."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.ndimage import map_coordinates

from ipao.core.errors import ConfigError
from ipao.dose import field_dose_influence, load_default_beam_model, pencil_beam_table
from ipao.dose.engine import engine_options, sub_beam_grid
from ipao.dose.fermi_eyges import mcs_excess_on_lattice, sigma_mcs_slab_cm
from ipao.dose.influence_v2 import _depth_dose
from ipao.dose.raytrace import beam_lattice, lattice_wepl
from ipao.dose.rsp import RSP_CALIBRATION_RSP
from ipao.dose.scatter import (
    SCATTER_CALIBRATION_F,
    TISSUE_COMPOSITION,
    radiation_length_g_cm2,
    scatter_from_density,
    scatter_from_rsp,
)
from ipao.model.geometry import Grid

V2 = engine_options("pencil-v2")
MCS_ONLY = V2.with_(voxel_mean=False, sub_beams=1)
VOXEL_ONLY = V2.with_(geometric_mcs=False, sub_beams=1)


@pytest.fixture(scope="module")
def bm():
    return load_default_beam_model()


def _slab_sigma(bm, rsp_value: float, energy: float, gantry: float = 180.0):
    """sigma_MCS (cm) of engine v2 at the voxel centres of a homogeneous box, with the
    geometric depth of each point and the box's f."""
    h = 0.3
    shape = (9, 70, 9)
    grid = Grid(shape=shape, voxel_size_cm=h, origin_cm=(0.0, 0.0, 0.0))
    rsp = np.full(shape, rsp_value, np.float32)
    f = scatter_from_rsp(rsp)
    pts = grid.centres(np.arange(grid.n_voxels))
    lat = beam_lattice(rsp, grid, gantry, pts, keep=(None, f))
    t = pencil_beam_table(energy, bm)
    excess = map_coordinates(mcs_excess_on_lattice(lat, t), lat.q.T, order=1)
    w = lattice_wepl(lat)
    sigma = np.sqrt(np.maximum(t.sigma_mcs_at(w) ** 2 + excess, 0.0))
    return sigma, w / rsp_value, float(f.flat[0]), t


def test_tissue_radiation_lengths_from_compositions():
    # the mixture rule gives PDG's 36.08 g/cm² for water; ICRU 46 lung is within 2 % of water
    # per g/cm², cortical bone is far shorter
    assert radiation_length_g_cm2(TISSUE_COMPOSITION["water"]) == pytest.approx(36.08, abs=0.02)
    assert radiation_length_g_cm2(TISSUE_COMPOSITION["lung"]) == pytest.approx(36.53, abs=0.05)
    assert radiation_length_g_cm2(TISSUE_COMPOSITION["cortical_bone"]) == pytest.approx(26.99, abs=0.05)
    # f as a function of RSP hits the nodes; bone scatters ~1.46x water per water-equivalent cm
    assert np.allclose(scatter_from_rsp(RSP_CALIBRATION_RSP), SCATTER_CALIBRATION_F, rtol=1e-12)
    assert SCATTER_CALIBRATION_F[-1] / RSP_CALIBRATION_RSP[-1] == pytest.approx(1.459, abs=0.005)
    assert scatter_from_density(1.0) == pytest.approx(1.0)


@pytest.mark.parametrize("rsp_value,energy", [(1.0, 100.0), (0.258, 70.0), (1.041, 150.0)])
def test_fermi_eyges_in_homogeneous_slab_matches_closed_form(bm, rsp_value, energy):
    """Water, inflated lung and muscle: sigma at the same geometric depth follows the closed
    form with the slab's RSP and f = rho X0_w / X0 (independent quadrature)."""
    sigma, geo, f, t = _slab_sigma(bm, rsp_value, energy)
    line = slice(0, 70)  # one ray's points (gantry 180: along +y)
    keep = (geo[line] > 0.6) & (rsp_value * geo[line] < t.csda_range_cm)
    ref = sigma_mcs_slab_cm(geo[line][keep], energy, rsp_value, f)
    assert keep.sum() > 5
    assert np.allclose(sigma[line][keep], ref, rtol=2e-3)


def test_lung_slab_is_wider_than_water_at_the_same_wepl(bm):
    # the geometric drift: in lung sigma at a given WEPL is ~1/rho^(3/2) * sqrt(f) of water's,
    # i.e. ~3.9x; v1 would give 1x
    sigma, geo, f, t = _slab_sigma(bm, 0.258, 70.0)
    w = 0.258 * geo
    v1 = t.sigma_mcs_at(w)
    mid = (w > 1.0) & (w < 0.9 * t.csda_range_cm)
    ratio = sigma[mid] / v1[mid]
    assert np.allclose(ratio, np.sqrt(f / 0.258**3), rtol=0.01)
    assert ratio.min() > 3.5


@pytest.mark.parametrize("gantry,tol", [(180.0, 1e-5), (225.0, 1e-4)])
def test_geometric_spread_equals_v1_in_water(bm, gantry, tol):
    """Rounding at 180 degrees (float32 entries); at 225 degrees the lattice samples straddling
    the box's oblique surface are partly vacuum, which v2 takes as a thin low-density layer
    (geometric drift), v1 as water-equivalent depth only: 4e-5 of the maximum."""
    h = 0.25
    shape = (36, 48, 20)
    grid = Grid(shape=shape, voxel_size_cm=h, origin_cm=(-4.5, -6.0, -2.5))
    rsp = np.ones(shape, np.float32)
    pts = grid.centres(np.arange(grid.n_voxels))
    args = (rsp, grid, gantry, [0.0, 0.0, 0.0], [0.0, 0.4], [0.2, -0.3], [100.0, 100.0], pts, bm)
    v1 = field_dose_influence(*args, rel_cutoff=0.0, engine="pencil-v1").toarray()
    v2 = field_dose_influence(*args, rel_cutoff=0.0, engine=MCS_ONLY).toarray()
    assert np.abs(v2 - v1).max() <= tol * v1.max()


def _layered_sigma_mcs(depth_cm, energy, layers):
    """Independent quadrature of Fermi–Eyges in geometric depth through layers
    ``[(thickness_cm, rsp, f), ...]``: sigma_MCS (cm) at geometric ``depth_cm``."""
    from ipao.dose.lateral import (
        E_FLOOR_MEV,
        HIGHLAND_ES_MEV,
        X0_WATER_CM,
        highland_log_correction,
        momentum_velocity_mev,
    )
    from ipao.dose.range_energy import BORTFELD_P, bortfeld_alpha, csda_range_cm

    t = np.linspace(0.0, depth_cm, 200001)
    edges = np.cumsum([0.0] + [th for th, _, _ in layers])
    k = np.clip(np.searchsorted(edges, t, side="right") - 1, 0, len(layers) - 1)
    rsp = np.array([r for _, r, _ in layers])[k]
    f = np.array([x for _, _, x in layers])[k]
    dt = t[1] - t[0]
    w = np.concatenate([[0.0], np.cumsum(0.5 * dt * (rsp[1:] + rsp[:-1]))])
    r0, alpha = float(csda_range_cm(energy)), bortfeld_alpha(energy)
    resid = np.maximum((np.maximum(r0 - w, 0.0) / alpha) ** (1.0 / BORTFELD_P), E_FLOOR_MEV)
    tw = (HIGHLAND_ES_MEV / momentum_velocity_mev(resid)) ** 2 / X0_WATER_CM
    var = np.trapezoid((depth_cm - t) ** 2 * f * tw, t)
    return float(np.sqrt(var) * highland_log_correction(np.trapezoid(f, t)))


def test_geometric_spread_widens_behind_lung(bm):
    """2 cm of tissue, 10 cm of lung, then tissue where a 110 MeV spot stops: v2's width at the
    Bragg peak follows an independent quadrature of Fermi–Eyges through the layers, and is wider
    than v1's (which uses the WEPL only)."""
    h = 0.25
    shape = (41, 100, 9)
    grid = Grid(shape=shape, voxel_size_cm=h, origin_cm=(-5.0, 0.0, -1.0))
    rsp = np.full(shape, 1.041, np.float32)
    y = grid.axis_cm(1)
    lung = (y > 2.0) & (y < 12.0)
    rsp[:, lung, :] = 0.258
    pts = grid.centres(np.arange(grid.n_voxels))
    energy = 110.0
    args = (rsp, grid, 180.0, [0.0, 0.0, 0.0], [0.0], [0.0], [energy], pts, bm)
    d1 = field_dose_influence(*args, rel_cutoff=0.0, engine="pencil-v1").toarray().reshape(shape)
    d2 = field_dose_influence(*args, rel_cutoff=0.0, engine=MCS_ONLY).toarray().reshape(shape)
    x = grid.axis_cm(0)

    def sigma(profile):
        p = profile / profile.sum()
        return float(np.sqrt(np.sum(p * x**2) - np.sum(p * x) ** 2))

    j = int(np.argmax(d1[20, :, 4]))  # the Bragg peak, in tissue after the lung
    assert y[j] > 12.0
    f_t, f_l = (float(v) for v in scatter_from_rsp(np.array([1.041, 0.258])))
    lo, hi = y[lung][0] - h / 2, y[lung][-1] + h / 2  # the lung's voxel faces
    front = -h / 2  # the box's entrance face
    layers = [(lo - front, 1.041, f_t), (hi - lo, 0.258, f_l), (10.0, 1.041, f_t)]
    ref = _layered_sigma_mcs(y[j] - front, energy, layers)
    sair = pencil_beam_table(energy, bm).sigma_air_cm
    s1, s2 = sigma(d1[:, j, 4]), sigma(d2[:, j, 4])
    assert s2 == pytest.approx(np.hypot(sair, ref), rel=0.01)
    assert s2 > 1.08 * s1
    # in the tissue before the lung the two agree
    k = int(np.searchsorted(y, 1.5))
    assert sigma(d2[:, k, 4]) == pytest.approx(sigma(d1[:, k, 4]), rel=0.02)


def test_voxel_mean_depth_dose_conserves_the_integral(bm):
    t = pencil_beam_table(70.0, bm)
    b = 0.3
    total = t.idd_cumulative[-1]
    ratios = []
    for phase in np.linspace(0.0, b, 12, endpoint=False):
        w = phase + b * np.arange(-2, int(t.max_depth_cm / b) + 3)
        boxed = np.array([_depth_dose(x, b, t.step_cm, t.idd_gy_cm2, t.idd_cumulative,
                                      len(t.idd_gy_cm2)) for x in w])
        point = np.array([_depth_dose(x, 0.0, t.step_cm, t.idd_gy_cm2, t.idd_cumulative,
                                      len(t.idd_gy_cm2)) for x in w])
        # boxes tile the depth axis: their sum is the integral to rounding
        assert boxed.sum() * b == pytest.approx(total, rel=1e-9)
        ratios.append(point.max() / boxed.max())
    # the point-sampled peak of a 70 MeV beam on a 3 mm grid is higher, on average over the
    # grid's position by ~11 % (the size of ipao's peak excess over MC's voxel averages)
    assert np.mean(ratios) > 1.05
    assert abs(point.sum() * b / total - 1.0) > 1e-5  # point sampling is only a quadrature


def test_sub_beam_grid_moments():
    for n in (2, 3, 5):
        dy, dz, w = sub_beam_grid(n)
        assert w.sum() == pytest.approx(1.0, abs=1e-14)
        assert np.dot(w, dy) == pytest.approx(0.0, abs=1e-14)
        assert np.dot(w, dy**2) == pytest.approx(1.0, abs=1e-12)
        assert np.dot(w, dz**2) == pytest.approx(1.0, abs=1e-12)
        if n >= 3:  # Gaussian's 4th moment
            assert np.dot(w, dy**4) == pytest.approx(3.0, abs=1e-12)


def test_sub_beams_conserve_the_integral_and_match_the_single_beam_in_water(bm):
    h = 0.2
    shape = (70, 60, 70)
    grid = Grid(shape=shape, voxel_size_cm=h, origin_cm=(-6.9, 0.0, -6.9))
    rsp = np.ones(shape, np.float32)
    pts = grid.centres(np.arange(grid.n_voxels))
    args = (rsp, grid, 180.0, [0.0, 0.0, 0.0], [0.1], [-0.05], [70.0], pts, bm)
    single = field_dose_influence(*args, rel_cutoff=0.0, engine=V2.with_(sub_beams=1)).toarray()
    split = field_dose_influence(*args, rel_cutoff=0.0, engine="pencil-v2-sub").toarray()
    assert split.sum() == pytest.approx(single.sum(), rel=2e-6)
    # stated tolerance: 1 % of the maximum (Gauss–Hermite 3x3 with a quarter of sigma_air^2 in
    # the offsets: 0.65 % in air, less in depth)
    assert np.abs(split - single).max() <= 0.01 * single.max()
    assert np.abs(split - single).max() > 0.0


def test_engine_names():
    # the default is v2 since the study was re-made on it; v1 stays selectable
    assert engine_options(None) == engine_options("pencil-v2") and not engine_options(None).is_v1
    assert engine_options("pencil-v1").is_v1
    v2 = engine_options("pencil-v2")
    assert v2.geometric_mcs and v2.voxel_mean and v2.sub_beams == 1
    assert engine_options("pencil-v2-sub").sub_beams == 3
    assert v2.provenance()["dose_engine"] == "pencil-v2"
    with pytest.raises(ConfigError, match="allowed: pencil-v1, pencil-v2, pencil-v2-sub"):
        engine_options("pencil-v3")
    with pytest.raises(ValueError, match="needs rsp and grid"):
        field_dose_influence(None, None, 0.0, [0, 0, 0], [0.0], [0.0], [100.0],
                             np.zeros((1, 3)), load_default_beam_model(), wepl_cm=np.zeros(1),
                             engine="pencil-v2")
