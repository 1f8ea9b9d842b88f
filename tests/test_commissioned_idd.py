"""The depth dose commissioned in water (engine pencil-v2-mcidd, ipao.dose.commissioned_idd):
checked against a table made from Bortfeld's own curve, where the answer is known: at a
tabulated energy the cumulative is exact at slab edges, between energies the range-scaled
interpolation stays close to Bortfeld's curve, and the engine then equals pencil-v2 in water."""

from __future__ import annotations

import numpy as np
import pytest

from ipao.core.errors import ConfigError
from ipao.dose import commissioned_idd as cidd
from ipao.dose import field_dose_influence, load_default_beam_model, pencil_beam_table
from ipao.dose.engine import engine_options
from ipao.model.geometry import Grid

SLAB = 0.1   # the shipped table's slabs (python -m ipao.commission_depth_dose)


def _bortfeld_table(path, bm, energies=None):
    """A table in the shipped format whose slabs are Bortfeld's curve averaged over 1 mm."""
    energies = list(bm.energy_mev) if energies is None else energies
    lines = ["# test table from Bortfeld's curve", f"# machine = {bm.name}",
             "# energy_mev,depth_lo_cm,depth_hi_cm,idd_gy_cm2"]
    for e in energies:
        t = pencil_beam_table(float(e), bm)
        edges = SLAB * np.arange(int(np.ceil(t.max_depth_cm / SLAB)) + 2)
        c = np.interp(edges, t.depth_cm, t.idd_cumulative)
        for k in range(len(edges) - 1):
            lines.append(f"{e:g},{edges[k]:.4f},{edges[k + 1]:.4f},{(c[k + 1] - c[k]) / SLAB:.9e}")
    path.write_text("\n".join(lines) + "\n")
    return path


@pytest.fixture(scope="module")
def bm():
    return load_default_beam_model()


def test_tabulated_energy_is_reproduced_and_between_energies_follows_the_curve(bm, tmp_path):
    dd = cidd.load_commissioned_depth_dose(_bortfeld_table(tmp_path / "t.csv", bm))
    t = pencil_beam_table(100.0, bm)
    got = cidd.commissioned_table(t, dd)
    edges = SLAB * np.arange(int(t.max_depth_cm / SLAB))
    assert np.allclose(np.interp(edges, got.depth_cm, got.idd_cumulative),
                       np.interp(edges, t.depth_cm, t.idd_cumulative), rtol=1e-5, atol=1e-14)
    # halfway between two table energies the interpolated curve is Bortfeld's within 3 % of its
    # peak (peak shape and straggling change between 100 and 110 MeV), its integral within 0.5 %
    mid = pencil_beam_table(105.0, bm)
    m = cidd.commissioned_table(mid, dd)
    assert m.idd_cumulative[-1] == pytest.approx(mid.idd_cumulative[-1], rel=5e-3)
    box = 0.3   # compare 3 mm box averages, as the engine's voxel mean sees them
    z = np.arange(0.5, mid.max_depth_cm - 0.5, 0.1)
    avg = lambda tab: (np.interp(z + box / 2, tab.depth_cm, tab.idd_cumulative)  # noqa: E731
                       - np.interp(z - box / 2, tab.depth_cm, tab.idd_cumulative)) / box
    assert np.max(np.abs(avg(m) - avg(mid))) <= 0.03 * avg(mid).max()


def test_engine_with_a_bortfeld_table_equals_v2_in_water(bm, tmp_path, monkeypatch):
    table = cidd.load_commissioned_depth_dose(
        _bortfeld_table(tmp_path / "t.csv", bm, energies=[90.0, 100.0, 110.0]))
    monkeypatch.setattr(cidd, "load_commissioned_depth_dose", lambda *a, **k: table)
    shape = (31, 50, 31)
    grid = Grid(shape=shape, voxel_size_cm=0.3, origin_cm=(-4.5, 0.0, -4.5))
    pts = grid.centres(np.arange(grid.n_voxels))
    args = (np.ones(shape, np.float32), grid, 180.0, [0.0, 0.0, 0.0], [0.0, 0.6], [0.0, -0.3],
            [100.0, 104.0], pts, bm)
    v2 = field_dose_influence(*args, rel_cutoff=3e-4, engine="pencil-v2").toarray()
    mc = field_dose_influence(*args, rel_cutoff=3e-4, engine="pencil-v2-mcidd").toarray()
    assert np.abs(mc[:, 0] - v2[:, 0]).max() <= 1e-4 * v2[:, 0].max()   # a tabulated energy
    assert np.abs(mc[:, 1] - v2[:, 1]).max() <= 0.03 * v2[:, 1].max()   # between energies


def test_bad_tables_and_machines_are_refused_in_one_line(bm, tmp_path, monkeypatch):
    with pytest.raises(ConfigError, match="not found"):
        cidd.load_commissioned_depth_dose(tmp_path / "missing.csv")
    bad = tmp_path / "bad.csv"
    bad.write_text("# machine = x\n100,0,0.2,1e-9\n100,0.3,0.5,1e-9\n")
    with pytest.raises(ConfigError, match="do not tile"):
        cidd.load_commissioned_depth_dose(bad)
    other = tmp_path / "other.csv"
    other.write_text("# machine = another-machine\n100,0,0.2,1e-9\n100,0.2,0.4,1e-9\n")
    theirs = cidd.load_commissioned_depth_dose(other)
    monkeypatch.setattr(cidd, "load_commissioned_depth_dose", lambda *a, **k: theirs)
    with pytest.raises(ConfigError, match="commissioned for machine 'another-machine'"):
        field_dose_influence(np.ones((5, 5, 5), np.float32), Grid((5, 5, 5), 0.3, (0, 0, 0)),
                             180.0, [0.6, 0.6, 0.6], [0.0], [0.0], [100.0],
                             np.zeros((1, 3)) + 0.6, bm, engine="pencil-v2-mcidd")
    with pytest.raises(ConfigError, match="nuclear halo"):
        engine_options("pencil-v2-mcidd").with_(nuclear_halo=0.1)

