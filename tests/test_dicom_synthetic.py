"""`ipao import` on DICOM it did not write (issue 33): tiny synthetic 4DCTs written with pydicom
directly (tests/dicom_synth.py; 24 x 24 x 16 voxels of 6 mm), in a TCIA-style nested layout and a
flat folder of UID-named files, with what clinical exports carry: implicit VR, signed and
unsigned pixels, -3024/-2000 HU padding, an average CT and a MIP beside the 10 phases,
degenerate contours, lungs drawn without the CTV, a target shallower than the lowest energy's
range. A registration of this grid takes well under a second per phase."""

import numpy as np
import pytest

pytest.importorskip("pydicom")
pytest.importorskip("SimpleITK")

import dicom_synth as synth  # noqa: E402
from typer.testing import CliRunner  # noqa: E402

from ipao.cli.main import app  # noqa: E402
from ipao.core.errors import IpaoError  # noqa: E402

FAST, PATIENT = synth.FAST, synth.PATIENT

#: a machine reaching down to 30 MeV (0.88 cm): the synthetic tumour is 2-3.8 cm deep
LOW_ENERGY_MACHINE = """
name = "low-energy"
energy_mev = [30.0, 230.0]
sigma_air_cm = [0.6, 0.3]
sigma_e_mev = [0.3, 1.0]
protons_per_mu = [1.0e8, 1.0e8]
"""


@pytest.fixture
def files(tmp_path):
    (tmp_path / "patient.toml").write_text(PATIENT)
    (tmp_path / "fast.toml").write_text(FAST)
    (tmp_path / "machine.toml").write_text(LOW_ENERGY_MACHINE)
    (tmp_path / "out").mkdir()
    return tmp_path


def _import(files, dicom, *extra, machine=True, quiet=False, config="fast.toml"):
    args = ["import", str(dicom), "--patient", str(files / "patient.toml"),
            "--config", str(files / config), "--out", str(files / "out")]
    if machine:
        args += ["--beam-model", str(files / "machine.toml")]
    if quiet:
        args.append("-q")
    return CliRunner().invoke(app, [*args, *extra])


def _prepare(dicom):
    from ipao.dicom.anatomy import prepare_imported_patient
    from ipao.dicom.hu_calibration import load_calibration
    from ipao.dicom.read import read_4dct
    from ipao.dicom.spot_import import load_import_settings

    notes = []
    ct = read_4dct(dicom)
    settings = load_import_settings(synth_patient_toml(dicom.parent))
    patient = prepare_imported_patient("syn", ct, load_calibration(), settings.synonyms,
                                       settings.grid, warn=notes.append)
    return ct, patient, notes


def synth_patient_toml(folder):
    p = folder / "patient.toml"
    if not p.exists():
        p.write_text(PATIENT)
    return p


# ---- reading ---------------------------------------------------------------------------------

@pytest.mark.parametrize("layout", ["tcia", "flat"])
def test_both_layouts_read_with_the_written_numbers(layout, tmp_path):
    """Nested folders with 'Gated, 30.0%', explicit VR, signed pixels, -3024 padding, AVG and
    MIP; and a flat folder of UID-named files, implicit VR, unsigned pixels with an intercept,
    -2000 padding: the HU volume of every phase is the one written (ipao's axes: y flipped)."""
    from ipao.dicom.read import read_4dct
    dicom = synth.write_case(tmp_path / "dicom", layout)
    ct = read_4dct(dicom)
    an = synth.Anatomy()
    for s in (0, 3, 5):
        hu = synth.hu_volume(an, s)[:, ::-1, :]   # DICOM y posterior -> ipao y anterior
        got = ct.series[s].hu
        inside = got > -1500   # the padding outside the reconstruction circle is kept as read
        assert np.array_equal(got[inside], hu[inside])
        pad = -3024 if layout == "tcia" else -2000
        assert set(np.unique(got[~inside])) == {pad}
    assert np.allclose(ct.spacing_cm, 0.6)
    if layout == "tcia":
        assert len(ct.notes) == 1
        assert "left out 2 CT series without a breathing phase" in ct.notes[0]
        assert "'AVG 0-90%'" in ct.notes[0] and "'MIP'" in ct.notes[0]
    else:
        assert ct.notes == []


def test_a_phaseless_series_with_a_phase_missing_is_still_refused(tmp_path):
    import shutil

    from ipao.dicom.read import read_4dct
    dicom = synth.write_case(tmp_path / "dicom", "tcia")
    gone = next(p for p in dicom.rglob("*Gated, 40.0-*") if p.is_dir())
    shutil.rmtree(gone)
    with pytest.raises(IpaoError, match="cannot tell the breathing phase of CT series 'AVG"):
        read_4dct(dicom)


# ---- contours and lungs (no registration) ------------------------------------------------------

def test_degenerate_contours_are_set_aside_with_one_line_per_roi(tmp_path):
    dicom = synth.write_case(tmp_path / "dicom", "flat",
                             degenerate={"Lung Right": 3, "Heart": 2})
    _, patient, notes = _prepare(dicom)
    lines = [n for n in notes if "degenerate" in n]
    assert len(lines) == 2, notes
    assert any(n.startswith("ROI 'Lung Right': 3 degenerate contours") for n in lines)
    assert any(n.startswith("ROI 'Heart': 2 degenerate contours") for n in lines)
    assert all("kept only as the voxel centres they pass through" in n for n in lines)
    # these slivers pass through no voxel centre: the masks are the ones without them
    _, clean, _ = _prepare(synth.write_case(tmp_path / "clean", "flat"))
    for roi in ("right lung", "heart", "CTV"):
        assert np.array_equal(patient.masks[roi], clean.masks[roi])


@pytest.mark.parametrize("cut", ["hole", "gap"])
def test_lungs_drawn_without_the_ctv_are_the_tumours_lung(cut, tmp_path):
    """The CTV cut out of the lung contour (a hole in it, or a hole 2 mm wider): the lung that
    borders the CTV is the tumour's; 'healthy lung' is that lung (the CTV is not in it)."""
    dicom = synth.write_case(tmp_path / "dicom", "flat", lungs_without_ctv=cut)
    _, patient, _ = _prepare(dicom)
    assert patient.tumour_lung == "right lung"
    m = patient.masks
    assert not (m["right lung"] & m["CTV"]).any()
    assert np.array_equal(m["healthy lung"], m["right lung"])


def test_no_lung_near_the_ctv_is_refused_in_one_line_with_the_distances(files):
    an = synth.Anatomy(lungs={"Lung Right": (-40.0, 0.0, 0.0, 12.0, 35.0, 40.0),
                              "Lung Left": (40.0, 0.0, 0.0, 12.0, 35.0, 40.0)},
                       tumour=(0.0, 0.0, 0.0, 8.0, 8.0, 8.0))
    dicom = synth.write_case(files / "dicom", "flat", anatomy=an)
    r = _import(files, dicom, quiet=True)
    assert r.exit_code == 2, r.output
    lines = [ln for ln in r.output.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), r.output
    assert "no lung touches the CTV 'CTV_1'" in lines[0]
    assert "'Lung Right'" in lines[0] and "mm away" in lines[0]
    assert list((files / "out").iterdir()) == []


def test_a_too_deep_target_is_refused_before_the_registration(files):
    (files / "machine.toml").write_text(LOW_ENERGY_MACHINE.replace("230.0]", "31.0]"))
    dicom = synth.write_case(files / "dicom", "flat")
    r = _import(files, dicom)
    assert r.exit_code == 2, r.output
    assert "deeper than the highest energy's range" in r.output
    assert "registering" not in r.output and "registration phase" not in r.output
    assert list((files / "out").iterdir()) == []


# ---- end to end ------------------------------------------------------------------------------

def test_tcia_export_imports_first_time(files):
    """Nested TCIA-style folders with an AVG and a MIP, the lungs without the CTV, slivers in a
    lung and a phantom's patient keys: imports, saying once what it left out; 'registering'
    comes after every check; the registration table is printed once; the provenance records
    the demons parameters only."""
    from ipao.core.store import read_spot_data
    (files / "patient.toml").write_text(PATIENT.replace(
        "sd_period_s = 0.4", "sd_period_s = 0.4\nmotion_cm = 0.6\ntarget_spots = 100"))
    dicom = synth.write_case(files / "dicom", "tcia", lungs_without_ctv="gap",
                             degenerate={"Lung Left": 2})
    r = _import(files, dicom)
    assert r.exit_code == 0, r.output
    out = r.output.splitlines()
    notes = [ln for ln in out if ln.startswith("note: ")]
    assert len(notes) == 3, notes
    assert any("phantom-only patient.motion_cm, patient.target_spots" in n for n in notes)
    assert any("'AVG 0-90%'" in n and "'MIP'" in n for n in notes)
    assert any("ROI 'Lung Left': 2 degenerate contours" in n for n in notes)
    reg = next(i for i, ln in enumerate(out) if ln.startswith("registering"))
    assert all(out.index(n) < reg for n in notes)
    assert sum("registration phase 3:" in ln for ln in out) == 1
    data = read_spot_data(files / "out" / "syn.h5")
    prov = data.provenance
    assert prov["registration_method"] == "demons" and "registration_smoothing_mm" in prov
    assert not any("bspline" in k or "sampling_fraction" in k or "lung_threshold" in k
                   for k in prov)
    assert "AVG" in prov["dicom_left_out"]
    assert prov["tumour_lung"] == "right lung" and prov["range_shifter_wet_cm"] == "0"
    # the tumour moves 6 mm along z between phase 0 and phase 5
    assert "motion (ITV, phase 5 -> 0)" in r.output


def test_shallow_target_gets_a_range_shifter(files):
    """On the default machine (70 MeV: 4.1 cm) the synthetic tumour (2-3.8 cm deep) needs a
    range shifter: said before the registration, chosen after it, recorded; the spots' ranges
    in the patient are the layer depths."""
    from ipao.core.store import read_spot_data
    from ipao.dose import csda_range_cm
    from ipao.dose.range_shifter import auto_thickness_cm
    dicom = synth.write_case(files / "dicom", "flat")
    r = _import(files, dicom, machine=False)
    assert r.exit_code == 0, r.output
    out = r.output.splitlines()
    reg = next(i for i, ln in enumerate(out) if ln.startswith("registering"))
    assert any("a range shifter will be chosen" in ln for ln in out[:reg])
    chosen = [ln for ln in out if "a range shifter of" in ln]
    assert len(chosen) == 1, r.output
    data = read_spot_data(files / "out" / "syn.h5")
    wet = float(data.provenance["range_shifter_wet_cm"])
    assert 2.0 <= wet <= 4.0 and (wet / 0.5) == int(wet / 0.5)
    e = data.spots.energy_mev
    assert e.min() >= 70.0 - 1e-6
    depth = csda_range_cm(e) - wet   # in the patient
    # the whole target lies above 70 MeV's range; the thinnest 0.5 cm step that reaches it
    assert depth.min() > 0.5 and depth.max() < csda_range_cm(70.0)
    assert wet == auto_thickness_cm(depth.min(), csda_range_cm(70.0))
    assert f"range shifter (cm WET) per field: {wet:g}" in r.output


def test_a_range_shifter_asked_for_in_the_plan_is_used(files):
    (files / "patient.toml").write_text(PATIENT + "range_shifter_wet_cm = [4.0]\n")
    dicom = synth.write_case(files / "dicom", "flat")
    r = _import(files, dicom, machine=False, quiet=True)
    assert r.exit_code == 0, r.output
    assert "range shifter of" not in r.output   # nothing chosen for the user
    assert "range shifter (cm WET) per field: 4" in r.output
    assert "registration phase 3:" in r.output   # --quiet: the table is in the report


def test_inverse_consistency_says_where_it_is_large(files):
    from ipao.core.store import read_spot_data
    (files / "ic.toml").write_text(FAST.replace("false", "true"))
    dicom = synth.write_case(files / "dicom", "flat")
    r = _import(files, dicom, config="ic.toml")
    assert r.exit_code == 0, r.output
    line = next(ln for ln in r.output.splitlines() if "registration phase 5:" in ln)
    assert " p95 / " in line and "p95 and above:" in line
    prov = read_spot_data(files / "out" / "syn.h5").provenance
    assert "% of the voxels >= p95 in" in prov["registration_phase_05"]


def test_lung_region_finds_the_lungs_with_the_tumour(tmp_path):
    from ipao.dicom.registration import lung_region
    an = synth.Anatomy()
    hu = synth.hu_volume(an, 0)
    hu[:, :2, :] = -3024.0   # padding at the grid's edge: the outside air, not a lung
    lung = lung_region(hu, -350.0)
    (ax, ay, az), _ = synth._axes()
    xyz = np.meshgrid(ax, ay, az, indexing="ij")
    want = np.zeros(hu.shape, bool)
    for e in an.lungs.values():
        want |= synth._inside(xyz, e)
    want &= ~synth._inside(xyz, an.heart)   # the heart is drawn over the lungs' edge
    want[:, :2, :] = False
    assert synth._inside(xyz, synth.tumour_at(an, 0)).sum() > 20
    assert np.array_equal(lung, want)   # the tumour, inside the right lung, is a hole filled


def test_sliding_lungs_registration_follows_the_tumour(files):
    """`sliding_lungs = true`: inside and outside the lungs registered apart and joined; the
    CTV's displacement at the largest motion follows the tumour (6 mm along z), as the whole
    registration does, and the provenance records the set-up."""
    from ipao.core.store import read_spot_data
    from ipao.dicom.spot_import import import_dicom
    from ipao.dose import BeamModel
    dicom = synth.write_case(files / "dicom", "flat")
    shift = {}
    for name, extra in (("whole", ""), ("sliding", "sliding_lungs = true\n")):
        (files / f"{name}.toml").write_text(FAST + extra)
        out = files / name
        out.mkdir()
        _, rep = import_dicom(dicom, files / "patient.toml", out,
                              import_toml=files / f"{name}.toml",
                              beam_model=BeamModel.from_toml(files / "machine.toml"))
        p = rep.patient
        pts = p.grid.centres(np.flatnonzero(p.masks["CTV"].ravel()))
        shift[name] = 10 * (p.pull_points(5, pts) - pts).mean(axis=0)
    print({k: v.round(2).tolist() for k, v in shift.items()})
    for v in shift.values():
        assert 3.0 <= v[2] <= 7.5 and abs(v[0]) < 1.0 and abs(v[1]) < 1.0
    prov = read_spot_data(files / "sliding" / "syn.h5").provenance
    assert prov["registration_sliding_lungs"] in (True, 1, "True", "1")
    assert "registration_lung_threshold_hu" in prov


def test_import_computes_error_scenarios_with_its_registration(files):
    """`ipao import --uncertainty`: the perturbed dose of the imported spots and rows, beside
    the file, with the import's own registration; a lateral 3 mm shift changes the dose, the
    rows and spots are the file's."""
    from ipao.core.store import list_uncertainty, read_spot_data, read_uncertainty_dose
    from ipao.dicom.spot_import import import_dicom
    from ipao.dose import BeamModel
    from ipao.dose.uncertainty import scenario_list

    dicom = synth.write_case(files / "dicom", "flat")
    path, _ = import_dicom(dicom, files / "patient.toml", files / "out",
                           import_toml=files / "fast.toml",
                           beam_model=BeamModel.from_toml(files / "machine.toml"),
                           errors=scenario_list("z+3mm,range+3.5%"))
    assert list_uncertainty(path) == ["range+3.5%", "z+3mm"]
    nominal = read_spot_data(path).dose_influence
    for name in ("z+3mm", "range+3.5%"):
        attrs, mats = read_uncertainty_dose(path, name)
        assert attrs["stage"] == "generate-uncertainty" and len(mats) == 10
        assert mats[0].shape == nominal[0].shape
        assert abs(mats[0] - nominal[0]).max() > 0.02 * nominal[0].max()


# ---- a structure set written by rt-utils (masks traced by OpenCV, as clinics' scripts do) -----

def test_rt_utils_structure_set_imports_first_time(files):
    """The structure set of the TCIA-style case replaced by one rt-utils writes from voxel masks
    on the phase-0 series (OpenCV's traced contours, holes as separate contours): the lungs
    drawn without the CTV, as clinics draw them. Imports first time; the tumour's lung is the
    right one; every ROI's volume is within 12 % of the mask rt-utils was given (6 mm voxels:
    contours traced through the boundary voxels' centres are filled with those voxels)."""
    rt_utils = pytest.importorskip("rt_utils")
    from ipao.core.store import read_spot_data

    dicom = synth.write_case(files / "dicom", "tcia", derived_series=False)
    (rs_old,) = list(dicom.rglob("*RTSTRUCT*/*.dcm"))
    rs_old.unlink()
    phase0 = next(p for p in (dicom / "SYN001").glob("*/*") if p.name.startswith("300."))
    an = synth.Anatomy()
    (ax, ay, az), _ = synth._axes()
    x, y, z = np.meshgrid(ax, ay, az, indexing="ij")
    xyz = (x, y, z)
    ctv = synth._inside(xyz, synth.tumour_at(an, 0))
    bx, by, sx, sy = an.body
    masks = {"BODY": ((x - bx) / sx) ** 2 + ((y - by) / sy) ** 2 <= 1.0, "CTV_1": ctv,
             "Heart": synth._inside(xyz, an.heart), "Esophagus": synth._inside(xyz, an.esophagus)}
    for name, e in an.lungs.items():
        masks[name] = synth._inside(xyz, e) & ~ctv     # the CTV cut out of its lung
    rt = rt_utils.RTStructBuilder.create_new(dicom_series_path=str(phase0))
    for name, m in masks.items():
        rt.add_roi(mask=np.transpose(m, (1, 0, 2)), name=name)   # rt-utils: [row (y), col (x), slice]
    rt.save(str(dicom / "SYN001" / "rtstruct-rt-utils.dcm"))

    r = _import(files, dicom)
    assert r.exit_code == 0, r.output
    data = read_spot_data(files / "out" / "syn.h5", matrices=False, extras=True)
    assert data.provenance["tumour_lung"] == "right lung"
    v_cm3 = float(data.voxel_size_cm) ** 3
    given = {"CTV": "CTV_1", "heart": "Heart", "esophagus": "Esophagus",
             "right lung": "Lung Right", "left lung": "Lung Left"}
    for ours, theirs in given.items():
        got = float(data.roi_masks[ours].sum()) * v_cm3
        want = float(masks[theirs].sum()) * (synth.VOXEL_MM / 10.0) ** 3
        assert got == pytest.approx(want, rel=0.05), (ours, got, want)
