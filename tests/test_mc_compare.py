"""ipao validate-dose: the comparison's numerics, MCsquare's input files, an MC smoke test on
tiny (slow; skipped when MCsquare is absent) and the command's bad input."""

from __future__ import annotations

import shutil
import zipfile

import numpy as np
import pytest
from typer.testing import CliRunner

from ipao.cli.main import app
from ipao.dose import load_default_beam_model
from ipao.dose import mcsquare as mcs
from ipao.dose import mcsquare_io as mio
from ipao.evaluate import dose_comparison as dc
from ipao.evaluate.spot_sample import REFERENCE_QUOTA, quotas
from ipao.model.geometry import Grid


def _mcsquare_or_skip():
    try:
        return mcs.find_mcsquare()
    except mcs.McsquareMissing:
        pytest.skip("MCsquare absent (make mc-env)")


# --------------------------------------------------------------------------- numerics
def test_r80_of_a_known_curve_and_a_double_peak():
    x = np.arange(0.0, 8.0, 0.1)
    y = np.where(x <= 5.0, 0.3 + 0.7 * x / 5.0, np.clip(1.0 - (x - 5.0), 0.0, None))
    r = dc.r80(x, y)
    assert r.r80_cm == pytest.approx(5.2, abs=1e-9)
    assert r.peak_depth_cm == pytest.approx(5.0) and not r.double_peak
    two = np.where((x > 2) & (x < 3), 1.0, 0.0) + np.where((x > 5) & (x < 6), 0.95, 0.0)
    assert dc.r80(x, two).double_peak
    assert np.isnan(dc.r80(x, np.zeros_like(x)).r80_cm)


def test_sigma_of_a_known_gaussian():
    x = np.arange(-3.0, 3.01, 0.3)
    p = 4.0 * np.exp(-0.5 * ((x - 0.2) / 0.65) ** 2) + 0.01 * np.exp(-0.5 * (x / 2.5) ** 2)
    assert dc.gaussian_sigma(x, p) == pytest.approx(0.65, rel=5e-3)


def test_depth_dose_and_profiles_in_a_beam_frame():
    grid = Grid((20, 9, 9), 0.3, (0.0, -1.2, -1.2))
    x = grid.axis_cm(0)
    dose = np.broadcast_to(np.exp(-((x - 3.0) ** 2))[:, None, None], grid.shape).copy()
    frame = dc.BeamFrame.of(grid, 270.0, (3.0, 0.0, 0.0), 0.0, 0.0)   # travels +x
    np.testing.assert_allclose(frame.slab_depths()[:3], [0.15, 0.45, 0.75])
    idd = dc.integrated_depth_dose(dose, frame)
    np.testing.assert_allclose(idd, dose[:, 0, 0] * 81 * 0.09)
    np.testing.assert_allclose(dc.central_axis_dose(dose, frame), dose[:, 4, 4], atol=1e-12)
    u, pu, w, pw = dc.lateral_profiles(dose, frame, 10)
    assert len(u) == 9 and np.allclose(pu, pu[0]) and np.allclose(u, np.arange(-4, 5) * 0.3)


def test_gamma_is_100_for_identical_doses_and_known_for_a_shifted_profile():
    h = 0.1
    x = np.arange(-4.0, 4.0 + 1e-9, h)
    ref1 = np.exp(-0.5 * (x / 0.8) ** 2)
    ref = np.broadcast_to(ref1[:, None, None], (x.size, 3, 3)).copy()
    assert dc.gamma_pass_rate(ref, ref, h, 3.0, 3.0) == 100.0
    shift, scale = 0.1, 1.15          # shifted and scaled: the gradients pass, the top fails
    ev = np.broadcast_to(scale * np.exp(-0.5 * ((x - shift) / 0.8) ** 2)[:, None, None],
                         ref.shape).copy()
    got = dc.gamma_index(ref, ev, h, 2.0, 0.2, steps_per_dta=10)
    # brute force in 1-D on the evaluated profile interpolated linearly, as gamma_index does:
    # on its search grid (dta / 10) exactly, and continuously for the pass rate
    sel = ref1 >= 0.1
    ev1 = ev[:, 1, 1]

    def brute(r):
        return np.array([np.sqrt(np.min((r / 0.2) ** 2 + ((np.interp(xi + r, x, ev1) - ri) / 0.02) ** 2))
                         for xi, ri in zip(x[sel], ref1[sel], strict=True)])

    on_grid = got.reshape(-1, 3, 3)[:, 1, 1]
    np.testing.assert_allclose(on_grid, brute(np.arange(-10, 11) * 0.02), rtol=1e-9)
    continuous = brute(np.linspace(-0.2, 0.2, 4001))
    assert 0.2 < np.mean(continuous <= 1.0) < 0.9     # the case fails some voxels, not all
    assert abs(np.mean(on_grid <= 1.0) - np.mean(continuous <= 1.0)) <= 2.0 / sel.sum()
    assert np.all(on_grid >= continuous - 1e-9)      # a search grid can only miss the minimum


def test_depth_ratio_bins_on_a_sphere():
    h = 0.1
    n = 81
    c = (np.arange(n) - 40) * h
    X, Y, Z = np.meshgrid(c, c, c, indexing="ij")
    r = np.sqrt(X**2 + Y**2 + Z**2)
    mask = r <= 2.0
    depth_mm = 10.0 * (2.0 - r)
    d = dc.surface_depth(mask, h)
    assert np.nanmax(np.abs(10.0 * d[mask] - depth_mm[mask])) <= 0.5 + 1e-9   # half a voxel
    den = 1.0 + 0.1 * depth_mm
    rows = dc.depth_ratio(np.ones_like(den), den, mask, h)
    assert [row["depth_lo_mm"] for row in rows] == [0.0, 3.0, 6.0, 9.0]
    edges = [0.0, 3.0, 6.0, 9.0, np.inf]
    for k, row in enumerate(rows):   # the ratio of the analytic depth bins, to half a voxel
        b = mask & (depth_mm >= edges[k]) & (depth_mm < edges[k + 1])
        assert row["ratio"] == pytest.approx(b.sum() / den[b].sum(), rel=0.03)
    assert sum(row["voxels"] for row in rows) == mask.sum()


def test_the_spot_quota_is_the_reference_one_scaled():
    assert quotas(16) == REFERENCE_QUOTA
    for n in (1, 2, 5, 7, 32):
        assert sum(quotas(n).values()) == n


# --------------------------------------------------------------------------- MCsquare's files
def _fake_materials():
    e = np.arange(0.0, 300.5, 0.5)
    e[0] = 1e-3
    water = 300.0 / e**0.8
    def mat(label, name, rho, factor):
        return mio.Material(label, name, rho, e, water * factor(e))
    return {"Water": mat(17, "Water", 1.0, lambda e: np.ones_like(e)),
            "Air": mat(13, "Air", 0.0012, lambda e: 0.88 + 0.0001 * e / 100),
            "Lung": mat(14, "Lung", 0.26, lambda e: 0.998 + 0.0 * e),
            "Muscle_Skeletal": mat(27, "Muscle_Skeletal", 1.05, lambda e: 0.995 + 0.0 * e),
            "Bone_Cortical": mat(38, "Bone_Cortical", 1.92, lambda e: 0.86 + 0.0003 * e)}


def _ipao_rsp():
    from ipao.dicom.hu_calibration import load_calibration
    return load_calibration()


def test_the_matched_calibration_gives_ipaos_stopping_power_in_every_band():
    hc = _ipao_rsp()
    mats = _fake_materials()
    cal = mio.matched_calibration(hc.rsp, mats, hu_points=hc.hu)
    hu = np.array([-1000.0, -980.0, -900.0, -740.0, -300.0, -150.0, 0.0, 40.0, 250.0, 400.0,
                   1230.0, 2000.0])
    np.testing.assert_allclose(mio.mcsquare_rsp(cal, mats, hu, 80.0), hc.rsp(hu), rtol=1e-6)
    assert list(cal.band_of([-990.0, -950.0, -200.0, 299.0, 300.0])) == [0, 1, 2, 2, 3]
    text = cal.files()
    assert text["HU_Material_Conversion.txt"].splitlines()[1].split()[:2] == ["-1024.0000", "13"]
    assert np.all(np.diff(cal.hu) > 0)


def test_the_real_materials_match_to_the_stated_residuals():
    inst = _mcsquare_or_skip()
    hc = _ipao_rsp()
    mats = mio.read_materials(inst.materials_dir, ["Water", *(n for n, _ in mio.DEFAULT_BANDS)])
    cal = mio.matched_calibration(hc.rsp, mats, hu_points=hc.hu)
    hu = {"Lung": -740.0, "Muscle_Skeletal": 40.0, "Bone_Cortical": 1230.0}
    rows = mio.stopping_power_residuals(cal, mats, hc.rsp, hu, (10, 40, 80, 100, 150))
    res = {(r["material"], r["energy_mev"]): r["residual"] for r in rows}
    for m in ("Lung", "Muscle_Skeletal"):
        assert max(abs(res[(m, e)]) for e in (40.0, 80.0, 100.0)) <= 5e-4
        assert abs(res[(m, 10.0)]) <= 3e-3
    assert abs(res[("Bone_Cortical", 100.0)]) <= 2e-3 and abs(res[("Bone_Cortical", 10.0)]) <= 0.02


def test_the_beam_data_library_round_trips_the_beam_model():
    bm = load_default_beam_model()
    got = mio.read_beam_data_library(mio.beam_data_library(bm, 432.1))
    assert got["nozzle_mm"] == pytest.approx(432.1) and got["smx_mm"] == mio.VIRTUAL_SOURCE_MM
    np.testing.assert_allclose(got["NominalEnergy"], bm.energy_mev)
    np.testing.assert_allclose(got["MeanEnergy"], bm.energy_mev)
    np.testing.assert_allclose(got["EnergySpread"] * bm.energy_mev / 100.0, bm.sigma_e_mev, rtol=1e-8)
    np.testing.assert_allclose(got["ProtonsMU"], bm.protons_per_mu, rtol=1e-8)
    for k in ("SpotSize1x", "SpotSize1y"):
        np.testing.assert_allclose(got[k] / 10.0, bm.sigma_air_cm, rtol=1e-8)
    assert np.all(got["Weight1"] == 1.0) and np.all(got["Weight2"] == 0.0)
    assert np.all(got["Divergence1x"] < 1e-5)


def test_the_ct_plan_and_config_files(tmp_path):
    grid = Grid((4, 3, 2), 0.3, (-1.0, 2.0, 0.5))
    a = np.arange(24, dtype=np.float32).reshape(grid.shape)
    mio.write_mhd(tmp_path / "CT.mhd", mio.to_mcsquare(a), grid.voxel_size_cm)
    assert "ElementSpacing = 3.000000" in (tmp_path / "CT.mhd").read_text()
    np.testing.assert_array_equal(mio.from_mcsquare(mio.read_mhd(tmp_path / "CT.mhd")), a)
    raw = np.fromfile(tmp_path / "CT.raw", "<f4")
    assert raw[0] == a[3, 0, 0] and raw[1] == a[2, 0, 0]          # x fastest, reversed
    np.testing.assert_allclose(mio.isocentre_mm(grid, (-1.0, 2.0, 0.5)), [1.5, 1.5, 1.5])
    f = mio.McField(270.0, (0.0, 2.3, 0.5), np.array([100.0, 90.0, 100.0]),
                    np.array([0.1, 0.2, 0.3]), np.array([-0.1, 0.0, 0.1]), np.array([1.0, 2.0, 3.0]))
    text = mio.plan_text([f], grid)
    assert "###GantryAngle\n270.000000" in text and "####NbOfScannedSpots\n2" in text
    assert "1.000000 -1.000000 1" in text and text.count("####ControlPointIndex") == 2
    cfg = mio.config_text(1000, 7, 2)
    assert "RNG_Seed\t7\n" in cfg and "Dose_to_Water_conversion\tOnlineSPR" in cfg
    # a start outside the grid's upstream corner along the beam
    assert mio.nozzle_distance_mm(grid, (0.0, 2.3, 0.5), 270.0) > 10.0 * (1.0 + 0.15)


def test_the_binary_is_chosen_by_the_cpu_and_a_missing_mcsquare_says_what_to_do(tmp_path):
    for name in ("MCsquare_linux", "MCsquare_linux_avx2"):
        (tmp_path / name).write_text("")
    assert mcs.choose_binary(tmp_path, {"avx2"}, "GenuineIntel").name == "MCsquare_linux_avx2"
    assert mcs.choose_binary(tmp_path, {"avx2"}, "AuthenticAMD").name == "MCsquare_linux"
    assert mcs.choose_binary(tmp_path, {"sse4_2"}, "GenuineIntel").name == "MCsquare_linux"
    with pytest.raises(mcs.McsquareMissing, match="make mc-env"):
        mcs.find_mcsquare(tmp_path / "nowhere")
    with pytest.raises(mcs.McsquareMissing, match="make mc-env"):
        mcs.find_mcsquare(tmp_path)                            # no Materials/list.dat


def test_make_mc_env_unpacks_only_the_mcsquare_folder(tmp_path):
    wheel = tmp_path / "opentps_core-2.0.0-py3-none-any.whl"
    root = mcs.WHEEL_FOLDER
    with zipfile.ZipFile(wheel, "w") as z:
        z.writestr(root + "MCsquare_linux", b"\x7fELF")
        z.writestr(root + "MCsquare_linux_avx2", b"\x7fELF")
        z.writestr(root + "MCsquare", "#!/bin/bash\r\n")          # the CRLF launcher
        z.writestr(root + "MCsquare_win.exe", b"MZ")
        z.writestr(root + "__init__.py", "")
        z.writestr(root + "Materials/list.dat", "17 Water\n")
        z.writestr(root + "Materials/__pycache__/x.pyc", b"")
        z.writestr(root + "Scanners/UCL/HU_Density_Conversion.txt", "0 1\n")
        z.writestr("opentps/core/io/mcsquareIO.py", "")
    dest = tmp_path / ".mcsquare"
    mcs.unpack_wheel(wheel, dest)
    files = sorted(str(p.relative_to(dest)) for p in dest.rglob("*") if p.is_file())
    assert files == ["MCsquare_linux", "MCsquare_linux_avx2", "Materials/list.dat", "SOURCE.txt",
                     "Scanners/UCL/HU_Density_Conversion.txt"]
    assert (dest / "MCsquare_linux").stat().st_mode & 0o111
    assert mcs.find_mcsquare(dest).materials_dir == dest / "Materials"


def test_the_cache_key_is_the_inputs_but_the_thread_count_and_seeds_are_fixed(tmp_path):
    from ipao.validate_dose import run_seed

    (tmp_path / "MCsquare_linux").write_bytes(b"binary")
    inst = mcs.McsquareInstall(tmp_path, tmp_path / "MCsquare_linux", tmp_path / "Materials")
    grid = Grid((6, 5, 4), 0.3, (0.0, 0.0, 0.0))
    ct = mcs.McsquareCT("water", np.zeros(grid.shape, np.float32),
                        mio.water_calibration(_fake_materials()), grid)
    f = [mio.McField(180.0, (0.8, 0.6, 0.5), np.array([100.0]), np.zeros(1), np.zeros(1), np.ones(1))]
    bm = load_default_beam_model()
    keys = {}
    for threads, prim, seed in ((1, 1000, 5), (2, 1000, 5), (2, 2000, 5), (2, 1000, 6)):
        eng = mcs.McsquareEngine(inst, bm, threads=threads)
        keys[(threads, prim, seed)] = eng.key(ct, eng.inputs(ct, f, prim, seed))
    assert keys[(1, 1000, 5)] == keys[(2, 1000, 5)]
    assert len({keys[(2, 1000, 5)], keys[(2, 2000, 5)], keys[(2, 1000, 6)]}) == 3
    seeds = {run_seed(1, k, i) for k in ("spot-phantom", "spot-water", "plan-phantom", "plan-water")
             for i in range(200)}
    assert len(seeds) == 800 and min(seeds) >= 1 and run_seed(1, "spot-water", 7) == run_seed(
        1, "spot-water", 7)


# --------------------------------------------------------------------------- the command
def _invoke(*args):
    r = CliRunner().invoke(app, ["validate-dose", *map(str, args)])
    return r.exit_code, (r.stdout or "") + (r.stderr if r.stderr_bytes is not None else "")


def test_bad_input_is_one_line(tiny_generated, tmp_path):
    spot = tiny_generated[0]
    code, out = _invoke(spot, "--engine", "geant4", "-o", tmp_path)
    assert code == 2 and "error: --engine geant4: unknown reference engine" in out
    code, out = _invoke(tmp_path / "missing.h5", "-o", tmp_path)
    assert code == 2 and "not found" in out and len(out.strip().splitlines()) == 1
    code, out = _invoke(spot, "--plan", "ipro", "-o", tmp_path)
    assert code == 2 and "no plan 'ipro' stored" in out
    code, out = _invoke(spot, "--no-plan", "--mcsquare", tmp_path / "none", "-o", tmp_path)
    assert code == 2 and "make mc-env" in out and len(out.strip().splitlines()) == 1
    code, out = _invoke(spot, "--no-plan", "--primaries", "lots", "-o", tmp_path)
    assert code == 2 and "--primaries" in out


@pytest.mark.slow
def test_mc_smoke_on_tiny(tiny_planned, tmp_path):
    """A few spots and a plan at few primaries: the interface end to end, the MC spot where
    ipao's is, the cache used on the second call."""
    inst = _mcsquare_or_skip()
    from ipao.validate_dose import ValidateSettings, validate_dose

    s = ValidateSettings(spots_per_field=2, primaries=10_000, plan_primaries=40_000,
                         plan_in_water=False, out_dir=tmp_path / "out", cache_dir=tmp_path / "cache",
                         mcsquare_dir=inst.root, progress=False)
    rep = validate_dose(tiny_planned, s)
    names = sorted(p.name for p in rep.outputs)
    assert names == ["tiny_mc.json", "tiny_mc.png", "tiny_plan.csv", "tiny_plan_depth.csv",
                     "tiny_spots.csv", "tiny_summary.md"]
    import json

    import pandas as pd
    spots = pd.read_csv(tmp_path / "out" / "tiny_spots.csv", comment="#")
    assert set(spots.medium) == {"phantom", "water"} and len(spots) == 4
    assert spots.integral_ratio.between(0.85, 1.15).all()          # MC normalised to Gy/MU
    assert spots.gamma_3_3.min() > 90.0                             # aligned, same geometry
    assert spots.sigma_ratio.between(0.8, 1.1).all()
    stats = json.loads((tmp_path / "out" / "tiny_mc.json").read_text())
    assert stats["stored_columns_check"]["max_rel_diff"] < 1e-3
    assert all(r["primaries"] >= 10_000 for r in stats["runs"])
    assert not any(r["cached"] for r in stats["runs"])
    rep2 = validate_dose(tiny_planned, s)
    stats2 = json.loads((tmp_path / "out" / "tiny_mc.json").read_text())
    assert all(r["cached"] for r in stats2["runs"]) and rep2.lines[0].endswith("from the cache)")
    shutil.rmtree(tmp_path / "cache")
