"""Setup and range error scenarios: names, the perturbed dose's physics, its storage (issue 36)."""

import shutil

import numpy as np
import pytest

from ipao.core.errors import ConfigError, StoreError
from ipao.dose import field_dose_influence, load_default_beam_model
from ipao.dose.uncertainty import ErrorScenario, parse_scenario, scenario_list
from ipao.model.geometry import Grid

BM = load_default_beam_model()


# ---------------------------------------------------------------- names
def test_names_parse_to_one_canonical_scenario():
    s = parse_scenario("range-3.5%_x+3mm")
    assert s.name == "x+3mm_range-3.5%"
    assert s.shift_cm == pytest.approx((0.3, 0.0, 0.0)) and s.range_error == pytest.approx(-0.035)
    assert parse_scenario("z-2.5mm").shift_cm == pytest.approx((0.0, 0.0, -0.25))
    assert parse_scenario("x+0mm").is_nominal and parse_scenario("nominal").is_nominal
    assert [len(scenario_list(k)) for k in ("lung", "lung-combined", "lung-all")] == [8, 12, 20]
    # repeats and the nominal scenario leave the list
    names = [s.name for s in scenario_list("lung,x+3mm,x+0mm")]
    assert names == [s.name for s in scenario_list("lung")] and len(set(names)) == 8


@pytest.mark.parametrize("bad, match", [
    ("x+3", "neither a setup shift"), ("w+3mm", "neither"), ("range+3.5", "neither"),
    ("x+30mm", "beyond 20 mm"), ("range+12%", "beyond 10 %"), ("x+3mm_x-3mm", "given twice"),
    ("", "no scenario named")])
def test_bad_names_get_one_line_errors(bad, match):
    with pytest.raises(ConfigError, match=match) as exc:
        scenario_list(bad)
    assert "\n" not in str(exc.value)


# ---------------------------------------------------------------- physics
def _water_box(nx=140, nl=25, h=0.1):
    """A water box, the beam (gantry 270) along +x, lateral y and z."""
    g = Grid(shape=(nx, nl, nl), voxel_size_cm=h, origin_cm=(-7.0, -(nl // 2) * h, -(nl // 2) * h))
    return g, np.ones(g.shape, np.float32)


@pytest.mark.parametrize("engine", ["pencil-v1", "pencil-v2"])
@pytest.mark.parametrize("axis", [1, 2])
def test_a_lateral_setup_shift_of_one_voxel_moves_the_dose_by_one_voxel(engine, axis):
    """Patient shifted by +h along a lateral axis: the dose at voxel v is the nominal dose at
    v + 1 voxel (interior spots, homogeneous water, to float32 rounding); a shift along the beam
    changes nothing (parallel beam, the box moves with the patient)."""
    g, rsp = _water_box()
    pts = g.centres(np.arange(rsp.size))
    iso = np.zeros(3)
    spots_y, spots_z = np.array([0.0, 0.3, -0.2]), np.array([0.0, -0.3, 0.2])
    energy = np.full(3, 90.0)

    def dose(scen):
        m = field_dose_influence(rsp, g, 270.0, scen.isocentre_cm(iso), spots_y, spots_z, energy,
                                 pts, BM, rel_cutoff=0.0, engine=engine)
        return m.toarray().reshape(*g.shape, 3)

    shift = [0.0, 0.0, 0.0]
    shift[axis] = g.voxel_size_cm
    nominal = dose(ErrorScenario("n"))
    moved = dose(ErrorScenario("s", tuple(shift)))
    inner = [slice(None)] * 3 + [slice(None)]
    inner[axis] = slice(0, g.shape[axis] - 1)
    ahead = [slice(None)] * 3 + [slice(None)]
    ahead[axis] = slice(1, None)
    scale = nominal.max()
    assert np.abs(moved[tuple(inner)] - nominal[tuple(ahead)]).max() <= 2e-5 * scale
    assert np.abs(moved - nominal).max() > 0.05 * scale  # it did move
    along = dose(ErrorScenario("b", (0.3, 0.0, 0.0)))
    assert np.abs(along - nominal).max() <= 2e-5 * scale


def _idd_r80_cm(d3, g):
    """R80 of the laterally integrated depth dose along x, cm from the box's entrance."""
    idd = d3.sum(axis=(1, 2))
    x = g.origin_cm[0] + g.voxel_size_cm * (np.arange(idd.size) + 0.5) - (g.origin_cm[0] - 0.5 * g.voxel_size_cm)
    i = int(np.argmax(idd))
    j = i + int(np.argmax(idd[i:] < 0.8 * idd[i]))
    a, b = idd[j - 1], idd[j]
    return x[j - 1] + (a - 0.8 * idd[i]) / (a - b) * (x[j] - x[j - 1])


@pytest.mark.parametrize("engine", ["pencil-v1", "pencil-v2"])
@pytest.mark.parametrize("energy", [100.0, 150.0])
@pytest.mark.parametrize("delta", [0.035, -0.035, 0.01])
def test_a_range_error_scales_r80_in_water(engine, energy, delta):
    """The stopping power scaled by 1 + delta: R80 in water becomes R80 / (1 + delta) within
    0.1 mm (to first order R80 moves by -delta R80: within 0.1 mm for |delta| R80 <= 2 mm)."""
    g, rsp = _water_box(nx=200, nl=31, h=0.1)
    g = Grid(shape=g.shape, voxel_size_cm=0.1, origin_cm=(-2.0, g.origin_cm[1], g.origin_cm[2]))
    pts = g.centres(np.arange(rsp.size))
    r80 = {}
    for scale in (1.0, 1.0 + delta):
        m = field_dose_influence(rsp, g, 270.0, np.zeros(3), [0.0], [0.0], [energy], pts, BM,
                                 rel_cutoff=0.0, engine=engine, rsp_scale=scale)
        r80[scale] = _idd_r80_cm(m.toarray().reshape(g.shape), g)
    exact = r80[1.0] / (1.0 + delta)
    assert abs(r80[1.0 + delta] - exact) <= 0.01, (r80, exact)
    if abs(delta) * r80[1.0] <= 0.2:
        assert abs((r80[1.0] - r80[1.0 + delta]) - delta * r80[1.0]) <= 0.01


# ---------------------------------------------------------------- storage and the generate path
@pytest.fixture()
def tiny_copy(tiny_generated, tmp_path):
    src, _ = tiny_generated
    dst = tmp_path / "tiny.h5"
    shutil.copy(src, dst)
    return dst


def test_zero_error_equals_the_nominal_bit_for_bit_and_a_shift_differs(tiny_copy):
    from ipao.core.store import list_uncertainty, read_spot_data, read_uncertainty_dose
    from ipao.dose.perturbed import generate_perturbed

    zero = ErrorScenario("zero-check")   # no shift, delta = 0, through the whole perturbed path
    shifted = parse_scenario("z+3mm")
    reps = generate_perturbed(tiny_copy, [zero, shifted], progress=False)
    assert [r.kept for r in reps] == [False, False]
    assert list_uncertainty(tiny_copy) == ["z+3mm", "zero-check"]
    nominal = read_spot_data(tiny_copy).dose_influence
    attrs, zmats = read_uncertainty_dose(tiny_copy, "zero-check")
    assert attrs["range_error"] == 0.0
    for a, b in zip(nominal, zmats, strict=True):
        assert np.array_equal(a.indptr, b.indptr) and np.array_equal(a.indices, b.indices)
        assert np.array_equal(a.data, b.data)
    attrs, smats = read_uncertainty_dose(tiny_copy, "z+3mm")
    assert attrs["setup_shift_cm"] == pytest.approx([0.0, 0.0, 0.3])
    assert abs(smats[0] - nominal[0]).max() > 0.05 * nominal[0].max()
    # the same spots deliver about the same integral dose to the rows (a 3 mm shift moves dose
    # within the rows' region, it does not create or lose much)
    ones = np.ones(nominal[0].shape[1])
    assert (smats[0] @ ones).sum() == pytest.approx((nominal[0] @ ones).sum(), rel=0.15)
    # a second run keeps what is stored
    assert all(r.kept for r in generate_perturbed(tiny_copy, [shifted], progress=False))


def test_missing_and_foreign_perturbed_dose_are_refused(tiny_copy, tmp_path):
    import h5py

    from ipao.core.store import read_uncertainty_dose, uncertainty_file
    from ipao.dose.perturbed import generate_perturbed

    with pytest.raises(StoreError, match=r"no perturbed dose for uncertainty scenario 'x\+3mm'.*"
                                         r"ipao generate --uncertainty x\+3mm --extend"):
        read_uncertainty_dose(tiny_copy, "x+3mm")
    generate_perturbed(tiny_copy, [parse_scenario("x+3mm")], progress=False)
    f = uncertainty_file(tiny_copy, "x+3mm")
    with h5py.File(f, "a") as h5:
        h5.attrs["spot_file_identity"] = "another/0000"
    with pytest.raises(StoreError, match="made for another version"):
        read_uncertainty_dose(tiny_copy, "x+3mm")
    with h5py.File(f, "a") as h5:
        del h5["dose/phase_03/data"]
        h5.attrs["spot_file_identity"] = "x"
    shutil.copy(f, f.with_name("y+3mm.h5"))
    with pytest.raises(StoreError):
        read_uncertainty_dose(tiny_copy, "y+3mm")


def test_cli_refuses_bad_uncertainty_in_one_line(tiny_copy):
    from typer.testing import CliRunner

    from ipao.cli.main import app

    r = CliRunner().invoke(app, ["generate", "--extend", str(tiny_copy), "--uncertainty", "x+3cm"])
    assert r.exit_code == 2 and "unknown uncertainty scenario 'x+3cm'" in r.output
    assert len(r.output.strip().splitlines()) == 1
    r = CliRunner().invoke(app, ["generate", "--extend", str(tiny_copy.with_name("nope.h5")),
                                 "--uncertainty", "lung"])
    assert r.exit_code == 2 and "no such spot-data file" in r.output


def test_a_disk_too_small_for_the_perturbed_dose_is_refused_before_any_work(tiny_copy, monkeypatch):
    """The space asked for is the nominal dose's bytes per scenario (the factor measured on P101
    and P114); with less free than that the CLI refuses in one line, exits 2 and writes no file."""
    import collections

    import h5py
    from typer.testing import CliRunner

    from ipao.cli.main import app
    from ipao.core.store import (
        PERTURBED_SIZE_FACTOR,
        check_room_for_uncertainty,
        list_uncertainty,
        uncertainty_dir,
    )

    with h5py.File(tiny_copy, "r") as h5:
        nominal = sum(ds.nbytes for ph in h5["dose"].values() if isinstance(ph, h5py.Group)
                      for ds in ph.values())
    assert nominal > 0
    assert check_room_for_uncertainty(tiny_copy, 3) == 3 * int(nominal * PERTURBED_SIZE_FACTOR)
    usage = collections.namedtuple("usage", "total used free")
    monkeypatch.setattr("shutil.disk_usage", lambda p: usage(0, 0, 2 * nominal))
    assert check_room_for_uncertainty(tiny_copy, 1) < 2 * nominal   # one fits
    r = CliRunner().invoke(app, ["generate", "--extend", str(tiny_copy), "--uncertainty",
                                 "z+3mm,range+3.5%", "--quiet"])
    assert r.exit_code == 2, r.output
    assert "2 perturbed dose scenario(s) need about" in r.output and "are free" in r.output
    errors = [ln for ln in r.output.splitlines() if ln.startswith("error:")]
    assert len(errors) == 1 and "Traceback" not in r.output
    assert list_uncertainty(tiny_copy) == []
    d = uncertainty_dir(tiny_copy)
    assert not d.exists() or not any(d.iterdir())
