"""Beyond the study (issue #17): delivery-time uncertainty, irregular and recorded breathing, the
adaptive predictor (docs/method.md §3.7, §5.1, §8)."""

import dataclasses
import json
import subprocess
import sys

import numpy as np
import pandas as pd
import pytest

from ipao.core.config import IrregularMotion, TimingUncertainty, load_experiment_config
from ipao.core.errors import IpaoError
from ipao.core.store import read_plan, read_spot_data
from ipao.dose.products import PhaseStack
from ipao.evaluate.replay import replay
from ipao.evaluate.runner import evaluate_file
from ipao.model.delivery import (
    SpotTiming,
    TimingSampler,
    layer_ends,
    scenario_cover_ms,
    spot_start_times,
)
from ipao.model.motion import (
    CycleSampler,
    FieldBreathing,
    IrregularSampler,
    RecordedScenarios,
    nominal_scenario,
    phase_of,
    read_motion_trace,
)
from ipao.model.prediction import LookAheadError, Predictor
from ipao.optimize.ipao import experiment_ipao_settings, run_ipao
from ipao.optimize.objectives import ObjectiveSet
from synthetic import make_spot_data

CFG = load_experiment_config()
IPAO = [sys.executable, "-m", "ipao.cli.main"]
STUDY_LAW = dict(amplitude_mean=CFG.breathing.amplitude_mean, amplitude_sd=CFG.breathing.amplitude_sd,
                 amplitude_truncation_sd=CFG.breathing.truncation_sd)


def _weights(n, seed=3):
    return np.random.default_rng(seed).uniform(0.02, 1.5, n)


# ---- delivery-time uncertainty (docs/method.md §5.1) ----------------------------------------


def test_zero_uncertainty_gives_the_nominal_times_bit_for_bit():
    data = make_spot_data(n_layers=5, n_fields=2)
    s = data.spots
    w = _weights(len(s))
    none = TimingUncertainty(energy_switch_sd_ms=0.0, dose_rate_sd=0.0)
    true = TimingSampler(none, CFG.timing.energy_switch_ms, data.name).draw(7, s)
    assert np.all(true.alpha_scale == 1.0) and np.all(true.switch_ms == 1230.0)
    nominal = spot_start_times(w, s.field, s.layer, s.y_cm, s.z_cm, CFG.timing)
    np.testing.assert_array_equal(
        spot_start_times(w, s.field, s.layer, s.y_cm, s.z_cm, CFG.timing, true), nominal)
    # replay and IPAO, with either controller clock: the same delivery bit for bit
    stack = PhaseStack(data.dose_influence)
    scen = CycleSampler(data.mean_period_s, data.sd_period_s, CFG.breathing, 11, data.name).scenario(
        0, scenario_cover_ms(s, [w], CFG.timing))
    a, b = replay(stack, s, w, scen, CFG.timing), replay(stack, s, w, scen, CFG.timing, true=true)
    np.testing.assert_array_equal(a.dose, b.dose)
    np.testing.assert_array_equal(a.field_duration_ms, b.field_duration_ms)
    objset = ObjectiveSet.from_spot_data(CFG, data)
    settings = experiment_ipao_settings(CFG, Predictor("study", data.mean_period_s))
    ref = run_ipao(stack, s, objset, w, scen, CFG.timing, settings)
    for clock in ("nominal", "retime"):
        got = run_ipao(stack, s, objset, w, scen, CFG.timing,
                       dataclasses.replace(settings, clock=clock), true=true)
        np.testing.assert_array_equal(got.dose, ref.dose)
        np.testing.assert_array_equal(got.start_ms, ref.start_ms)
        np.testing.assert_array_equal(got.layers["signal_correct"], ref.layers["signal_correct"])


def test_true_switch_times_shift_the_later_layers_by_their_deviation():
    data = make_spot_data(n_layers=4)
    s = data.spots
    w = _weights(len(s))
    gamma = np.array([1230.0 + 250.0, 1230.0 - 90.0, 1230.0 + 40.0, 1230.0])
    true = SpotTiming(gamma[s.layer], np.ones(len(s)))
    shift = (spot_start_times(w, s.field, s.layer, s.y_cm, s.z_cm, CFG.timing, true)
             - spot_start_times(w, s.field, s.layer, s.y_cm, s.z_cm, CFG.timing))
    want = np.r_[0.0, np.cumsum(gamma - 1230.0)][s.layer]  # all switches before the spot's layer
    np.testing.assert_allclose(shift, want, atol=1e-9)
    # a dose-rate factor scales each spot's irradiation time alpha(x) x, nothing else
    scale = np.full(len(s), 1.2)
    t = spot_start_times(w, s.field, s.layer, s.y_cm, s.z_cm, CFG.timing, SpotTiming(np.full(len(s), 1230.0), scale))
    t0 = spot_start_times(w, s.field, s.layer, s.y_cm, s.z_cm, CFG.timing)
    alpha_x = 2588.986 / (w + 1.256) ** 16.721 * w + 4.995 * w
    np.testing.assert_allclose(np.diff(t) - np.diff(t0), 0.2 * alpha_x[:-1], rtol=1e-9)
    assert layer_ends(s.layer).sum() == 4


def test_timing_draws_truncated_seeded_and_per_layer():
    data = make_spot_data(n_layers=4)
    s = data.spots
    u = TimingUncertainty()
    sampler = TimingSampler(u, 1230.0, "P101")
    draws = [sampler.draw(i, s) for i in range(600)]
    gamma = np.concatenate([d.switch_ms[layer_ends(s.layer)] for d in draws])
    assert gamma.min() >= 1230.0 - 300.0 and gamma.max() <= 1230.0 + 300.0
    assert abs(gamma.mean() - 1230.0) < 10.0          # 2400 draws: se of the mean ~2 ms
    assert 90.0 < gamma.std() < 105.0                 # sd of N(0, 100) truncated at 3 sd: 98.7
    # one dose-rate factor per layer
    d0 = draws[0]
    for layer in range(4):
        assert np.unique(d0.alpha_scale[s.layer == layer]).size == 1
    # same scenario, same draw; another phantom or scenario, another draw
    np.testing.assert_array_equal(sampler.draw(5, s).switch_ms, draws[5].switch_ms)
    assert not np.array_equal(draws[5].switch_ms, draws[6].switch_ms)
    assert not np.array_equal(TimingSampler(u, 1230.0, "P111").draw(5, s).switch_ms, draws[5].switch_ms)
    per_spot = TimingSampler(dataclasses.replace(u, dose_rate_per="spot"), 1230.0, "P101").draw(0, s)
    assert np.unique(per_spot.alpha_scale).size == len(s)


def test_timing_uncertainty_config_bounds(tmp_path):
    from ipao.core.config import ConfigError, default_experiment_path

    path = tmp_path / "e.toml"
    base = default_experiment_path().read_text()
    path.write_text(base.replace("energy_switch_sd_ms = 100.0", "energy_switch_sd_ms = 500.0"))
    with pytest.raises(ConfigError, match="shortest energy switch"):
        load_experiment_config(path)
    path.write_text(base.replace("dose_rate_sd = 0.05", "dose_rate_sd = 0.4"))
    with pytest.raises(ConfigError, match="dose rate factor must stay positive"):
        load_experiment_config(path)


# ---- irregular breathing (docs/method.md §3.7) ----------------------------------------------


def _irregular(**kw):
    return IrregularSampler(3.7, 0.42, CFG.breathing, 20240501, "P101",
                            dataclasses.replace(IrregularMotion(), **kw), motion_cm=1.2)


def test_irregular_without_drift_pauses_or_wider_amplitude_is_the_study():
    study = CycleSampler(3.7, 0.42, CFG.breathing, 20240501, "P101")
    irr = _irregular(drift_cm_per_min=0.0, pause_probability=0.0, **STUDY_LAW)
    cover = np.array([70000.0, 150000.0])
    t = np.linspace(0.0, 69999.0, 5001)
    for i in (0, 1, 17):
        a, b = study.scenario(i, cover), irr.scenario(i, cover)
        for fa, fb in zip(a.fields, b.fields, strict=True):
            assert fb.regular
            for k in ("amplitude", "period_ms", "shape_n"):
                np.testing.assert_array_equal(getattr(fa, k), getattr(fb, k))
            np.testing.assert_array_equal(fa.phase_at(t), fb.phase_at(t))


def test_irregular_amplitudes_pauses_and_drift():
    irr = _irregular(drift_cm_per_min=0.3, pause_probability=0.2)
    cover = np.array([300000.0])
    fields = [irr.scenario(i, cover).fields[0] for i in range(40)]
    amps = np.concatenate([f.amplitude for f in fields])
    assert amps.max() > 1.2 and amps.min() < 0.8 and amps.max() <= 1.3 + 1e-12  # A in [0.7, 1.3]
    # the same cycles as the study stream would draw (only the amplitude law differs)
    study = CycleSampler(3.7, 0.42, CFG.breathing, 20240501, "P101").scenario(0, cover).fields[0]
    n = min(study.period_ms.size, fields[0].period_ms.size)
    np.testing.assert_array_equal(study.period_ms[:n], fields[0].period_ms[:n])
    pauses = np.concatenate([f.pause_ms for f in fields if f.pause_ms is not None])
    frac = (pauses > 0).mean()
    assert 0.1 < frac < 0.3 and pauses[pauses > 0].min() >= 2000.0 and pauses.max() <= 5000.0
    # in a pause the signal is the baseline, on the falling half: end-exhale (phase 4)
    f = next(f for f in fields if f.pause_ms is not None)
    c = int(np.flatnonzero(f.pause_ms > 0)[0])
    t_pause = f.start_ms[c] + f.period_ms[c] + 0.5 * f.pause_ms[c]
    a, rising = f.state(np.array([t_pause]))
    assert a[0] == pytest.approx(f.drift_per_ms * t_pause, abs=1e-12) and not rising[0]
    # the drift is linear: the signal at every cycle start is the baseline rate x time
    starts = f.start_ms[1:6]
    np.testing.assert_allclose(f.state(starts)[0], f.drift_per_ms * starts, atol=1e-12)
    rates = np.array([60000.0 * g.drift_per_ms * 1.2 for g in fields])  # cm / min
    assert np.abs(rates).max() <= 0.6 + 1e-12 and np.abs(rates).max() > 0.1
    # a longer signal only appends cycles
    longer = irr.scenario(3, np.array([600000.0])).fields[0]
    k = fields[3].amplitude.size
    np.testing.assert_array_equal(longer.amplitude[:k], fields[3].amplitude)
    np.testing.assert_array_equal(longer.pause_ms[:k], fields[3].pause_ms)


# ---- recorded traces (docs/method.md §3.7) ---------------------------------------------------


def _write_trace(path, scenario, cover, dt_ms=0.5):
    rows = []
    for f, fb in enumerate(scenario.fields):
        t = np.arange(0.0, min(cover[f] + 2000.0, fb.duration_ms - 1.0), dt_ms)
        rows.append(pd.DataFrame({"time_s": t / 1000.0, "amplitude": fb.state(t)[0], "field": f}))
    pd.concat(rows).to_csv(path, index=False, float_format="%.17g")


def test_recorded_trace_of_a_study_scenario_reproduces_its_doses(tiny_planned, tmp_path):
    data = read_spot_data(tiny_planned)
    stack = PhaseStack(data.dose_influence)
    plans = {m: read_plan(tiny_planned, m) for m in ("4dro", "ipo", "ipro")}
    cover = scenario_cover_ms(data.spots, [(p.weights, p.spots) for p in plans.values()], CFG.timing)
    study = CycleSampler(data.mean_period_s, data.sd_period_s, CFG.breathing, CFG.seeds.evaluation,
                         data.name).scenario(4, cover)
    _write_trace(tmp_path / "trace.csv", study, cover)
    rec = RecordedScenarios(read_motion_trace(tmp_path / "trace.csv"), 10.0).scenario(0, cover)
    for m, p in plans.items():
        a = replay(stack, data.spots, p.weights, study, CFG.timing, p.spots)
        b = replay(stack, data.spots, p.weights, rec, CFG.timing, p.spots)
        np.testing.assert_array_equal(a.phases, b.phases, err_msg=m)
        np.testing.assert_allclose(b.dose, a.dose, rtol=0, atol=1e-12, err_msg=m)


@pytest.mark.parametrize("text, message", [
    ("time,amplitude\n0,0\n", "no 'time_s' column"),
    ("time_s,amplitude\n0,0\n", "fewer than 2 samples"),
    ("time_s,amplitude\n0,0\n1,x\n", "row 3: amplitude 'x' is not a number"),
    ("time_s,amplitude\n0,0\n1,nan\n", "not finite"),
    ("time_s,amplitude\n0,0\n0,1\n", "increase strictly"),
    ("time_s,amplitude\n0,0\n1,20\n", "beyond"),
    ("time_s,amplitude,field\n0,0,0.5\n1,0,0.5\n", "whole number"),
    ("time_s,amplitude\n0,0\n1\n", "row 3 has 1 values"),
])
def test_bad_trace_one_line_errors(tmp_path, text, message):
    p = tmp_path / "t.csv"
    p.write_text(text)
    with pytest.raises(IpaoError, match=message) as err:
        read_motion_trace(p)
    assert "\n" not in str(err.value)


def test_recorded_trace_too_short_is_refused(tmp_path):
    p = tmp_path / "t.csv"
    t = np.arange(0, 60, 0.1)
    pd.DataFrame({"time_s": t, "amplitude": np.sin(np.pi * t / 4) ** 4}).to_csv(p, index=False)
    src = RecordedScenarios(read_motion_trace(p), 10.0, str(p))
    src.check(3, np.array([30000.0]))
    with pytest.raises(IpaoError, match="use fewer scenarios"):
        src.check(5, np.array([30000.0]))


# ---- the adaptive predictor (docs/method.md §8) ----------------------------------------------


def test_adaptive_predictor_estimates_from_the_past_only():
    cover = np.array([120000.0])
    pred = Predictor("adaptive", 3.7)
    nominal = nominal_scenario(3.7, cover, CFG.breathing)
    view = pred.observe(nominal, 0, 9000.0, np.zeros(1))
    est = pred.adaptive_estimate(view)
    assert est["tau_ms"] == pytest.approx(3700.0, rel=1e-12)
    assert est["amplitude"] == pytest.approx(1.0, abs=2e-3)   # sampled peak of a sin^4 cycle
    assert est["drift_per_ms"] == pytest.approx(0.0, abs=1e-12)
    t = np.linspace(9000.0, 20000.0, 400)
    right = pred.predict(view, np.zeros(t.size, dtype=int), t) == nominal.phase_at(np.zeros(t.size, dtype=int), t)
    assert right.mean() > 0.97
    with pytest.raises(LookAheadError):
        view.amplitude_at(0, np.array([9001.0]))
    # a drifting signal: the baseline rate recovered from the cycle starts
    fb = FieldBreathing(np.full(40, 1.0), np.full(40, 3700.0), np.full(40, 2), None, 2e-5)
    scen = dataclasses.replace(nominal, fields=(fb,))
    est = pred.adaptive_estimate(pred.observe(scen, 0, 4 * 3700.0 + 500.0, np.zeros(1)))
    assert est["drift_per_ms"] == pytest.approx(2e-5, rel=1e-9)
    assert est["amplitude"] == pytest.approx(1.0 + 2e-5 * 1850.0, abs=3e-3)  # peak above the start


def test_adaptive_predictor_runs_in_ipao_without_looking_ahead():
    data = make_spot_data(n_layers=5, n_fields=2)
    s = data.spots
    w = _weights(len(s))
    stack = PhaseStack(data.dose_influence)
    cover = scenario_cover_ms(s, [w], CFG.timing)
    irr = IrregularSampler(data.mean_period_s, data.sd_period_s, CFG.breathing, 5, data.name,
                           dataclasses.replace(IrregularMotion(), pause_probability=0.3), 1.0)
    objset = ObjectiveSet.from_spot_data(CFG, data)
    settings = experiment_ipao_settings(CFG, Predictor("adaptive", data.mean_period_s))
    for i in range(3):
        dl = run_ipao(stack, s, objset, w, irr.scenario(i, cover), CFG.timing, settings)
        assert np.all(dl.weights >= CFG.min_spot_weight_mu)
        assert np.all((dl.layers["signal_correct"] >= 0) & (dl.layers["signal_correct"] <= 1))


# ---- the evaluate stage and the CLI -----------------------------------------------------------


def test_evaluate_models_keep_the_breathing_and_record_themselves(tiny_planned, tmp_path):
    evaluate_file(tiny_planned, tmp_path, n_scenarios=4, progress=False)
    evaluate_file(tiny_planned, tmp_path, n_scenarios=4, progress=False, timing="uncertain",
                  ipao_clock="retime", methods=("4dro", "ipao"))
    evaluate_file(tiny_planned, tmp_path, n_scenarios=4, progress=False, motion="irregular",
                  predictor="adaptive", methods=("4dro", "ipao"))
    # timing uncertainty leaves the breathing (cycles.csv) as it was; the rows record the model
    cyc = pd.read_csv(tmp_path / "cycles.csv", comment="#")
    assert cyc.scenario.nunique() == 4
    base = pd.read_csv(tmp_path / "scenarios_study.csv", comment="#")
    timed = pd.read_csv(tmp_path / "scenarios_study-timing-retime.csv", comment="#")
    b4, t4 = (d[d.method == "4dro"].set_index("scenario") for d in (base, timed))
    assert b4.loc[-1].equals(t4.loc[-1])                         # nominal scenario: nominal timing
    assert not np.allclose(b4.loc[0:, "delivery_time_s"], t4.loc[0:, "delivery_time_s"])
    header = (tmp_path / "scenarios_study-timing-retime.csv").read_text().splitlines()[0]
    assert '"energy_switch_sd_ms": 100.0' in header and '"ipao_clock": "retime"' in header
    irr = pd.read_csv(tmp_path / "cycles-irregular.csv", comment="#")
    assert {"pause_s", "drift_per_min"} <= set(irr.columns)
    layers = pd.read_csv(tmp_path / "layers_adaptive-irregular.csv", comment="#")
    assert layers.signal_correct.between(0, 1).all() and layers.scenario.nunique() == 5


@pytest.mark.parametrize("args, message", [
    (["--motion", "wobbly"], "unknown motion model 'wobbly'"),
    (["--timing", "sloppy"], "unknown timing model 'sloppy'"),
    (["--ipao-timing", "retime"], "needs --timing uncertain"),
    (["--motion", "recorded"], "needs --motion-trace"),
    (["--motion", "recorded", "--motion-trace", "/nonexistent/trace.csv"], "motion trace not found"),
])
def test_cli_bad_model_options_exit_2(tiny_planned, tmp_path, args, message):
    r = subprocess.run([*IPAO, "evaluate", str(tiny_planned), "-n", "2", "-j", "1", "-q",
                        "-o", str(tmp_path), *args], capture_output=True, text=True)
    assert r.returncode == 2, r.stderr
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and message in lines[0], r.stderr


# ---- extra-amplitude anatomy (docs/method.md §3.7, docs/data-format.md) ----------------------


def test_extra_amplitude_phases_deform_monotonically_beyond_phase_0():
    from ipao.core.config import load_phantom_config
    from ipao.model.phantom import build_phantom

    base = build_phantom(load_phantom_config("tiny"))
    ph = dataclasses.replace(base, extra_amplitudes=(1.15, 1.3), _cache={})
    # material points of the mobile tissue (lungs, tumour): every phase moves them further
    # inferiorly (-z) than the last, from end-exhale to end-inhale and beyond it
    X = base.from_phase(base.grid.centres(np.flatnonzero(base.roi_masks(0)["CTV"].ravel())), 0)
    z = [ph.to_phase(X, s)[:, 2].mean() for s in (5, 0, 10, 11)]
    assert z[0] > z[1] > z[2] > z[3]
    # the inferior shift is linear in the amplitude: u_z = -a M S (docs/method.md §2.3)
    uz = [ph.to_phase(X, s)[:, 2] - X[:, 2] for s in (0, 10, 11)]
    np.testing.assert_allclose(uz[1], uz[0] * 1.15 / 0.9, rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(uz[2], uz[0] * 1.3 / 0.9, rtol=1e-6, atol=1e-9)
    # the CTV itself: its centroid keeps moving down; the 10 phases are those of the phantom
    c = [ph.ctv_centroid_cm(s)[2] for s in (0, 10, 11)]
    assert c[0] > c[1] > c[2]
    np.testing.assert_array_equal(ph.density(3), base.density(3))


def test_phase_binning_beyond_the_4dct():
    a = np.array([-0.2, 0.95, 1.02, 1.03, 1.22, 1.23, 1.6])
    falling = np.zeros(a.size, dtype=bool)
    # without extra phases: nearest phase (clipped): end-exhale below 0, end-inhale above 0.8
    np.testing.assert_array_equal(phase_of(a, falling), [4, 0, 0, 0, 0, 0, 0])
    # extra phases 10 (1.15) and 11 (1.3): edges midway, 1.025 and 1.225, on either half
    np.testing.assert_array_equal(phase_of(a, falling, (1.15, 1.3)), [4, 0, 0, 10, 10, 11, 11])
    np.testing.assert_array_equal(phase_of(a, ~falling, (1.15, 1.3)), [5, 9, 9, 10, 10, 11, 11])


def test_extra_dose_store_round_trip_and_older_files(tmp_path):
    import scipy.sparse as sp

    from ipao.core.errors import StoreError
    from ipao.core.store import read_extra_dose, write_spot_data

    data = make_spot_data()
    old = write_spot_data(tmp_path / "old.h5", data)
    assert read_extra_dose(old) == ((), [])
    mats = [sp.csc_array(m * 1.5) for m in data.dose_influence[:2]]
    new = write_spot_data(tmp_path / "new.h5", data, extra_dose=((1.15, 1.3), mats))
    amps, got = read_extra_dose(new)
    assert amps == (1.15, 1.3)
    for m, g in zip(mats, got, strict=True):
        np.testing.assert_array_equal(m.toarray(), g.toarray())
    assert read_spot_data(new).n_phases == 10   # the study's reader sees the 10 phases only
    with pytest.raises(StoreError, match="increase strictly"):
        write_spot_data(tmp_path / "bad.h5", data, extra_dose=((1.3, 1.15), mats))


def test_replay_maps_high_amplitudes_to_the_extra_phases():
    import scipy.sparse as sp

    data = make_spot_data(n_layers=6)
    s = data.spots
    w = _weights(len(s))
    extra = [sp.csc_array(data.dose_influence[0] * 2.0), sp.csc_array(data.dose_influence[0] * 3.0)]
    stack = PhaseStack(list(data.dose_influence) + extra)
    fb = FieldBreathing(np.full(60, 1.3), np.full(60, 3700.0), np.full(60, 1))
    scen = dataclasses.replace(nominal_scenario(3.7, np.array([1.0]), CFG.breathing), fields=(fb,),
                               extra_amplitudes=(1.15, 1.3))
    dl = replay(stack, s, w, scen, CFG.timing)
    assert {10, 11} <= set(np.unique(dl.phases).tolist())
    want = sum(sp.csc_array(stack.phase_matrix(int(p)))[:, [k]].toarray().ravel() * w[k]
               for k, p in enumerate(dl.phases))
    np.testing.assert_allclose(dl.dose, want, rtol=1e-6, atol=1e-12)


def test_generate_bad_extra_amplitudes_exit_2(tmp_path):
    for bad, message in (("0.5", "not in (0.9, 3]"), ("1.2,x", "not a comma-separated list"),
                         ("1.2,1.2", "given twice")):
        r = subprocess.run([*IPAO, "generate", "--phantom", "tiny", "-o", str(tmp_path),
                            "--extra-amplitudes", bad], capture_output=True, text=True)
        lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
        assert r.returncode == 2 and len(lines) == 1 and message in lines[0], r.stderr
        assert not list(tmp_path.glob("*.h5"))


def test_make_beyond_driver_end_to_end_on_tiny(tiny_planned, tmp_path, capsys):
    from ipao.beyond import main
    from ipao.report.beyond import MODELS

    results = tmp_path / "results"
    assert main(["--phantoms", "tiny", "--scenarios", "3", "--workers", "1", "--data",
                 str(tiny_planned.parent), "--results", str(results), "--uncertainty", "none"]) == 0
    # the file has no extra-amplitude phases: the user is told, with the command that adds them
    assert "has no extra-amplitude phases" in capsys.readouterr().err
    table = pd.read_csv(results / "beyond" / "beyond.csv", comment="#")
    assert len(table) == len(MODELS) * 4 and set(table["scenarios"]) == {3}
    assert (results / "beyond" / "beyond.png").stat().st_size > 0
    ipao = table[table["method"] == "ipao"].set_index("model")
    # the share of the study model's advantage: 1 under the study model itself where there was
    # one, NaN where IPAO had none to keep
    for col, adv in (("advantage_survives", ipao.loc["study", "ipao_minus_ipro_d98_p5"]),
                     ("iqr_advantage_survives", 1.0 - ipao.loc["study", "ipao_iqr_rel_ipro"])):
        if adv > 0:
            assert ipao.loc["study", col] == pytest.approx(1.0)
            want = (ipao.loc["timing", "ipao_minus_ipro_d98_p5"] if col == "advantage_survives"
                    else 1.0 - ipao.loc["timing", "ipao_iqr_rel_ipro"]) / adv
            assert ipao.loc["timing", col] == pytest.approx(want, rel=1e-2)  # CSV: 4 decimals
        else:
            assert ipao[col].isna().all()
    # the table's numbers are those of the runs' scenario files (% of the 2 Gy prescription)
    runs = pd.read_csv(results / "beyond" / "tiny" / "scenarios_study-timing.csv", comment="#")
    d98 = 50.0 * runs[(runs.scenario >= 0) & (runs.method == "ipro")]["ctv_d98"].to_numpy()
    row = table[(table.model == "timing") & (table.method == "ipro")].iloc[0]
    assert row["d98_p5"] == pytest.approx(np.percentile(d98, 5), abs=1e-3)
    # a model that changes only IPAO shares the fixed-plan rows of its sibling run
    a = table[(table.model == "timing-retime") & (table.method != "ipao")].reset_index(drop=True)
    b = table[(table.model == "timing") & (table.method != "ipao")].reset_index(drop=True)
    pd.testing.assert_frame_equal(a.drop(columns="model"), b.drop(columns="model"))
    # a second run with unchanged inputs skips every stage
    assert main(["--phantoms", "tiny", "--scenarios", "3", "--workers", "1", "--data",
                 str(tiny_planned.parent), "--results", str(results), "--uncertainty", "none"]) == 0
    assert all(s["status"].startswith("skipped")
               for s in json.loads((results / "beyond" / "run_info.json").read_text())["stages"])


def test_make_beyond_refuses_missing_data(tmp_path, capsys):
    from ipao.beyond import main

    assert main(["--phantoms", "P101", "--data", str(tmp_path), "--results", str(tmp_path)]) == 2
    assert "no spot data for P101" in capsys.readouterr().err


def test_extend_an_existing_file_keeps_its_plans(tiny_planned, tmp_path, monkeypatch):
    import shutil

    from ipao.core.store import plans_dir, read_extra_dose
    from ipao.dose.generate import extend_spot_file

    path = tmp_path / "tiny.h5"
    shutil.copyfile(tiny_planned, path)
    shutil.copytree(plans_dir(tiny_planned), plans_dir(path))
    before = read_spot_data(path)
    extend_spot_file(path, (1.3, 1.15), progress=False)
    amps, mats = read_extra_dose(path)
    assert amps == (1.15, 1.3) and len(mats) == 2
    after = read_spot_data(path)
    for a, b in zip(before.dose_influence, after.dose_influence, strict=True):
        assert (a != b).nnz == 0
    np.testing.assert_array_equal(read_plan(path, "4dro").weights, read_plan(tiny_planned, "4dro").weights)
    # the runner's stack of all 12 phases shares the 10-phase stack's memory (no second copy)
    from ipao.core.config import default_experiment_path
    from ipao.evaluate.runner import RunSpec, load_context

    ctx = load_context(RunSpec(str(path), str(default_experiment_path()), ("4dro", "ipao"), "period", 5,
                               0, motion="irregular"))
    full, amps = ctx.extended
    assert amps == (1.15, 1.3) and full.n_phases == 12
    assert np.shares_memory(full.data, ctx.stack.data)
    for j in range(2):
        assert (abs(full.phase_matrix(10 + j) - mats[j]) > 0).nnz == 0
    # the irregular model now delivers spots in the extra phases; its manifest says so, and
    # IPAO plans on the same 12-phase stack (9c7bcc2: it had been handed the 10-phase one,
    # whose unchecked kernels its predicted phases 10+ would have read past)
    import ipao.optimize.ipao as ipao_mod

    seen, real = [], ipao_mod.run_ipao

    def spy(stack, *args, **kwargs):
        seen.append(stack.n_phases)
        return real(stack, *args, **kwargs)

    monkeypatch.setattr(ipao_mod, "run_ipao", spy)
    evaluate_file(path, tmp_path / "out", n_scenarios=5, progress=False, motion="irregular",
                  methods=("4dro", "ipao"))
    assert seen and set(seen) == {12}
    header = (tmp_path / "out" / "scenarios_study-irregular.csv").read_text().splitlines()[0]
    assert '"extra_amplitudes": [1.15, 1.3]' in header


def test_ipao_clock_nominal_or_retimed_at_the_true_layer_start():
    data = make_spot_data(n_layers=2)
    s = data.spots
    w = _weights(len(s))
    stack = PhaseStack(data.dose_influence)
    cover = scenario_cover_ms(s, [w], CFG.timing)
    sampler = CycleSampler(data.mean_period_s, data.sd_period_s, CFG.breathing, 2, data.name)
    true = SpotTiming(np.where(s.layer == 0, 1230.0 + 300.0, 1230.0), np.ones(len(s)))
    t_true = spot_start_times(w, s.field, s.layer, s.y_cm, s.z_cm, CFG.timing, true)
    second = s.layer == 1
    objset = ObjectiveSet.from_spot_data(CFG, data)
    differ = 0
    for i in range(8):
        scen = sampler.scenario(i, cover)
        planned = {}
        for clock in ("nominal", "retime"):
            settings = dataclasses.replace(
                experiment_ipao_settings(CFG, Predictor("oracle", data.mean_period_s)),
                clock=clock, record_problems=True, problems=[])
            run_ipao(stack, s, objset, w, scen, CFG.timing, settings, true=true)
            (_, _, s_pred, x_before), = settings.problems   # one re-optimization: layer 1
            np.testing.assert_array_equal(x_before, w[second])  # the first layer went as planned
            planned[clock] = s_pred
        # the oracle's phases at the times each controller planned with: the true start of the
        # layer (retime), or 300 ms earlier, after the nominal energy switch (nominal)
        np.testing.assert_array_equal(planned["retime"], scen.phase_at(s.field[second], t_true[second]))
        np.testing.assert_array_equal(planned["nominal"],
                                      scen.phase_at(s.field[second], t_true[second] - 300.0))
        differ += not np.array_equal(planned["retime"], planned["nominal"])
    assert differ >= 2


def test_adaptive_predictor_on_a_trace_that_starts_mid_breath(tmp_path):
    # a periodic trace, tau = 4.1 s, A = 1.2, n = 2, read from 10 s on: mid-breath
    t = np.arange(0.0, 200.0, 0.005)
    p = tmp_path / "t.csv"
    pd.DataFrame({"time_s": t, "amplitude": 1.2 * np.sin(np.pi * t / 4.1) ** 4}).to_csv(p, index=False)
    scen = RecordedScenarios(read_motion_trace(p), 10.0).scenario(1, np.array([60000.0]))
    pred = Predictor("adaptive", 3.7)
    early = pred.observe(scen, 0, 1000.0, np.zeros(1))
    assert early.completed_cycles()[0].size == 0 and early.current_cycle_start_ms() is None
    view = pred.observe(scen, 0, 14000.0, np.zeros(1))
    est = pred.adaptive_estimate(view)
    assert est["tau_ms"] == pytest.approx(4100.0, abs=10.0)     # the partial first breath left out
    assert est["amplitude"] == pytest.approx(1.2, abs=5e-3)
    tt = np.linspace(14000.0, 18000.0, 300)
    field = np.zeros(tt.size, dtype=int)
    assert (pred.predict(view, field, tt) == scen.phase_at(field, tt)).mean() > 0.97


def test_adaptive_fit_recovers_the_current_cycle_from_its_observed_part():
    irr = _irregular(drift_cm_per_min=0.0, pause_probability=0.0)
    pred = Predictor("adaptive", 3.7)
    hits = 0
    for i in range(12):
        fb = irr.scenario(i, np.array([60000.0])).fields[0]
        c = 6  # a cycle well after the first completed ones
        now = fb.start_ms[c] + 0.45 * fb.period_ms[c]   # just before its peak
        est = pred.adaptive_estimate(pred.observe(dataclasses.replace(
            nominal_scenario(3.7, np.array([1.0]), CFG.breathing), fields=(fb,)), 0, now, np.zeros(1)))
        if est["shape_n"] == fb.shape_n[c] and abs(est["cycle_amplitude"] - fb.amplitude[c]) < 0.05:
            hits += 1
        # the period is fitted on a grid of 5 % steps around the estimate from past cycles
        assert abs(est["cycle_tau_ms"] / fb.period_ms[c] - 1.0) < 0.05
    assert hits >= 10
