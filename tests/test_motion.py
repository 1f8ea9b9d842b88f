"""Breathing model, scenario sampling, phase binning and the predictor (docs/method.md §3)."""

import numpy as np
import pytest

from ipao.core.config import BreathingModel
from ipao.model.motion import (
    CycleSampler,
    FieldBreathing,
    lujan,
    nominal_scenario,
    phase_of,
)
from ipao.model.prediction import Predictor

B = BreathingModel()


def test_lujan_shape():
    t = np.array([0.0, 1000.0, 2000.0])
    np.testing.assert_allclose(lujan(t, 1.0, 4000.0, 1), [0.0, 0.5, 1.0], atol=1e-12)
    assert lujan(1000.0, 2.0, 4000.0, 2) == pytest.approx(2.0 * 0.25)


@pytest.mark.parametrize("n", [1, 2, 3])
def test_every_phase_in_order_over_one_cycle(n):
    tau = 3700.0
    sig = FieldBreathing(np.array([1.0]), np.array([tau]), np.array([n]))
    t = np.linspace(0, tau, 20001, endpoint=False)
    ph = sig.phase_at(t)
    runs = ph[np.r_[True, ph[1:] != ph[:-1]]]
    np.testing.assert_array_equal(runs, [5, 6, 7, 8, 9, 0, 1, 2, 3, 4])


def test_binning_edges_and_hysteresis():
    a = np.array([0.0, 0.19, 0.2, 0.5, 0.79, 0.8, 1.0])
    np.testing.assert_array_equal(phase_of(a, np.ones(7, bool)), [5, 5, 6, 7, 8, 9, 9])
    np.testing.assert_array_equal(phase_of(a, np.zeros(7, bool)), [4, 4, 3, 2, 1, 0, 0])


def test_truncation_bounds_and_moments():
    s = CycleSampler(3.2, 0.26, B, seed=11, phantom="P114")
    sig = s.field_signal(0, 0, cover_ms=3200.0 * 100000)  # about 1e5 cycles
    amp, tau, n = sig.amplitude, sig.period_ms, sig.shape_n
    assert amp.size >= 99000
    assert amp.min() >= 1 - 2 * 0.05 and amp.max() <= 1 + 2 * 0.05
    assert tau.min() >= 3200 - 2 * 260 and tau.max() <= 3200 + 2 * 260
    assert set(np.unique(n)) == {1, 2, 3}
    # truncated at +-2 sd: the sd shrinks to 0.8796 sd; mean unchanged
    k = np.sqrt(amp.size)
    assert abs(amp.mean() - 1.0) < 4 * 0.044 / k
    assert abs(tau.mean() - 3200) < 4 * 230 / k
    assert tau.std() == pytest.approx(0.8796 * 260, rel=0.02)
    assert amp.std() == pytest.approx(0.8796 * 0.05, rel=0.02)
    for v in (1, 2, 3):
        assert abs(np.mean(n == v) - 1 / 3) < 0.01


def test_same_seed_same_cycles_and_prefix_stable():
    s = CycleSampler(3.7, 0.42, B, seed=7, phantom="P101")
    a = s.scenario(3, np.array([20000.0, 50000.0]))
    b = s.scenario(3, np.array([60000.0, 50000.0]))
    c = CycleSampler(3.7, 0.42, B, seed=8, phantom="P101").scenario(3, np.array([20000.0, 50000.0]))
    k = a.fields[0].period_ms.size
    np.testing.assert_array_equal(a.fields[0].period_ms, b.fields[0].period_ms[:k])
    np.testing.assert_array_equal(a.fields[1].amplitude, b.fields[1].amplitude)
    assert not np.array_equal(a.fields[0].period_ms, c.fields[0].period_ms[:k])
    assert a.fields[0].duration_ms > 20000.0
    # different phantoms do not share scenarios
    d = CycleSampler(3.7, 0.42, B, seed=7, phantom="P111").scenario(3, np.array([20000.0]))
    assert not np.array_equal(d.fields[0].period_ms[:3], a.fields[0].period_ms[:3])


def test_nominal_scenario():
    sc = nominal_scenario(3.7, np.array([10000.0]), B)
    f = sc.fields[0]
    assert np.all(f.amplitude == 1.0) and np.all(f.shape_n == 2) and np.all(f.period_ms == 3700.0)
    assert f.duration_ms > 10000.0


def _predict(predictor, scenario, now, t):
    """Phases of field-0 spots at times ``t`` predicted at ``now`` of field 0."""
    seen = predictor.observe(scenario, 0, now, np.zeros(1))
    return predictor.predict(seen, np.zeros(t.size, int), t)


def _future_times(now, tau, m=400):
    return now + np.linspace(0.0, 3.0 * tau, m)


def test_predictor_exact_in_nominal_scenario():
    sc = nominal_scenario(3.7, np.array([40000.0]), B)
    pred = Predictor("study", 3.7)
    for now in (0.0, 500.0, 1849.0, 2100.0, 7777.0, 15000.0):
        t = _future_times(now, 3700.0)
        got = _predict(pred, sc, now, t)
        np.testing.assert_array_equal(got, sc.phase_at(np.zeros(t.size, int), t))


def test_predictor_wrong_when_period_is_shorter():
    tau = 2800.0  # true period shorter than mu_tau = 3.7 s
    sig = FieldBreathing(np.full(20, 1.0), np.full(20, tau), np.full(20, 2))
    from ipao.model.motion import BreathingScenario
    sc = BreathingScenario((sig,))
    now = 1000.0
    t = _future_times(now, tau)
    truth = sc.phase_at(np.zeros(t.size, int), t)
    got = _predict(Predictor("study", 3.7), sc, now, t)
    assert np.mean(got == truth) < 0.7
    # near-term prediction is still right: the current phase is known
    assert got[0] == truth[0]
    oracle = _predict(Predictor("oracle", 3.7), sc, now, t)
    np.testing.assert_array_equal(oracle, truth)
    adapt = _predict(Predictor("adaptive-period", 3.7), sc, 3 * tau + now, t + 3 * tau)
    truth_late = sc.phase_at(np.zeros(t.size, int), t + 3 * tau)
    assert np.mean(adapt == truth_late) > 0.95


def test_unknown_predictor_is_user_error():
    from ipao.core.errors import IpaoError
    with pytest.raises(IpaoError, match="unknown predictor"):
        Predictor("psychic", 3.7)


def test_predictor_view_cannot_see_the_future():
    """A non-oracle predictor's view of the breathing raises on any question about after now."""
    from ipao.model.prediction import LookAheadError
    sc = nominal_scenario(3.7, np.array([40000.0, 40000.0]), B)
    now = 5000.0
    seen = Predictor("study", 3.7).observe(sc, 0, now, np.zeros(2))
    np.testing.assert_array_equal(seen.phase_at(0, [0.0, now]), sc.fields[0].phase_at([0.0, now]))
    with pytest.raises(LookAheadError):
        seen.phase_at(0, [now + 1.0])
    with pytest.raises(LookAheadError):
        seen.phase_at(1, [0.0])          # the next field has not started
    with pytest.raises(LookAheadError):
        seen.true_phases(np.zeros(1, int), np.array([now + 100.0]))
    # the oracle's view is the only one that may look ahead
    oracle = Predictor("oracle", 3.7).observe(sc, 0, now, np.zeros(2))
    t = np.array([now + 100.0, now + 2000.0])
    np.testing.assert_array_equal(oracle.true_phases(np.zeros(2, int), t), sc.phase_at(np.zeros(2, int), t))
    # completed cycles: only those that ended by now (5000 ms at tau = 3700 ms: one)
    np.testing.assert_array_equal(seen.completed_periods_ms(), [3700.0])


def test_cycles_table_round_trips_through_the_one_reader():
    """The cycles table written by evaluate and `ipao scenarios` reads back as the same scenarios."""
    from ipao.model.motion import CycleSampler, cycles_table, scenarios_from_cycles
    sampler = CycleSampler(3.2, 0.26, B, 99, "P114")
    cover = np.array([30000.0, 50000.0])
    scen = [sampler.scenario(i, cover) for i in (0, 3, 7)]
    table = cycles_table(scen)
    back = scenarios_from_cycles(table, n_fields=2)
    assert [s.index for s in back] == [0, 3, 7]
    t = np.linspace(0.0, 29000.0, 777)
    for a, b in zip(scen, back, strict=True):
        for f in range(2):
            np.testing.assert_allclose(b.fields[f].period_ms, a.fields[f].period_ms, rtol=1e-15)
            np.testing.assert_array_equal(b.fields[f].phase_at(t), a.fields[f].phase_at(t))
    assert scenarios_from_cycles(table, n_fields=3) == []   # incomplete scenarios are dropped
