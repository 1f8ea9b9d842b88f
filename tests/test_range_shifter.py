"""The range shifter of the beam model (issue 33 item 3; docs/method.md §4.2)."""

import math

import numpy as np
import pytest

from ipao.core.errors import ConfigError
from ipao.dose import load_default_beam_model
from ipao.dose.range_shifter import RangeShifter, auto_thickness_cm, theta0_highland_rad
from ipao.dose.water import water_beam_summary

BM = load_default_beam_model()


@pytest.mark.parametrize("wet_cm", [1.0, 2.5, 3.5])
@pytest.mark.parametrize("energy_mev", [70.0, 100.0, 160.0])
def test_shifted_range_is_the_unshifted_minus_the_thickness(energy_mev, wet_cm):
    """R80 (and R20) of the depth dose in water with the slab = without it minus its WET,
    within 0.1 mm; the distal fall-off is unchanged (the slab straggles like water)."""
    open_ = water_beam_summary(energy_mev, BM)
    shifted = water_beam_summary(energy_mev, BM.with_range_shifter(RangeShifter(wet_cm)))
    assert abs(open_.r80_mm - shifted.r80_mm - 10 * wet_cm) <= 0.1
    assert abs(open_.r20_mm - shifted.r20_mm - 10 * wet_cm) <= 0.1
    assert abs(open_.distal_falloff_mm - shifted.distal_falloff_mm) <= 0.1


@pytest.mark.parametrize("distance_cm", [10.0, 30.0, 50.0])
@pytest.mark.parametrize("energy_mev", [70.0, 120.0])
def test_spot_size_at_the_isocentre_grows_as_the_formula_says(energy_mev, distance_cm):
    """sigma_air with the slab = sqrt(sigma_air^2 + sigma_RS^2); sigma_RS of a 2 cm slab is
    Highland's projected angle times the lever arm (d + t/2) within 3 % (the Fermi-Eyges
    integral the model uses reduces to it for a slab thin against the drift), and grows
    linearly with the drift."""
    t = 2.0
    rs = RangeShifter(t, distance_cm)
    sig = rs.sigma_at_isocentre_cm(energy_mev)
    thin = theta0_highland_rad(energy_mev, t) * (distance_cm + 0.5 * t)
    assert sig == pytest.approx(thin, rel=0.03)
    widened = BM.with_range_shifter(rs).sigma_air_at(energy_mev)
    assert widened == pytest.approx(math.hypot(BM.sigma_air_at(energy_mev), sig), rel=1e-12)
    # and in the pencil-beam table both engines read
    table = water_beam_summary(energy_mev, BM.with_range_shifter(rs))
    assert table.sigma_air_mm == pytest.approx(10 * widened, rel=1e-9)
    farther = RangeShifter(t, distance_cm + 10.0).sigma_at_isocentre_cm(energy_mev)
    assert farther - sig == pytest.approx(theta0_highland_rad(energy_mev, t) * 10.0, rel=0.05)


def test_fluence_and_validation():
    rs = RangeShifter(3.0)
    r0 = 4.08   # about 70 MeV's range
    assert rs.fluence_factor(70.0) == pytest.approx((1 + 0.012 * (r0 - 3)) / (1 + 0.012 * r0),
                                                    rel=1e-3)
    shifted = BM.with_range_shifter(rs)
    assert shifted.protons_per_mu_at(70.0) < BM.protons_per_mu_at(70.0)
    assert BM.range_shifter is None and shifted.name == BM.name
    with pytest.raises(ConfigError, match="stops a 70 MeV beam"):
        BM.with_range_shifter(RangeShifter(4.5)).sigma_air_at(70.0)
    with pytest.raises(ConfigError, match="wet_cm must be in"):
        RangeShifter(0.0)
    assert auto_thickness_cm(2.01, 4.08) == 2.5 and auto_thickness_cm(4.0, 4.08) == 0.5


@pytest.mark.parametrize("engine", ["pencil-v1", "pencil-v2"])
def test_both_engines_see_the_shifter(engine):
    """A spot into a water box through a 3 cm slab: the depth of the dose maximum moves up by
    3 cm (within a voxel) in both engines, through the common table path."""
    from ipao.dose import field_dose_influence
    from ipao.model.geometry import Grid

    g = Grid(shape=(120, 9, 9), voxel_size_cm=0.1, origin_cm=(-6.0, -0.4, -0.4))
    rsp = np.ones(g.shape, np.float32)
    pts = g.centres(np.ravel_multi_index((np.arange(120), np.full(120, 4), np.full(120, 4)),
                                         g.shape))
    iso = np.zeros(3)
    peaks = []
    for bm in (BM, BM.with_range_shifter(RangeShifter(3.0))):
        d = field_dose_influence(rsp, g, 270.0, iso, [0.0], [0.0], [100.0], pts, bm,
                                 engine=engine).toarray()[:, 0]
        assert 5 < np.argmax(d) < 115   # the peak inside the box
        peaks.append(float(pts[np.argmax(d), 0]))
    assert abs(abs(peaks[0] - peaks[1]) - 3.0) <= 0.15


def test_a_phantom_plan_with_a_range_shifter():
    """[plan] range_shifter_wet_cm on tiny: the same layer depths in the patient, each nominal
    energy reaching its depth plus the slab; the field's beam model carries the slab; a field
    too shallow for the machine without one is refused, naming the key."""
    from dataclasses import replace

    from builds import built

    from ipao.dose import energy_from_range
    from ipao.dose.plan_geometry import build_plan_geometry, plan_config

    cfg, ph, plan = built("tiny")
    pc = replace(plan_config(cfg), range_shifter_wet_cm=(2.0,))
    shifted = build_plan_geometry(ph, pc)
    assert np.array_equal(np.unique(shifted.depth_cm), np.unique(plan.depth_cm))
    assert np.allclose(shifted.energy_mev, energy_from_range(shifted.depth_cm + 2.0))
    assert shifted.field_beam_model(0, BM).range_shifter.wet_cm == 2.0
    assert plan.field_beam_model(0, BM) is BM
    # a machine whose lowest energy is deeper than tiny's shallowest layer
    deep = type(BM)(energy_mev=[120.0, 230.0], sigma_air_cm=[0.4, 0.3], sigma_e_mev=[0.5, 1.0],
                    protons_per_mu=[1e8, 1e8], name="deep")
    with pytest.raises(ConfigError, match=r"range_shifter_wet_cm, one value per field"):
        build_plan_geometry(ph, plan_config(cfg), beam_model=deep)
    auto = build_plan_geometry(ph, plan_config(cfg), beam_model=deep, auto_range_shifter=True)
    assert auto.range_shifter_wet_cm[0] > 0 and auto.energy_mev.min() >= 120.0 - 1e-9
