"""DICOM round trip on the tiny phantom: export-dicom -> import -> spot data (issue 25).

One export and one import of tiny are shared by the module (~1-2 min on a loaded 2-core
machine: the phantom build, 9 demons registrations and the dose matrices); the bad-DICOM
cases edit copies of the export and stop at the checks, before any registration."""

import shutil

import numpy as np
import pytest

pydicom = pytest.importorskip("pydicom")
pytest.importorskip("SimpleITK")

from typer.testing import CliRunner  # noqa: E402

from ipao.cli.main import app  # noqa: E402
from ipao.core.config import config_hash, load_phantom_config  # noqa: E402
from ipao.core.errors import ConfigError, IpaoError  # noqa: E402
from ipao.dicom.contours import fill_contours, mask_contours, polygon_area  # noqa: E402
from ipao.dicom.hu_calibration import load_calibration  # noqa: E402
from ipao.dicom.read import phase_of_description  # noqa: E402

FAST_IMPORT = """
[registration]
inverse_consistency = false
"""


@pytest.fixture(scope="module")
def tiny_phantom():
    from ipao.model.phantom import build_phantom
    cfg = load_phantom_config("tiny")
    return cfg, build_phantom(cfg)


@pytest.fixture(scope="module")
def exported(tiny_phantom, tmp_path_factory):
    from ipao.dicom.export import export_phantom_dicom
    cfg, ph = tiny_phantom
    out = tmp_path_factory.mktemp("dicom") / "tiny_dicom"
    report = export_phantom_dicom(ph, out, load_calibration(), identity=config_hash(cfg))
    # a person's name in the DICOM must not reach the spot data
    for f in out.rglob("*.dcm"):
        ds = pydicom.dcmread(f)
        ds.PatientName = "Doe^Jane"
        ds.save_as(f)
    return out, report


@pytest.fixture(scope="module")
def imported(exported, tmp_path_factory):
    from ipao.dicom.spot_import import import_dicom
    src, _ = exported
    work = tmp_path_factory.mktemp("imported")
    cfg = work / "import.toml"
    cfg.write_text(FAST_IMPORT)
    path, report = import_dicom(src, load_phantom_config("tiny").source, work,
                                import_toml=cfg)
    return path, report


# ---- pieces --------------------------------------------------------------------------------

def test_contours_fill_back_to_the_mask_exactly():
    rng = np.random.default_rng(3)
    for _ in range(100):
        m = rng.random((int(rng.integers(1, 12)), int(rng.integers(1, 12)))) < rng.random()
        loops = mask_contours(m)
        assert np.array_equal(fill_contours(loops, m.shape), m)
        assert abs(sum(polygon_area(c) for c in loops) - m.sum()) < 1e-9
    ring = np.ones((5, 5), bool)
    ring[2, 2] = False  # a hole: an outer loop (counter-clockwise) and a hole (clockwise)
    areas = sorted(polygon_area(c) for c in mask_contours(ring))
    assert areas == [-1.0, 25.0]


def test_calibration_inverts_and_matches_the_dose_engine(tmp_path):
    from ipao.dose import rsp_from_density
    cal = load_calibration()
    d = np.array([0.001, 0.2, 0.26, 0.5, 1.0, 1.04, 1.06, 1.75])
    hu = cal.hu_of_density(d)
    assert np.allclose(cal.density(hu), d, atol=1e-12)
    assert np.allclose(cal.rsp(hu), rsp_from_density(d), atol=1e-12)
    assert -1010 < hu[0] < -990 and -760 < hu[2] < -720 and 0 < hu[5] < 60
    bad = tmp_path / "cal.toml"
    bad.write_text("points = [[-1000.0, 0.001, 0.001], [-1100.0, 1.0, 1.0]]\n")
    with pytest.raises(ConfigError, match="must rise strictly"):
        load_calibration(bad)


def test_phase_of_description():
    assert phase_of_description("4DCT 30% phase") == 3
    assert phase_of_description("Gated, 90.0%") == 9
    assert phase_of_description("T=0%") == 0
    assert phase_of_description("CT average") is None
    assert phase_of_description("25%") is None


# ---- export --------------------------------------------------------------------------------

def test_export_writes_ten_series_and_a_structure_set(exported, tiny_phantom):
    out, report = exported
    _, ph = tiny_phantom
    nz = ph.grid.shape[2]
    folders = sorted(p for p in out.iterdir() if p.is_dir())
    assert [p.name for p in folders] == [f"CT_phase_{s:02d}" for s in range(10)]
    assert all(len(list(p.glob("*.dcm"))) == nz for p in folders)
    ds = pydicom.dcmread(folders[5] / "CT_010.dcm")
    assert ds.Modality == "CT" and phase_of_description(ds.SeriesDescription) == 5
    # pixel (row, column) holds ipao voxel (column, ny - 1 - row) of that slice
    hu = ds.pixel_array.astype(float)
    expect = load_calibration().hu_of_density(ph.density(5)[:, ::-1, 10].T)
    assert np.abs(hu - expect).max() <= 0.5
    rs = pydicom.dcmread(out / "RS_reference.dcm")
    names = [r.ROIName for r in rs.StructureSetROISequence]
    assert {"External", "CTV", "ITV", "Heart", "Esophagus", "Lung_R", "Lung_L"} <= set(names)
    assert rs.ReferencedFrameOfReferenceSequence[0].FrameOfReferenceUID == ds.FrameOfReferenceUID
    assert report.n_contours > 50


def test_export_refuses_a_non_empty_directory(tiny_phantom, tmp_path):
    from ipao.dicom.export import export_phantom_dicom
    _, ph = tiny_phantom
    (tmp_path / "keep.txt").write_text("x")
    with pytest.raises(IpaoError, match="not an empty directory"):
        export_phantom_dicom(ph, tmp_path, load_calibration())
    assert [p.name for p in tmp_path.iterdir()] == ["keep.txt"]


# ---- round trip ------------------------------------------------------------------------------

@pytest.mark.slow
def test_roundtrip_roi_volumes_within_2_percent(imported, tiny_phantom):
    _, report = imported
    _, ph = tiny_phantom
    masks = ph.roi_masks(ph.reference_phase)
    vv = ph.grid.voxel_volume_cm3
    for roi in ("CTV", "ITV", "CTV+1cm", "heart", "esophagus", "right lung", "healthy lung",
                "body"):
        want = float(masks[roi].sum()) * vv
        got = report.roi_volumes_cm3[roi]
        assert abs(got / want - 1) <= 0.02, (roi, got, want)


@pytest.mark.slow
def test_roundtrip_registration_matches_the_known_deformation(imported, tiny_phantom):
    _, report = imported
    _, ph = tiny_phantom
    patient = report.patient
    itv = ph.roi_masks(ph.reference_phase)["ITV"]
    pts = ph.grid.centres(np.flatnonzero(itv.ravel()))
    errors, largest = [], 0.0
    for s in range(10):
        if s == ph.reference_phase:
            continue
        true = ph.pull_points(s, pts) - pts
        est = patient.pull_points(s, pts) - pts
        errors.append(10.0 * np.linalg.norm(est - true, axis=1))
        largest = max(largest, 10.0 * float(np.linalg.norm(true, axis=1).max()))
    err = np.concatenate(errors)
    print(f"registration error inside the ITV: mean {err.mean():.2f} mm, "
          f"p95 {np.percentile(err, 95):.2f} mm (largest true displacement {largest:.1f} mm)")
    assert largest > 5.0  # the test means something: the tumour does move
    assert err.mean() <= 1.0
    assert np.percentile(err, 95) <= 2.0
    for q in patient.quality:
        assert q.jacobian_min > 0


@pytest.mark.slow
def test_roundtrip_spot_file_is_valid_with_provenance_and_no_names(imported, exported):
    from ipao.core.store import read_spot_data
    path, report = imported
    data = read_spot_data(path)
    assert data.n_phases == 10 and data.n_spots == report.n_spots > 0
    assert {"CTV", "CTV+1cm", "heart", "esophagus", "healthy lung"} <= set(data.rois)
    prov = data.provenance
    ds = pydicom.dcmread(next((exported[0] / "CT_phase_03").glob("*.dcm")))
    assert prov["dicom_phase_03_series_uid"] == ds.SeriesInstanceUID
    assert prov["dicom_study_uid"] == ds.StudyInstanceUID
    assert len(prov["dicom_rtstruct_sha256"]) == 64
    assert not any("Doe" in str(v) or "Jane" in str(v) for v in prov.values())
    assert b"Doe" not in path.read_bytes()
    # the phases differ (the pull maps moved the dose), the reference one is the phantom's
    assert (data.dose_influence[4] != data.dose_influence[0]).nnz > 0


# ---- bad DICOM: one line, exit 2, nothing written ---------------------------------------------

def _edit_files(files, fn):
    for f in files:
        ds = pydicom.dcmread(f)
        fn(ds)
        ds.save_as(f)


def _phase_files(root, s):
    return sorted((root / f"CT_phase_{s:02d}").glob("*.dcm"))


def _set_contour(root, roi_name, fn):
    f = root / "RS_reference.dcm"
    ds = pydicom.dcmread(f)
    number = next(r.ROINumber for r in ds.StructureSetROISequence if r.ROIName == roi_name)
    rc = next(r for r in ds.ROIContourSequence if r.ReferencedROINumber == number)
    fn(rc.ContourSequence[len(rc.ContourSequence) // 2])
    ds.save_as(f)


def _shift_x(ds):
    p = [float(v) for v in ds.ImagePositionPatient]
    ds.ImagePositionPatient = [p[0] + 1.0, p[1], p[2]]


def _frame(ds):  # a structure set of another scan: consistently another Frame of Reference
    ds.FrameOfReferenceUID = "1.2.3.4"
    ds.ReferencedFrameOfReferenceSequence[0].FrameOfReferenceUID = "1.2.3.4"
    for r in ds.StructureSetROISequence:
        r.ReferencedFrameOfReferenceUID = "1.2.3.4"


def _rename_heart(ds):
    for r in ds.StructureSetROISequence:
        if r.ROIName == "Heart":
            r.ROIName = "Cardiac"


def _bowtie(c):  # a self-crossing outline with area: refused (its fill would be a guess)
    z = float(c.ContourData[2])
    c.ContourData = [0.0, 0.0, z, 20.0, 20.0, z, 20.0, 0.0, z, 0.0, 20.0, z]
    c.NumberOfContourPoints = 4


BAD = {
    "missing phase": (lambda r: shutil.rmtree(r / "CT_phase_03"), "missing phase(s) 3"),
    "duplicate phase": (lambda r: _edit_files(_phase_files(r, 4), lambda d: setattr(
        d, "SeriesDescription", "4DCT 30% phase")), "duplicate phase 3"),
    "non-CT modality": (lambda r: _edit_files(_phase_files(r, 2), lambda d: setattr(
        d, "Modality", "MR")), "modality 'MR'"),
    "mixed orientation": (lambda r: _edit_files(_phase_files(r, 6)[:1], lambda d: setattr(
        d, "ImageOrientationPatient", [1, 0, 0, 0, 0.9998477, 0.0174524])), "mixed orientations"),
    "mixed grids": (lambda r: _edit_files(_phase_files(r, 2), _shift_x), "mixed grids"),
    "missing slice": (lambda r: _phase_files(r, 1)[20].unlink(), "missing slice"),
    "frame of reference": (lambda r: _edit_files([r / "RS_reference.dcm"], _frame),
                           "another scan"),
    "open contour": (lambda r: _set_contour(r, "CTV", lambda c: setattr(
        c, "ContourGeometricType", "OPEN_PLANAR")), "OPEN_PLANAR contour"),
    "self-crossing contour": (lambda r: _set_contour(r, "Heart", _bowtie), "crosses itself"),
    "missing ROI": (lambda r: _edit_files([r / "RS_reference.dcm"], _rename_heart),
                    "no ROI for heart"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_dicom_one_line_error_and_nothing_written(case, exported, tmp_path):
    src, _ = exported
    root = tmp_path / "dicom"
    shutil.copytree(src, root)
    edit, message = BAD[case]
    edit(root)
    out = tmp_path / "out"
    out.mkdir()
    r = CliRunner().invoke(app, ["import", str(root), "--patient",
                                 load_phantom_config("tiny").source, "--out", str(out), "-q"])
    assert r.exit_code == 2, r.output
    lines = [ln for ln in r.output.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), r.output
    assert message in lines[0], lines[0]
    assert "Traceback" not in r.output
    assert list(out.iterdir()) == []


def test_export_dicom_cli_refuses_an_unknown_phantom(tmp_path):
    r = CliRunner().invoke(app, ["export-dicom", "--phantom", "nope", "--out", str(tmp_path / "x")])
    assert r.exit_code == 2 and r.output.startswith("error: unknown phantom")
    assert not (tmp_path / "x").exists()


# ---- registration domain: clinical grids cropped and coarsened --------------------------------

def test_registration_domain_crops_to_the_body_then_drops_fine_levels():
    from ipao.dicom.registration import RegistrationConfig, _levels, registration_domain
    body = np.zeros((100, 80, 60), bool)
    body[30:60, 20:50, 10:50] = True
    sp = (3.0, 3.0, 3.0)
    box, f = registration_domain(body.shape, sp, body, RegistrationConfig(max_voxels=480_000))
    assert f == 1 and all(b == slice(0, n) for b, n in zip(box, body.shape, strict=True))
    box, f = registration_domain(body.shape, sp, body, RegistrationConfig(max_voxels=110_000))
    # 20 mm margin = 7 voxels of 3 mm, clipped to the grid; 44 x 44 x 54 = 104,544 voxels fit
    assert box == (slice(23, 67), slice(13, 57), slice(3, 57)) and f == 1
    _, f = registration_domain(body.shape, sp, body, RegistrationConfig(max_voxels=100_000))
    assert f == 2  # 104,544 / 8 fits
    _, f = registration_domain(body.shape, sp, body, RegistrationConfig(max_voxels=1_000))
    assert f == 4  # nothing fits: the coarsest level
    cfg = _levels(RegistrationConfig(), 2)
    assert cfg.shrink_factors == (4, 2) and cfg.iterations == (80, 60)


def test_registration_without_its_finest_level_still_follows_the_motion(exported, tiny_phantom,
                                                                         tmp_path):
    """The path a clinical grid takes (the finest level left out, the shrink-2 field
    upsampled) on tiny: less exact than the whole registration (0.75 / 1.29 mm), still within
    1 mm mean and 2 mm p95 inside the ITV while the tumour moves > 5 mm."""
    from ipao.dicom.roundtrip import registration_error_mm
    from ipao.dicom.spot_import import import_dicom
    src, _ = exported
    _, ph = tiny_phantom
    cfg = tmp_path / "import.toml"
    cfg.write_text(FAST_IMPORT + "max_voxels = 50000\n")
    _, report = import_dicom(src, load_phantom_config("tiny").source, tmp_path, import_toml=cfg)
    assert {q.voxel_mm for q in report.quality} == {8.0}
    err = registration_error_mm(ph, report.patient)
    print(f"finest level shrink 2: mean {err['mean_mm']:.2f} mm, p95 {err['p95_mm']:.2f} mm")
    assert err["largest_true_mm"] > 5.0
    assert err["mean_mm"] <= 1.0 and err["p95_mm"] <= 2.0


def test_bench_refuses_to_run_nothing(tmp_path):
    r = CliRunner().invoke(app, ["bench", "--no-solvers", "-o", str(tmp_path / "b.json")])
    assert r.exit_code == 2 and r.output.startswith("error: nothing to run")
    assert not (tmp_path / "b.json").exists()


def test_clinical_slices_interpolate_the_phantom_onto_the_clinical_grid(tiny_phantom):
    """The DICOM bench's synthetic CT: each clinical voxel holds the phantom's HU
    interpolated at its centre (air outside the phantom in-plane)."""
    from scipy import ndimage

    from ipao.dicom.bench import _clinical_slices
    _, ph = tiny_phantom
    cal = load_calibration()
    slices, origin, z_mm, _ = _clinical_slices(ph, cal, (96, 80, 30), 3.1, 6.5)
    hu = np.stack(list(slices(5)), axis=2).astype(float)
    g = ph.grid
    h, o = 10 * g.voxel_size_cm, 10 * np.asarray(g.origin_cm)
    axes = [origin[0] + 3.1 * np.arange(96), origin[1] + 3.1 * np.arange(80), z_mm]
    c = list(np.meshgrid(*[(a - o[d]) / h for d, a in enumerate(axes)], indexing="ij"))
    c[2] = np.clip(c[2], 0, g.shape[2] - 1)
    want = ndimage.map_coordinates(cal.hu_of_density(ph.density(5)), c, order=1, cval=-1000.0)
    assert np.abs(hu - want).max() <= 0.51
    assert hu[0, 0, 0] == -1000 and (hu > 0).mean() > 0.05  # air at the corner, tissue inside
