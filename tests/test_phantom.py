"""Phantom anatomy, ROI masks and breathing deformation (ipao.model.phantom)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from builds import built

from ipao.core.config import load_phantom_config
from ipao.core.errors import ConfigError
from ipao.model.motion import N_PHASES, phase_amplitude
from ipao.model.phantom import build_phantom


def _cfg(name="tiny", **anatomy):
    cfg = load_phantom_config(name)
    return dataclasses.replace(cfg, anatomy={**cfg.anatomy, **anatomy})


@pytest.fixture(scope="module")
def tiny():
    return build_phantom(load_phantom_config("tiny"))


@pytest.fixture(scope="module")
def rigid():
    shift = (0.0, 0.4, 1.0)
    return build_phantom(_cfg(deformation="rigid", calibrate=False, rigid_shift_cm=list(shift))), np.array(shift)


def test_phase_amplitudes():
    assert [phase_amplitude(s) for s in range(10)] == [
        (0.9, False), (0.7, False), (0.5, False), (0.3, False), (0.1, False),
        (0.1, True), (0.3, True), (0.5, True), (0.7, True), (0.9, True)]
    with pytest.raises(ValueError):
        phase_amplitude(10)


def test_densities_and_regions(tiny):
    d = tiny.density(tiny.reference_phase)
    m = tiny.roi_masks(tiny.reference_phase)
    assert d.dtype == np.float32 and d.shape == tiny.grid.shape
    np.testing.assert_allclose(d[~m["body"]], 0.001)
    # the reference phase is end-inhale: lung expanded, so less dense than the 0.26 at rest
    lung = d[m["healthy lung"]]
    # (locally denser where lung is pushed onto the less mobile heart, see the module docstring)
    assert 0.15 < lung.min() and lung.max() < 0.45 and lung.mean() < 0.259, (
        lung.min(), lung.max(), lung.mean())
    np.testing.assert_allclose(d[m["liver"]], 1.06)
    assert 1.6 <= d[m["spine"]].min() and d[m["spine"]].max() <= 1.85
    assert np.all((d[m["CTV"]] >= 1.0) & (d[m["CTV"]] <= 1.05))
    soft = (m["body"] & ~m["right lung"] & ~m["left lung"] & ~m["spine"] & ~m["heart"]
            & ~m["liver"])
    np.testing.assert_allclose(d[soft & ~m["esophagus"]], 1.04)
    # tumour in the right lung = patient right = -x
    assert tiny.ctv_centroid_cm()[0] < 0


def test_roi_relations(tiny):
    for s in (0, 5):
        m = tiny.roi_masks(s)
        assert m["CTV"].any()
        assert np.all(m["CTV+1cm"] >= m["CTV"])          # expansion includes the CTV
        assert not np.any(m["healthy lung"] & m["CTV"])
        assert np.all(m["healthy lung"] | m["CTV"] >= m["right lung"])
        assert np.all(m["CTV+1cm"] <= m["body"])
        assert np.all(m["ITV"] >= m["CTV"])
        # isotropic 1 cm: a 1 cm sphere has ~4.19 cm3 -> expansion volume well above the CTV's
        v = tiny.grid.voxel_volume_cm3
        assert m["CTV+1cm"].sum() * v > 3.0 * m["CTV"].sum() * v
        # every voxel within 1 cm of the CTV is in, none beyond 1 cm
        from scipy import ndimage
        dist = ndimage.distance_transform_edt(~m["CTV"], sampling=tiny.grid.voxel_size_cm)
        np.testing.assert_array_equal(m["CTV+1cm"], (dist <= 1.0 + 1e-9) & m["body"])
    itv = tiny.roi_masks(0)["ITV"]
    union = np.zeros_like(itv)
    for s in range(N_PHASES):
        union |= tiny.roi_masks(s)["CTV"]
    np.testing.assert_array_equal(itv, union)


# tiny checks the deformation's invariants in make test; P111 (the largest motion of the three
# patients, a 40 s build) in make test-all
@pytest.mark.parametrize("name", ["tiny", pytest.param("P111", marks=pytest.mark.slow)])
def test_deformation_invertible_and_static_outside_lung(name):
    # geometry changed intentionally (issue 14): the heart now moves by a fraction of the
    # diaphragm, so the old "heart static" assertion became "heart moves a little"
    ph = built(name)[1]   # shared with test_plan_geometry.py (builds.py)
    g = ph.grid
    x = g.centres()
    masks = ph.roi_masks(0)
    body = masks["body"]
    from scipy import ndimage
    # lateral outline only: the liver column crosses the grid's inferior face and moves (the
    # abdomen below the diaphragm follows it), changed intentionally with issue 14
    in_plane = np.zeros((3, 3, 3), bool)
    in_plane[:, :, 1] = ndimage.generate_binary_structure(2, 1)
    outline = body & ~ndimage.binary_erosion(body, structure=in_plane)
    for s in (0, 9, 4):
        a, rising = phase_amplitude(s)
        u = ph.displacement(x, a, rising).reshape(*g.shape, 3)
        assert np.abs(u).max() > (0.5 if a > 0.5 else 0.05)
        jac = np.empty(g.shape + (3, 3))
        for i in range(3):
            grads = np.gradient(u[..., i], g.voxel_size_cm)
            for j in range(3):
                jac[..., i, j] = grads[j] + (i == j)
        det = np.linalg.det(jac)
        assert det.min() > 0.0
        assert np.abs(u[masks["spine"]]).max() == 0.0
        assert np.abs(u[outline]).max() == 0.0
        heart_u = np.linalg.norm(u[masks["heart"]], axis=1)
        V = np.linalg.norm(ph.deformation.vector(a, rising))
        frac = ph.anatomy.heart_motion_fraction
        assert heart_u.max() <= frac * V + 1e-9 and heart_u.min() >= 0.5 * frac * V
        # the exact Jacobian (rank-one gradient) agrees with the numerical one
        inner = det > 0.0
        jx = ph.deformation.jacobian(x, a, rising).reshape(g.shape)
        assert np.abs(jx - det)[inner].mean() < 3e-3   # np.gradient: second order on 0.3 cm
        assert jx.min() > 0.0
    # inverse and forward maps agree
    idx = np.flatnonzero(masks["right lung"].ravel())[::50]
    X = ph.from_phase(g.centres(idx), 0)
    np.testing.assert_allclose(ph.to_phase(X, 0), g.centres(idx), atol=1e-5)


def test_phases_distinct_with_hysteresis(tiny):
    dens = [tiny.density(s) for s in range(N_PHASES)]
    for i in range(N_PHASES):
        for j in range(i + 1, N_PHASES):
            assert not np.array_equal(dens[i], dens[j]), (i, j)
    # same amplitude 0.7 on the falling (1) and rising (8) halves: different anatomy
    assert phase_amplitude(1)[0] == phase_amplitude(8)[0]
    p = tiny.grid.centres(np.flatnonzero(tiny.roi_masks(0)["CTV"].ravel()))
    d18 = np.linalg.norm(tiny.pull_points(1, p) - tiny.pull_points(8, p), axis=1)
    assert d18.min() > 0.05
    # the chest wall does not move, the tumour does: WEPL of a lateral beam changes
    m = tiny.roi_masks(0)
    assert np.array_equal(m["body"], tiny.roi_masks(5)["body"])
    assert not np.array_equal(m["CTV"], tiny.roi_masks(5)["CTV"])


def test_pull_points(tiny):
    p = tiny.grid.centres(np.flatnonzero(tiny.roi_masks(0)["CTV"].ravel()))
    np.testing.assert_array_equal(tiny.pull_points(tiny.reference_phase, p), p)
    q = tiny.pull_points(5, p)
    # from end-inhale to end-exhale the tumour moves superiorly (+z), by about the motion
    dz = q[:, 2] - p[:, 2]
    assert dz.min() > 0
    assert abs(np.linalg.norm(q - p, axis=1).mean() - tiny.motion_measure_cm()) < 0.05
    # a point outside the lungs does not move
    far = np.array([[0.0, -5.5, 0.0]])   # spine
    np.testing.assert_array_equal(tiny.pull_points(5, far), far)


def test_rigid_translation_pull_points(rigid):
    ph, shift = rigid
    p = ph.grid.centres(np.arange(0, ph.grid.n_voxels, 997))
    a_ref = phase_amplitude(ph.reference_phase)[0]
    for s in range(N_PHASES):
        expected = p + (phase_amplitude(s)[0] - a_ref) * shift
        np.testing.assert_allclose(ph.pull_points(s, p), expected, atol=1e-9)


def test_calibration_hits_targets(tiny):
    cfg = load_phantom_config("tiny")
    assert abs(tiny.ctv_volume_cm3(0) / cfg.patient.ctv_volume_cm3 - 1) < 0.02
    assert abs(tiny.motion_measure_cm() / cfg.patient.motion_cm - 1) < 0.05
    # a different target moves the solution
    other = dataclasses.replace(cfg, patient=dataclasses.replace(cfg.patient, motion_cm=0.5))
    ph = build_phantom(other)
    assert abs(ph.motion_measure_cm() - 0.5) < 0.025


def test_anatomy_config_errors():
    with pytest.raises(ConfigError, match="anatomy.bogus"):
        build_phantom(_cfg(bogus=1.0))
    with pytest.raises(ConfigError, match="anatomy.voxel_size_cm"):
        build_phantom(_cfg(voxel_size_cm=-1.0))
    with pytest.raises(ConfigError, match="grid_size_cm"):
        build_phantom(_cfg(grid_size_cm=[1.0, 2.0]))
    with pytest.raises(ConfigError, match="invertible"):
        build_phantom(_cfg(heart_transition_cm=0.3))


def test_lung_mass_conserved_and_volume_grows(tiny):
    """Lung density follows the deformation: mass conserved within 1 % on every phase (the
    voxelised boundary is the only error), volume larger at end-inhale than at end-exhale."""
    g = tiny.grid
    vv = g.voxel_volume_cm3
    x = g.centres()
    rest = tiny.regions(x)
    lung0 = rest["right lung"] | rest["left lung"]
    mass_rest = tiny.anatomy.density_lung * lung0.sum() * vv      # undeformed (a = 0)
    vols = []
    for s in range(N_PHASES):
        m = tiny.roi_masks(s, include_itv=False)
        lung = m["right lung"] | m["left lung"]
        lung &= ~m["CTV"]
        mass = float(tiny.density(s)[lung].astype(float).sum()) * vv
        mass_rest_s = mass_rest - tiny.anatomy.density_lung * float(
            (rest["CTV"] & lung0).sum()) * vv
        assert abs(mass / mass_rest_s - 1.0) < 0.01, (s, mass, mass_rest_s)
        vols.append(lung.sum() * vv)
    assert vols[0] > 1.03 * vols[5] and vols[9] > vols[7] > vols[5]
    # and the density is exactly rho_lung / det grad phi at each lung voxel's material point
    a, rising = phase_amplitude(0)
    idx = np.flatnonzero((tiny.roi_masks(0)["healthy lung"]).ravel())[::37]
    X = tiny.from_phase(g.centres(idx), 0)
    J = tiny.deformation.jacobian(X, a, rising)
    assert J.max() > 1.05
    np.testing.assert_allclose(tiny.density(0).ravel()[idx], 0.26 / J, rtol=1e-6)


def test_diaphragm_moves_by_the_motion_scale(tiny):
    """At amplitude 1 the dome top and the liver under it move by exactly S inferiorly."""
    ph = tiny
    S = ph.deformation.scale_cm
    cxy, _, _, _, top = ph.lung_footprints()[0]
    dome = np.array([[cxy[0], cxy[1], top]])
    liver = np.array([[cxy[0], cxy[1], top - 2.0]])
    for rising in (False, True):
        for p in (dome, liver):
            u = ph.displacement(p, 1.0, rising)[0]
            assert abs(u[2] + S) < 1e-9
    # in the images: the lung-liver boundary above the footprint centre drops by 0.8 S
    # (phase 5, a = 0.1 -> phase 0, a = 0.9) to within a voxel
    i, j = np.rint(ph.grid.to_index_coords(dome)[0][:2]).astype(int)
    z = ph.grid.axis_cm(2)

    def dome_height(s):
        return z[np.flatnonzero(ph.roi_masks(s)["liver"][i, j, :]).max()]
    drop = dome_height(5) - dome_height(0)
    assert abs(drop - 0.8 * S) <= ph.grid.voxel_size_cm + 1e-9
    # the spine and the body outline stay still
    assert ph.displacement(np.array([[0.0, -5.5, 0.0]]), 1.0, False).max() == 0.0


def test_every_roi_nonempty_on_every_phase(tiny):
    for s in range(N_PHASES):
        for name, m in tiny.roi_masks(s).items():
            assert m.any(), (s, name)


def test_motion_factor_scales_the_motion():
    cfg = load_phantom_config("tiny")
    base = build_phantom(cfg)
    half = build_phantom(cfg, motion_factor=0.5)
    assert half.calibration["motion_scale_factor"] == 0.5
    assert abs(half.deformation.scale_cm / base.deformation.scale_cm - 0.5) < 1e-12
    assert half.tumour.radius_cm == base.tumour.radius_cm
    assert abs(half.motion_measure_cm() / base.motion_measure_cm() - 0.5) < 0.05


def test_lung_texture_moments_and_integral_scale():
    """The texture has mean 1 and the configured sd at arbitrary points (not only on its
    lattice), and the variance of its line integral over L >> ell is sd^2 L ell, the formula
    the docstring gives for the spread of the water-equivalent depth through textured lung."""
    from ipao.model.anatomy import LungTexture

    sd, ell, pitch = 0.1, 0.6, 0.15
    lo, hi = np.zeros(3), np.array([32.0, 24.0, 24.0])
    tex = LungTexture(sd, ell, 7, lo, hi, pitch)
    rng = np.random.default_rng(0)
    tau = tex(rng.uniform(lo + 1, hi - 1, size=(200_000, 3)))
    assert tau.min() > 0.0
    assert abs(tau.mean() - 1.0) < 0.01
    assert abs(tau.std() / sd - 1.0) < 0.08, tau.std()
    # line integrals along x, 6 cm (10 ell) long, on lines 2 cm apart (> 3 ell: independent)
    L, step = 6.0, pitch / 2
    xs = np.arange(1.0, 31.0, step)
    ints = []
    for y in np.arange(1.0, 23.5, 2.0):
        for z in np.arange(1.0, 23.5, 2.0):
            v = tex(np.column_stack([xs, np.full_like(xs, y), np.full_like(xs, z)]))
            n = int(round(L / step))
            for k in range(len(xs) // n):
                ints.append(v[k * n:(k + 1) * n].sum() * step)
    # 720 independent integrals: a 5 % standard error; interpolation between the lattice nodes
    # lengthens the scale by a few per cent (measured 0.99-1.17 on three seeds at 320 lines)
    ratio = np.var(ints) / (sd**2 * L * ell)
    assert 0.8 < ratio < 1.25, (ratio, len(ints))


def test_lung_texture_moves_with_the_lung_and_keeps_its_mass():
    """With texture, the density of a phase is rho_lung tau(X) / det grad phi at each lung
    voxel's material point, the lung's mass is conserved on every phase, and the undeformed
    lung voxels vary by about the configured sd; sd = 0 leaves the smooth lung."""
    assert build_phantom(load_phantom_config("tiny")).lung_texture is None
    sd = 0.3
    ph = build_phantom(_cfg(lung_texture_sd=sd, lung_texture_length_cm=0.8))
    assert ph.lung_texture is not None
    g, vv = ph.grid, ph.grid.voxel_volume_cm3
    rest = ph.regions(g.centres())
    lung0 = (rest["right lung"] | rest["left lung"]) & ~rest["CTV"]
    d0 = ph.density_at(g.centres(), rest)
    rel = d0[lung0] / ph.anatomy.density_lung
    assert abs(rel.std() / sd - 1.0) < 0.15 and abs(rel.mean() - 1.0) < 0.03
    mass0 = float(d0[lung0].sum()) * vv
    for s in (0, 4, 7):
        m = ph.roi_masks(s, include_itv=False)
        lung = (m["right lung"] | m["left lung"]) & ~m["CTV"]
        mass = float(ph.density(s)[lung].astype(float).sum()) * vv
        assert abs(mass / mass0 - 1.0) < 0.015, (s, mass, mass0)
    a, rising = phase_amplitude(0)
    idx = np.flatnonzero((ph.roi_masks(0)["healthy lung"]).ravel())[::37]
    X = ph.from_phase(g.centres(idx), 0)
    J = ph.deformation.jacobian(X, a, rising)
    np.testing.assert_allclose(ph.density(0).ravel()[idx], 0.26 * ph.lung_texture(X) / J,
                               rtol=1e-5)
    with pytest.raises(ConfigError, match="lung_texture_length_cm"):
        build_phantom(_cfg(lung_texture_sd=0.3, lung_texture_length_cm=0.2))
