"""The range shifter in the Monte Carlo inputs (issue 33): what ipao writes for MCsquare carries
a field's slab (parsed back from the written files), and in MCsquare itself the slab lowers R80
in water by its WET (skipped when MCsquare is absent)."""

from __future__ import annotations

import numpy as np
import pytest

from ipao.core.errors import IpaoError
from ipao.dose import field_dose_influence, load_default_beam_model
from ipao.dose import mcsquare as mcs
from ipao.dose import mcsquare_io as mio
from ipao.dose.range_shifter import RangeShifter
from ipao.evaluate import dose_comparison as dc
from ipao.model.geometry import Grid

GRID = Grid((20, 9, 9), 0.3, (0.0, -1.2, -1.2))
ISO = (3.0, 0.0, 0.0)


def _mcsquare_or_skip():
    try:
        return mcs.find_mcsquare()
    except mcs.McsquareMissing:
        pytest.skip("MCsquare absent (make mc-env)")


def _fake_install(tmp_path):
    """An MCsquare directory with a Water material and a dummy binary: enough to write inputs."""
    root = tmp_path / "mcsquare"
    (root / "Materials" / "Water").mkdir(parents=True)
    (root / "Materials" / "list.dat").write_text("17 Water\n")
    (root / "Materials" / "Water" / "Material_Properties.dat").write_text("Density 1.0\n")
    (root / "Materials" / "Water" / "G4_Stop_Pow.dat").write_text("1 260.8\n100 7.29\n300 3.0\n")
    (root / "MCsquare_linux").write_text("#!/bin/sh\nexit 1\n")
    (root / "MCsquare_linux").chmod(0o755)
    return mcs.find_mcsquare(root)


def _field(wet, energies=(100.0, 120.0), dist=30.0):
    n = len(energies)
    return mio.McField(270.0, ISO, np.asarray(energies, float), np.zeros(n), np.zeros(n),
                       np.ones(n), wet, dist)


def test_the_written_inputs_carry_the_range_shifter_with_its_wet(tmp_path):
    """A field with a 2.5 cm shifter at 32 cm: the library has the water slab (Water's label,
    1 g/cm3), the plan names it on that field and puts it IN on every control point with the
    WET and distance in mm; the primaries start upstream of the slab; the open field beside it
    has none; without any shifter the files are the open beam's."""
    inst = _fake_install(tmp_path)
    bm = load_default_beam_model()
    eng = mcs.McsquareEngine(inst, bm.with_range_shifter(RangeShifter(2.5, 32.0)), threads=1)
    assert eng.beam_model.range_shifter is None   # MCsquare gets the open beam's protons per MU
    ct = mcs.McsquareCT("water", np.zeros(GRID.shape, np.float32),
                        mio.ScannerCalibration(np.array([-1024.0, 3000.0]), np.ones(2),
                                               (-1024.0,), (17,), ("Water",)), GRID)
    files = eng.inputs(ct, [_field(2.5, dist=32.0), _field(0.0)], 1000, 3)
    bdl = mio.read_beam_data_library(files["BDL.txt"])
    (rs,) = bdl["range_shifters"]
    assert rs["RS_ID"] == mio.RANGE_SHIFTER_ID and rs["RS_type"] == "binary"
    assert int(rs["RS_material"]) == 17 and float(rs["RS_density"]) == pytest.approx(1.0)
    assert float(rs["RS_WET"]) == pytest.approx(25.0)
    assert bdl["nozzle_mm"] >= 10 * (32.0 + 2.5)
    with_rs, open_field = mio.read_plan_range_shifters(files["PlanPencil.txt"])
    assert with_rs["id"] == mio.RANGE_SHIFTER_ID and with_rs["type"] == "binary"
    assert len(with_rs["layers"]) == 2   # one per control point (energy)
    for setting, dist_mm, wet_mm in with_rs["layers"]:
        assert setting == "IN"
        assert dist_mm == pytest.approx(320.0) and wet_mm == pytest.approx(25.0)
    assert open_field["id"] is None and open_field["layers"] == []
    bare = eng.inputs(ct, [_field(0.0)], 1000, 3)
    assert "Range Shifter" not in bare["BDL.txt"] and "RangeShifter" not in bare["PlanPencil.txt"]
    assert mio.read_beam_data_library(bare["BDL.txt"])["nozzle_mm"] < 100.0


def test_a_spot_files_record_of_its_range_shifters():
    assert mio.range_shifters_of({}, 2) == [(0.0, 30.0), (0.0, 30.0)]
    prov = {"range_shifter_wet_cm": "0,2.5", "range_shifter_distance_cm": 25.0}
    assert mio.range_shifters_of(prov, 2) == [(0.0, 25.0), (2.5, 25.0)]
    for bad in ({"range_shifter_wet_cm": "2.5"}, {"range_shifter_wet_cm": "a,b"},
                {"range_shifter_wet_cm": "0,40"}):
        with pytest.raises(IpaoError, match="range_shifter_wet_cm"):
            mio.range_shifters_of(bad, 2)


def _r80_mm(dose, grid, frame):
    return 10.0 * dc.r80(frame.slab_depths(), dc.integrated_depth_dose(dose, frame)).r80_cm


def test_mcsquares_range_shifter_lowers_r80_in_water_by_its_wet():
    """One 100 MeV spot in a water box of 1 mm voxels, with and without a 2 cm shifter at
    30 cm: MC's R80 (laterally integrated depth dose) moves by the WET plus the air between
    the slab and the box, which MCsquare transports and ipao's engine leaves out (here 23.95 cm
    of air, ~0.25 mm of water: its density 1.20479e-3 g/cm3, MCsquare's value, times Air's
    mass stopping power over Water's at the energy after the slab). ipao's own shift on the
    same grid is the WET within 0.01 mm. Tolerance 0.2 mm: the shift's standard deviation
    over seeds at 1e4 primaries was 0.03 mm (5 seeds, measured; 0.013 mm at 80 MeV with 3 cm),
    so 0.2 mm is over 6 sd, and well below the 1 mm a misread thickness (mm for cm) or a
    missing slab would move it."""
    inst = _mcsquare_or_skip()
    bm = load_default_beam_model()
    grid = Grid((90, 45, 45), 0.1, (0.0, -2.2, -2.2))
    iso = (6.0, 0.0, 0.0)
    frame = dc.BeamFrame.of(grid, 270.0, iso, 0.0, 0.0)
    wet, dist, e = 2.0, 30.0, 100.0
    materials = mio.read_materials(inst.materials_dir, ["Water", "Air"])
    ct = mcs.water_ct(grid, materials)
    mc_r80, ipao_r80 = {}, {}
    with mcs.McsquareEngine(inst, bm, threads=1, cache_dir=None) as eng:
        for w in (0.0, wet):
            f = mio.McField(270.0, iso, np.array([e]), np.zeros(1), np.zeros(1), np.ones(1),
                            w, dist)
            run = eng.run(ct, [f], 10_000, 11 if w else 10)
            mc_r80[w] = _r80_mm(run.dose.astype(float), grid, frame)
            b = bm.with_range_shifter(RangeShifter(w, dist)) if w else bm
            m = field_dose_influence(np.ones(grid.shape, np.float32), grid, 270.0, iso,
                                     np.zeros(1), np.zeros(1), np.array([e]), grid.centres(), b)
            ipao_r80[w] = _r80_mm(m.toarray().reshape(grid.shape), grid, frame)
    assert ipao_r80[0.0] - ipao_r80[wet] == pytest.approx(10 * wet, abs=0.01)
    e_after = RangeShifter(wet, dist).residual_energy_mev(e)
    air_path_cm = dist - (iso[0] - (grid.origin_cm[0] - 0.5 * grid.voxel_size_cm))
    s_ratio = float(materials["Air"].mass_stopping_power(e_after)
                    / materials["Water"].mass_stopping_power(e_after))
    air_mm = 10.0 * air_path_cm * 1.20479e-3 * s_ratio
    assert 0.2 < air_mm < 0.3
    assert mc_r80[0.0] - mc_r80[wet] == pytest.approx(10 * wet + air_mm, abs=0.2)
