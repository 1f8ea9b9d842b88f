"""The generate stage (ipao.dose.generate): per-phase dose-influence matrices on disk."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from ipao.core.config import load_phantom_config
from ipao.core.store import read_spot_data
from ipao.dose import field_dose_influence, load_default_beam_model, rsp_from_density
from ipao.dose.generate import generate_phantom
from ipao.dose.plan_geometry import build_plan_geometry
from ipao.model.motion import phase_amplitude
from ipao.model.phantom import build_phantom


@pytest.fixture(scope="module")
def tiny_file(tiny_generated):
    """tiny generated with its picture (the session's one generate of tiny, conftest.py)."""
    return tiny_generated


def test_generate_tiny_roundtrip(tiny_file):
    path, report = tiny_file
    data = read_spot_data(path, extras=True)
    assert data.n_phases == 10
    assert data.n_spots == report.n_spots and data.n_voxels == report.n_rows
    for mat in data.dose_influence:
        assert mat.shape == (data.n_voxels, data.n_spots)
        assert mat.dtype == np.float32
        assert np.all(np.isfinite(mat.data)) and mat.data.min() >= 0
        assert mat.nnz > 0
    # each spot deposits dose somewhere in the rows, CTV gets dose from the plan
    d0 = data.dose_influence[data.reference_phase]
    assert np.all(np.diff(d0.indptr) > 0)
    ctv_dose = d0[data.rois["CTV"]].sum(axis=1)
    assert ctv_dose.min() > 0
    # phases differ (the tumour moves in the lung)
    assert abs(data.dose_influence[0] - data.dose_influence[5]).sum() > 1e-3 * d0.sum()
    for name in ("CTV", "CTV+1cm", "heart", "esophagus", "healthy lung", "right lung"):
        assert name in data.rois
    assert not np.intersect1d(data.rois["CTV"], data.rois["healthy lung"]).size
    assert data.density.shape == (10, *data.grid_shape)
    assert (path.parent / "phantom.png").stat().st_size > 10_000
    assert all(m.ok for m in report.matches)
    text = report.format_report()
    assert "CTV volume" in text and "phase 9" in text and "spots" in text


def test_rigid_translation_dose():
    """Rigid shift: pulled phase-s dose equals the reference dose of the shifted spot grid."""
    cfg = load_phantom_config("tiny")
    shift = np.array([0.0, 0.5, 1.0])   # phase 5 vs 0: -0.8 * shift = (0, -0.4, -0.8) = voxel multiples
    cfg = dataclasses.replace(cfg, anatomy={**cfg.anatomy, "deformation": "rigid",
                                            "calibrate": False, "rigid_shift_cm": list(shift)})
    ph = build_phantom(cfg)
    plan = build_plan_geometry(ph, cfg)
    bm = load_default_beam_model()
    s = 5
    delta = (phase_amplitude(s)[0] - phase_amplitude(ph.reference_phase)[0]) * shift
    rows = np.flatnonzero(ph.roi_masks(ph.reference_phase)["CTV+1cm"].ravel())
    p = ph.grid.centres(rows)
    pulled = ph.pull_points(s, p)
    np.testing.assert_allclose(pulled, p + delta, atol=1e-9)
    angle = float(plan.gantry_deg[0])
    from ipao.model.geometry import beam_lateral_axes
    u, w = beam_lateral_axes(angle)
    y, z, e = plan.y_cm, plan.z_cm, plan.energy_mev
    dose_s = field_dose_influence(rsp_from_density(ph.density(s)), ph.grid, angle,
                                  plan.isocentre_cm, y + delta @ u, z + delta @ w, e, pulled, bm,
                                  rel_cutoff=0.0).toarray()
    dose_ref = field_dose_influence(rsp_from_density(ph.density(ph.reference_phase)), ph.grid,
                                    angle, plan.isocentre_cm, y, z, e, p, bm,
                                    rel_cutoff=0.0).toarray()
    scale = dose_ref.max()
    assert scale > 0
    assert np.abs(dose_s - dose_ref).max() < 1e-3 * scale
    # and without shifting the spots the doses clearly differ (the test can fail)
    dose_unshifted = field_dose_influence(rsp_from_density(ph.density(s)), ph.grid, angle,
                                          plan.isocentre_cm, y, z, e, pulled, bm,
                                          rel_cutoff=0.0).toarray()
    assert np.abs(dose_unshifted - dose_ref).max() > 0.1 * scale


def test_oar_check_in_report(tiny_file):
    path, report = tiny_file
    o = report.oar_d2_percent
    assert set(o) == {"heart", "esophagus", "CTV"}
    assert o["CTV"] > 90.0 and 0.0 <= o["heart"] < o["CTV"]
    assert "esophagus" in report.format_report()
    prov = read_spot_data(path, matrices=False).provenance
    assert prov["motion_scale_factor"] == 1.0


def test_d2_definition():
    from ipao.dose.generate import d2_gy
    dose = np.arange(100, dtype=float)          # 100 equal voxels: the hottest 2 % are 98, 99
    assert d2_gy(dose, np.ones(100)) == 98.0
    vol = np.ones(100)
    vol[99] = 10.0                               # one voxel holds > 2 % of the volume alone
    assert d2_gy(dose, vol) == 99.0


def test_motion_scale_file_and_provenance(tmp_path):
    path, report = generate_phantom("tiny", tmp_path, progress=False, motion_factor=1.5,
                                    oar_check=False)
    assert path.name == "tiny-m1.5.h5"
    data = read_spot_data(path, matrices=False)
    assert data.provenance["motion_scale_factor"] == 1.5
    motion = next(m for m in report.matches if m.name.startswith("motion"))
    assert abs(motion.target - 1.5 * load_phantom_config("tiny").patient.motion_cm) < 1e-12
    assert motion.ok
