"""Plan geometry (ipao.dose.plan_geometry) and the matching numbers of the three study phantoms."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from builds import built, forget

from ipao.core.config import load_phantom_config
from ipao.core.errors import ConfigError
from ipao.dose import csda_range_cm, load_default_beam_model
from ipao.dose.plan_geometry import PlanGeometry, build_plan_geometry, is_delivery_ordered
from ipao.model.delivery import delivery_order


@pytest.fixture(scope="module", autouse=True)
def _free_the_phantoms():
    """The study phantoms are shared with test_phantom.py (builds.py); freed after this module."""
    yield
    forget()


# a study phantom's build with its plan geometry takes 20-90 s: make test-all (slow)
PATIENTS = [pytest.param(n, marks=pytest.mark.slow) for n in ("P101", "P111", "P114")]


@pytest.mark.parametrize("name", PATIENTS)
def test_matching_numbers(name):
    cfg, ph, plan = built(name)
    p = cfg.patient
    assert abs(ph.ctv_volume_cm3(0) / p.ctv_volume_cm3 - 1) <= 0.02
    assert abs(ph.motion_measure_cm() / p.motion_cm - 1) <= 0.05
    # the table counts the filtered plan; filtering only removes spots, so the initial grid
    # must be larger (the filtered count itself is checked by `ipao optimize`)
    assert plan.n_spots > p.target_spots
    assert len(plan.gantry_deg) == 3


@pytest.mark.parametrize("name", ["tiny", pytest.param("P101", marks=pytest.mark.slow)])
def test_spot_table(name):
    cfg, ph, plan = built(name)
    n = plan.n_spots
    assert plan.field.dtype == np.int32 and plan.layer.dtype == np.int32
    for a in (plan.energy_mev, plan.y_cm, plan.z_cm):
        assert a.shape == (n,) and np.all(np.isfinite(a))
    # delivery order: the lead's permutation leaves it unchanged, and the independent check agrees
    np.testing.assert_array_equal(delivery_order(plan.field, plan.energy_mev, plan.y_cm, plan.z_cm),
                                  np.arange(n))
    assert is_delivery_ordered(plan)
    # global layer index: starts at 0, steps of 1, one energy and one field per layer
    assert plan.layer[0] == 0 and set(np.diff(plan.layer)) <= {0, 1}
    for lay in np.unique(plan.layer):
        sel = plan.layer == lay
        assert np.ptp(plan.energy_mev[sel]) == 0 and np.ptp(plan.field[sel]) == 0
    # energies inside the machine, from the range-energy inverse of the layer depth
    lo, hi = load_default_beam_model().energy_range_mev
    assert plan.energy_mev.min() >= lo and plan.energy_mev.max() <= hi
    np.testing.assert_allclose(csda_range_cm(plan.energy_mev), plan.depth_cm, rtol=1e-6)
    # regular lateral grid anchored at the isocentre; layers spaced as configured
    sp_ = plan.config.spot_spacing_cm
    for a in (plan.y_cm, plan.z_cm):
        np.testing.assert_allclose(a / sp_, np.rint(a / sp_), atol=1e-9)
    for f in range(len(plan.gantry_deg)):
        depths = np.unique(plan.depth_cm[plan.field == f])
        np.testing.assert_allclose(np.diff(depths), plan.config.layer_spacing_cm, rtol=1e-9)
    # isocentre = reference-phase CTV centroid
    np.testing.assert_allclose(plan.isocentre_cm, ph.ctv_centroid_cm(ph.reference_phase))


def test_spots_cover_the_itv_projection():
    cfg, ph, plan = built("tiny")
    from ipao.model.geometry import beam_lateral_axes
    u, w = beam_lateral_axes(plan.gantry_deg[0])
    itv = ph.grid.centres(np.flatnonzero(ph.itv_mask().ravel())) - plan.isocentre_cm
    spots = np.stack([plan.y_cm, plan.z_cm], axis=1)
    bev = np.stack([itv @ u, itv @ w], axis=1)
    nearest = np.min(np.linalg.norm(bev[:, None, :] - spots[None, :, :], axis=2), axis=1)
    assert nearest.max() <= plan.config.spot_spacing_cm * np.sqrt(0.5) + 1e-9
    # the margin reaches beyond the ITV projection
    assert np.abs(plan.y_cm).max() > np.abs(bev[:, 0]).max()


def test_order_checker_can_fail():
    _, _, plan = built("tiny")
    rng = np.random.default_rng(0)
    perm = rng.permutation(plan.n_spots)
    shuffled = dataclasses.replace(plan, **{k: getattr(plan, k)[perm] for k in
                                            ("field", "layer", "energy_mev", "y_cm", "z_cm",
                                             "depth_cm")})
    assert isinstance(shuffled, PlanGeometry)
    assert not is_delivery_ordered(shuffled)


def test_plan_config_errors():
    cfg = load_phantom_config("tiny")
    ph = built("tiny")[1]
    with pytest.raises(ConfigError, match="plan.spot_spacing_cm"):
        build_plan_geometry(ph, dataclasses.replace(cfg, plan={**cfg.plan, "spot_spacing_cm": 0.0}))
    with pytest.raises(ConfigError, match="plan.nope"):
        build_plan_geometry(ph, dataclasses.replace(cfg, plan={**cfg.plan, "nope": 1}))
