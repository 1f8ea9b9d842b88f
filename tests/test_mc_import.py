"""`ipao import --engine mcsquare` (issue 35 item 3): an imported patient's spots computed by
MCsquare on every phase, on the tiny synthetic 4DCT of tests/dicom_synth.py (24 x 24 x 16
voxels of 6 mm; on the default machine its shallow tumour gets a range shifter, so the MC path
carries one). The end-to-end run needs MCsquare (skipped without it; slow); the refusals do
not."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("pydicom")
pytest.importorskip("SimpleITK")

import dicom_synth as synth  # noqa: E402
from typer.testing import CliRunner  # noqa: E402

from ipao.cli.main import app  # noqa: E402
from ipao.dose import mcsquare as mcs  # noqa: E402

FAST, PATIENT = synth.FAST, synth.PATIENT


@pytest.fixture
def case(tmp_path):
    (tmp_path / "patient.toml").write_text(PATIENT)
    (tmp_path / "fast.toml").write_text(FAST)
    (tmp_path / "out").mkdir()
    synth.write_case(tmp_path / "dicom", "flat")
    return tmp_path


def _import(case, *extra):
    args = ["import", str(case / "dicom"), "--patient", str(case / "patient.toml"),
            "--config", str(case / "fast.toml"), "--out", str(case / "out"), "-q",
            "--mc-cache", str(case / "cache")]
    return CliRunner().invoke(app, [*args, *extra])


def test_refusals_are_one_line_exit_2_and_nothing_written(case, monkeypatch):
    monkeypatch.setenv("IPAO_MCSQUARE", str(case / "no-mcsquare"))
    for extra, msg in ((["--engine", "mcsquare"], "MCsquare not found"),
                       (["--engine", "pencil-v1"], "--engine pencil-v1"),
                       (["--engine", "mcsquare", "--primaries-per-spot", "5"], "at least 10"),
                       (["--engine", "mcsquare", "--primaries-per-spot", "1.5"], "whole number"),
                       (["--scheduler", "tcp://x:1"], "--scheduler is for --engine mcsquare")):
        r = _import(case, *extra)
        assert r.exit_code == 2, (extra, r.output)
        lines = r.output.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("error: ") and msg in lines[0], r.output
        assert not any((case / "out").iterdir()) and not (case / "cache").exists()


def test_generate_refuses_an_imported_file_in_one_line(tmp_path):
    """`ipao generate --engine mcsquare --spots-from` an import: the file has no pull maps."""
    import scipy.sparse as sp

    from ipao.core.provenance import provenance
    from ipao.core.store import SpotData, SpotTable, write_spot_data

    n = 2
    data = SpotData(name="imp", grid_shape=(3, 3, 3), voxel_size_cm=1.0, origin_cm=(0, 0, 0),
                    voxel_index=np.arange(27), voxel_volume=np.ones(27),
                    rois={r: np.arange(27) for r in ("CTV", "CTV+1cm", "healthy lung",
                                                     "heart", "esophagus", "body")},
                    spots=SpotTable(field=np.zeros(n, np.int32), layer=np.zeros(n, np.int32),
                                    energy_mev=np.full(n, 100.0), y_cm=np.zeros(n),
                                    z_cm=np.zeros(n)),
                    dose_influence=[], reference_phase=0, mean_period_s=4.0, sd_period_s=0.5,
                    field_angles_deg=np.array([270.0]), provenance=provenance(stage="import"))
    path = write_spot_data(tmp_path / "imp.h5", data,
                           phases=(sp.csc_array((27, n), dtype=np.float32) for _ in range(10)))
    r = CliRunner().invoke(app, ["generate", "--engine", "mcsquare", "--spots-from", str(path),
                                 "--out", str(tmp_path / "o")])
    assert r.exit_code == 2, r.output
    lines = r.output.strip().splitlines()
    assert len(lines) == 1 and "an imported patient" in lines[0] and "ipao import" in lines[0]
    assert not (tmp_path / "o").exists()


@pytest.mark.slow   # two imports with MC and a validate-dose: 15 s of CPU, ~20-50 s of wall
def test_import_computes_mc_spot_data_with_its_ct_registration_and_range_shifter(case):
    """The import writes syn.h5 and syn-mcsquare.h5: the same spots, rows, ROIs and density,
    10 phases of MC beamlets pulled back through the run's registration, the range shifter
    the import chose in MCsquare's inputs, the phantom path's mc_* statistics; a second run
    resumes every unit from the cache (the registration is deterministic) and writes the same
    matrices."""
    inst = _mcsquare_or_skip()
    from ipao.core.store import read_spot_data

    extra = ["--engine", "mcsquare", "--primaries-per-spot", "100", "--threads", "1",
             "--mcsquare", str(inst.root)]
    r = _import(case, *extra)
    assert r.exit_code == 0, r.output
    assert "units (0 from the cache)" in r.output and "wrote" in r.output
    a = read_spot_data(case / "out" / "syn.h5")
    m = read_spot_data(case / "out" / "syn-mcsquare.h5")
    prov = m.provenance
    assert prov["dose_engine"] == "mcsquare" and prov["stage"] == "import"
    assert float(prov["range_shifter_wet_cm"]) > 0 and "Water" in prov["mc_range_shifter"]
    assert int(prov["mc_primaries_per_spot"]) == 100 and int(prov["mc_units"]) == 10
    assert len(prov["mc_unit_seeds"].split(",")) == 10 and prov["mc_noise_rel_half_max"] > 0
    assert "import's own CT numbers" in prov["mc_scanner"]
    assert "registration" in prov["mc_pullback"]
    assert prov["spots_from_plan"] == "all spots of the import"
    np.testing.assert_array_equal(m.voxel_index, a.voxel_index)
    np.testing.assert_array_equal(m.spots.energy_mev, a.spots.energy_mev)
    np.testing.assert_array_equal(m.density, a.density)
    assert len(m.dose_influence) == 10
    ctv = a.rois["CTV"]
    w = np.ones(a.n_spots)
    for ph in (0, 5):
        mc_ctv = (m.dose_influence[ph] @ w)[ctv].mean()
        an_ctv = (a.dose_influence[ph] @ w)[ctv].mean()
        assert 0.7 < mc_ctv / an_ctv < 1.3   # the same spots land on the same tumour
    # the phases differ (the tumour moves) and MC follows them through the registration
    assert abs((m.dose_influence[5] - m.dose_influence[0]).sum()) > 0
    first = [mat.copy() for mat in m.dose_influence]
    r = _import(case, *extra)
    assert r.exit_code == 0, r.output
    assert "10 units (12 from the cache)" in r.output, r.output   # 10 + the 2 noise runs
    again = read_spot_data(case / "out" / "syn-mcsquare.h5")
    for x, y in zip(first, again.dose_influence, strict=True):
        assert (x != y).nnz == 0
    # validate-dose of the imported file has the range shifter on both sides: ipao's engine
    # reproduces the stored columns (made with it), MC's spot rows record it
    import json

    import pandas as pd
    r = CliRunner().invoke(app, ["validate-dose", str(case / "out" / "syn.h5"), "--no-plan",
                                 "--spots-per-field", "2", "--primaries", "5000", "--threads",
                                 "1", "--no-cache", "--mcsquare", str(inst.root), "--out",
                                 str(case / "vd")])
    assert r.exit_code == 0, r.output
    stats = json.loads((case / "vd" / "syn_mc.json").read_text())
    assert stats["stored_columns_check"]["max_rel_diff"] < 1e-4
    assert float(stats["provenance"]["range_shifter_wet_cm"]) == float(prov["range_shifter_wet_cm"])
    rows = pd.read_csv(case / "vd" / "syn_spots.csv", comment="#")
    assert (rows["range_shifter_wet_cm"] == float(prov["range_shifter_wet_cm"])).all()
    water = rows[rows["medium"] == "water"]
    assert (water["sigma_ratio"].between(0.9, 1.1)).all()   # the slab's widening on both sides


def _mcsquare_or_skip():
    try:
        return mcs.find_mcsquare()
    except mcs.McsquareMissing:
        pytest.skip("MCsquare absent (make mc-env)")
