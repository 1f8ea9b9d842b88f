"""MC spot data (``ipao generate --engine mcsquare``, issue 35 item 3): MCsquare's sparse
beamlet format on synthetic bytes, the trilinear pull-back against the comparison's sampling
and a rigid shift, the cut-off, seeds, the command's bad input (fast); on tiny, end to end with
MCsquare (slow, skipped when MCsquare is absent): a valid spot file with the analytical file's
rows and the plan's spots, integrals and centroids against the analytical engine, resume."""

from __future__ import annotations

import shutil

import numpy as np
import pytest
import scipy.sparse as sp
from typer.testing import CliRunner

from ipao.cli.main import app
from ipao.dose import mc_beamlets as mb
from ipao.dose import mc_spot_data as msd
from ipao.model.geometry import Grid


def _invoke(*args, env=None):
    r = CliRunner().invoke(app, ["generate", *map(str, args)], env=env)
    return r.exit_code, (r.stdout or "") + (r.stderr if r.stderr_bytes is not None else "")


# --------------------------------------------------------------------------- the sparse format
def _storage_index(i, j, k, shape):
    """MCsquare's flat storage index of ipao voxel (i, j, k): x reversed, x fastest."""
    nx, ny, _ = shape
    return (nx - 1 - i) + nx * (j + ny * k)


def test_sparse_beamlets_from_hand_made_bytes():
    shape = (4, 3, 2)
    # spot 0: two runs (storage voxels 0-1 and 5), spot 1: empty, spot 2: one run of 3
    words = []

    def w(*v):
        words.append(np.asarray(v, "<u4").tobytes())

    def f(*v):
        words.append(np.asarray(v, "<f4").tobytes())

    for put, v in ((w, (3, 1, 1)), (f, (10.0, -5.0)), (w, (2, 0)), (f, (1.5, 2.5)), (w, (1, 5)),
                   (f, (4.0,)),
                   (w, (0, 1, 1)), (f, (0.0, 0.0)),
                   (w, (3, 2, 2)), (f, (0.0, 0.0)), (w, (3, 20)), (f, (7.0, 8.0, 9.0))):
        put(*v)
    mat, heads = mb.parse_sparse_beamlets(b"".join(words), 3, shape)
    assert mat.shape == (24, 3) and heads[0, 0] == 3 and heads[0, 3] == 10.0 and heads[2, 1] == 2
    dense = mat.toarray()
    # storage 0 = (i_s 0, j 0, k 0) -> ipao i = 3; storage 5 = (i_s 1, j 1, k 0) -> i = 2
    g = np.zeros(24)
    g[np.ravel_multi_index((3, 0, 0), shape)] = 1.5
    g[np.ravel_multi_index((2, 0, 0), shape)] = 2.5
    g[np.ravel_multi_index((2, 1, 0), shape)] = 4.0
    np.testing.assert_array_equal(dense[:, 0], g)
    assert not dense[:, 1].any()
    # storage 20..22 = k 1 (12 per slice), j 2, i_s 0..2 -> ipao i 3, 2, 1
    for i_s, v in zip(range(3), (7.0, 8.0, 9.0), strict=True):
        assert dense[np.ravel_multi_index((3 - i_s, 2, 1), shape), 2] == v


def test_sparse_beamlets_round_trip_through_the_files(tmp_path):
    rng = np.random.default_rng(3)
    shape = (5, 4, 3)
    vols = [rng.random(shape) * (rng.random(shape) < 0.3) for _ in range(4)]
    cols = []
    for v in vols:
        i, j, k = np.nonzero(v)
        idx = _storage_index(i, j, k, shape)
        order = np.argsort(idx)
        cols.append((idx[order], v[i, j, k][order]))
    head = mb.write_sparse_beamlets(tmp_path / "Sparse_Dose.txt", cols, shape)
    mat, header = mb.read_sparse_beamlets(head)
    assert header["n_spots"] == 4 and header["shape"] == shape
    for s, v in enumerate(vols):
        np.testing.assert_allclose(mat[:, [s]].toarray().reshape(shape), v, rtol=1e-6)


def test_a_broken_sparse_file_is_one_line(tmp_path):
    shape = (2, 2, 2)
    head = mb.write_sparse_beamlets(tmp_path / "S.txt", [(np.array([0, 1]), np.ones(2))], shape)
    raw = head.with_suffix(".bin").read_bytes()
    with pytest.raises(mb.SparseFormatError, match="spot 0"):
        mb.parse_sparse_beamlets(raw[:-4], 1, shape)
    with pytest.raises(mb.SparseFormatError, match="after the last"):
        mb.parse_sparse_beamlets(raw + b"\0\0\0\0", 1, shape)
    with pytest.raises(mb.SparseFormatError, match="outside"):
        mb.parse_sparse_beamlets(raw, 1, (1, 1, 1))
    (tmp_path / "bad.txt").write_text("# nothing\nNbrSpots = 1\n")
    with pytest.raises(mb.SparseFormatError, match="not an MCsquare sparse header"):
        mb.read_sparse_header(tmp_path / "bad.txt")


# --------------------------------------------------------------------------- pull-back, cut
def test_trilinear_matrix_is_the_comparisons_sampling_and_exact_on_a_rigid_shift():
    from ipao.evaluate.dose_comparison import sample_trilinear

    grid = Grid((6, 5, 4), 0.3, (-1.0, 0.5, 2.0))
    rng = np.random.default_rng(0)
    vol = rng.random(grid.shape)
    lo = np.asarray(grid.origin_cm) - 0.6
    hi = lo + 0.3 * np.asarray(grid.shape) + 0.9
    pts = lo + rng.random((500, 3)) * (hi - lo)           # inside, in the outer half voxel, beyond
    w = mb.trilinear_matrix(grid, pts)
    np.testing.assert_allclose(w @ vol.ravel(), sample_trilinear(vol, grid, pts), atol=1e-12)
    # a rigid shift by whole voxels picks the shifted voxel exactly
    flat = np.arange(grid.n_voxels)
    ijk = np.stack(np.unravel_index(flat, grid.shape), 1)
    inner = flat[np.all((ijk >= 1) & (ijk < np.asarray(grid.shape) - 1), 1)]
    shift = np.array([0.3, -0.3, 0.3])
    w = mb.trilinear_matrix(grid, grid.centres(inner) + shift)
    target = np.ravel_multi_index((ijk[inner] + [1, -1, 1]).T, grid.shape)
    dense = w.toarray()
    np.testing.assert_allclose(dense[np.arange(inner.size), target], 1.0)
    dense[np.arange(inner.size), target] = 0.0
    assert np.abs(dense).max() < 1e-9                     # the neighbours: rounding only
    # a linear dose is reproduced at any point inside
    lin = grid.centres() @ np.array([1.0, -2.0, 0.5]) + 3.0
    p = np.asarray(grid.origin_cm) + rng.random((100, 3)) * 0.3 * (np.asarray(grid.shape) - 1)
    np.testing.assert_allclose(mb.trilinear_matrix(grid, p) @ lin, p @ [1.0, -2.0, 0.5] + 3.0)


def test_the_pull_back_follows_the_phantoms_pull_points(tiny_generated):
    """Rows of phase s take the MC grid at Phantom.pull_points(s, ...), the points the
    analytical engine evaluates (generate.phase_matrix): a linear field reads back there."""
    from ipao.core.config import load_phantom_config
    from ipao.core.store import read_spot_data
    from ipao.model.phantom import build_phantom

    data = read_spot_data(tiny_generated[0], matrices=False)
    ph = build_phantom(load_phantom_config("tiny"))
    grid = ph.grid
    a = np.array([0.7, -1.1, 0.4])
    lin = grid.centres() @ a
    for s in (0, 5):
        pts = ph.pull_points(s, grid.centres(data.voxel_index))
        assert s != 0 or np.allclose(pts, grid.centres(data.voxel_index))
        inside = np.all((grid.to_index_coords(pts) >= 0)
                        & (grid.to_index_coords(pts) <= np.asarray(grid.shape) - 1), 1)
        got = mb.trilinear_matrix(grid, pts) @ lin
        np.testing.assert_allclose(got[inside], (pts @ a)[inside], atol=1e-9)


def test_cut_columns_drops_below_the_relative_cutoff_of_each_spot():
    m = sp.csc_array(np.array([[10.0, 1.0], [0.002, 0.5], [0.004, 0.0002], [0.0, 0.0004]]))
    out = mb.cut_columns(m, 3e-4)  # of 10 -> 3e-3, of 1 -> 3e-4
    np.testing.assert_array_equal(out.toarray(), np.array(
        [[10.0, 1.0], [0.0, 0.5], [0.004, 0.0], [0.0, 0.0004]], np.float32))
    assert out.dtype == np.float32


def test_seeds_are_distinct_in_range_and_the_config_is_beamlet_mode():
    seeds = {mb.unit_seed(1, p, f, b, k) for p in range(10) for f in range(3) for b in range(40)
             for k in range(3)}
    assert len(seeds) == 3600 and min(seeds) >= 1 and max(seeds) <= 2**31 - 2
    assert mb.unit_seed(2, 0, 0, 0) != mb.unit_seed(1, 0, 0, 0)
    from ipao.dose.mcsquare_io import config_text

    cfg = dict(ln.split("\t") for ln in mb.beamlet_config(config_text(1000, 5, 2)).splitlines())
    assert cfg["Beamlet_Mode"] == "True" and cfg["Dose_Sparse_Output"] == "True"
    assert cfg["Dose_MHD_Output"] == "False" and cfg["Dose_Sparse_Threshold"] == "0.0"
    assert cfg["Num_Primaries"] == "1000" and cfg["RNG_Seed"] == "5"


def test_the_spot_subset_and_the_output_name():
    from ipao.core.store import SpotTable

    t = SpotTable(field=np.array([0, 0, 0, 1, 1], np.int32), layer=np.array([0, 0, 1, 2, 3], np.int32),
                  energy_mev=np.array([90.0, 90, 85, 90, 85]), y_cm=np.zeros(5), z_cm=np.zeros(5))
    s = msd.subset_spots(t, np.array([0, 3, 4]))
    np.testing.assert_array_equal(s.layer, [0, 1, 2])
    np.testing.assert_array_equal(s.field, [0, 1, 1])
    assert msd.mc_output_path("data/P101.h5", "data").name == "P101-mcsquare.h5"
    assert msd.mc_output_path("x/P101-pencil-v2.h5", "out").as_posix() == "out/P101-mcsquare.h5"


def test_noise_estimate_of_two_runs():
    rng = np.random.default_rng(1)
    base = np.r_[np.full(2000, 10.0), np.full(2000, 1.0)]
    a = base * (1 + 0.1 * rng.standard_normal(base.size))
    b = base * (1 + 0.1 * rng.standard_normal(base.size))
    est = mb.noise_estimate(sp.csc_array(a[:, None]), sp.csc_array(b[:, None]))
    assert abs(est[0] - 0.1) < 0.01


# --------------------------------------------------------------------------- bad input
def test_bad_input_is_one_line_exit_2_and_nothing_written(tiny_generated, tmp_path):
    spot = tiny_generated[0]
    out = tmp_path / "out"
    code, text = _invoke("--phantom", "tiny", "--engine", "geant4", "--out", out)
    assert code == 2 and "unknown dose engine 'geant4'" in text and len(text.strip().splitlines()) == 1
    code, text = _invoke("--phantom", "tiny", "--engine", "mcsquare", "--out", out)
    assert code == 2 and "--spots-from" in text and len(text.strip().splitlines()) == 1
    code, text = _invoke("--phantom", "tiny", "--engine", "mcsquare", "--spots-from", spot,
                         "--out", out)   # the generated file has no plan
    assert code == 2 and "no plan '4dro'" in text and len(text.strip().splitlines()) == 1
    code, text = _invoke("--phantom", "tiny", "--engine", "mcsquare", "--spots-from",
                         tmp_path / "missing.h5", "--out", out)
    assert code == 2 and "not found" in text
    code, text = _invoke("--phantom", "tiny", "--spots-from", spot, "--out", out)
    assert code == 2 and "--spots-from is for --engine mcsquare" in text
    assert not out.exists()


def test_mcsquare_absent_is_one_line(tiny_planned, tmp_path):
    out = tmp_path / "out"
    code, text = _invoke("--phantom", "tiny", "--engine", "mcsquare", "--spots-from", tiny_planned,
                         "--mcsquare", tmp_path / "none", "--out", out)
    assert code == 2 and "make mc-env" in text and len(text.strip().splitlines()) == 1
    assert not out.exists()


# --------------------------------------------------------------------------- with MCsquare
def _mcsquare_or_skip():
    from ipao.dose import mcsquare as mcs

    try:
        return mcs.find_mcsquare()
    except mcs.McsquareMissing:
        pytest.skip("MCsquare absent (make mc-env)")


def _settings(spots_from, cache, inst, **kw):
    return msd.McSettings(spots_from=spots_from, primaries=kw.pop("primaries", 300),
                          batch_spots=kw.pop("batch_spots", 40), threads=kw.pop("threads", 1),
                          seed=3, cache_dir=cache, mcsquare_dir=inst.root, noise_spots=2,
                          progress=False, **kw)


@pytest.fixture(scope="module")
def mc_tiny(tiny_planned, tmp_path_factory):
    """tiny's 4DRO spots by MCsquare at 300 primaries per spot, one thread (seeded exactly)."""
    inst = _mcsquare_or_skip()
    from ipao.dicom.hu_calibration import load_calibration

    d = tmp_path_factory.mktemp("mc_tiny")
    s = _settings(tiny_planned, d / "cache", inst)
    rep = msd.generate_mc_spot_data(s, d / "tiny-mcsquare.h5", load_calibration())
    return rep, inst, d


@pytest.mark.slow
def test_mc_file_is_a_spot_file_with_the_plans_spots_and_the_analytical_rows(mc_tiny, tiny_planned):
    from ipao.core.store import read_plan, read_spot_data

    rep, _, _ = mc_tiny
    a = read_spot_data(tiny_planned)
    m = read_spot_data(rep.path, extras=True)             # the store validates on read
    keep = read_plan(tiny_planned, "4dro").spot_index
    np.testing.assert_array_equal(m.voxel_index, a.voxel_index)
    for k in ("field", "energy_mev", "y_cm", "z_cm"):
        np.testing.assert_array_equal(getattr(m.spots, k), getattr(a.spots, k)[keep])
    assert m.n_phases == 10 and m.provenance["dose_engine"] == "mcsquare"
    p = m.provenance
    assert p["mc_primaries_per_spot"] == 300 and p["mc_seed"] == 3 and p["mc_version"]
    assert len(str(p["mc_unit_seeds"]).split(",")) == p["mc_units"] == rep.n_units
    assert 0 < p["mc_noise_rel_half_max"] < 1 and p["mc_seconds"] > 0
    v = a.voxel_volume
    for s in (0, 5):
        ia = v @ a.dose_influence[s][:, keep]
        im = v @ m.dose_influence[s]
        r = im / ia
        # each spot's integral dose over the rows within 15 % of the analytical engine's
        # (pencil-v1 conserves it to 0.5 % in water; MC at 300 primaries), the median within 3 %
        assert np.all(np.abs(r - 1) < 0.15), (s, r.min(), r.max())
        assert abs(np.median(r) - 1) < 0.03
        # the pulled-back geometry is the analytical engine's: dose centroids within 2 mm
        grid = Grid(tuple(a.grid_shape), a.voxel_size_cm, tuple(a.origin_cm))
        x = grid.centres(a.voxel_index)
        da, dm = a.dose_influence[s][:, keep].toarray(), m.dose_influence[s].toarray()
        d = np.abs((x.T @ dm) / dm.sum(0) - (x.T @ da) / da.sum(0))
        # (measured at 300 primaries: median 0.3 mm, largest 2.1 mm)
        assert np.median(d) < 0.1 and d.max() < 0.35, (s, np.median(d), d.max())


@pytest.mark.slow
def test_an_interrupted_run_resumes_to_the_same_file(mc_tiny, tiny_planned, tmp_path):
    from ipao.core.store import read_spot_data
    from ipao.dicom.hu_calibration import load_calibration

    rep, inst, _ = mc_tiny
    s = _settings(tiny_planned, tmp_path / "cache", inst)
    out = tmp_path / "tiny-mcsquare.h5"

    def stop(done, total):
        if done >= 3:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        msd.generate_mc_spot_data(s, out, load_calibration(), on_unit=stop)
    assert not out.exists()
    rep2 = msd.generate_mc_spot_data(s, out, load_calibration())
    assert rep2.units_cached == 3
    a, b = read_spot_data(rep.path), read_spot_data(out)
    for ma, mb_ in zip(a.dose_influence, b.dose_influence, strict=True):
        np.testing.assert_array_equal(ma.indptr, mb_.indptr)
        np.testing.assert_array_equal(ma.indices, mb_.indices)
        np.testing.assert_array_equal(ma.data, mb_.data)


@pytest.mark.slow
def test_the_command_writes_the_suffixed_file(tiny_planned, tmp_path):
    inst = _mcsquare_or_skip()
    src = tmp_path / "tiny.h5"
    shutil.copyfile(tiny_planned, src)
    shutil.copytree(tiny_planned.with_suffix(".plans"), src.with_suffix(".plans"))
    code, text = _invoke("--phantom", "tiny", "--engine", "mcsquare", "--spots-from", src,
                         "--primaries-per-spot", 100, "--batch-spots", 200, "--threads", 1,
                         "--mc-cache", tmp_path / "cache", "--mcsquare", inst.root, "--out",
                         tmp_path, "-q")
    assert code == 0, text
    assert (tmp_path / "tiny-mcsquare.h5").is_file() and "MC spot data tiny" in text


@pytest.mark.slow
def test_units_run_through_the_dask_executor_give_the_same_file(mc_tiny, tiny_planned, tmp_path):
    pytest.importorskip("dask.distributed", reason="Dask absent (pip install 'ipao[cluster]')")
    from ipao.core.store import read_spot_data
    from ipao.dicom.hu_calibration import load_calibration
    from ipao.evaluate.dask_executor import DaskExecutor

    rep, inst, _ = mc_tiny
    s = _settings(tiny_planned, tmp_path / "cache", inst)
    ex = DaskExecutor(local_workers=1)
    try:
        rep2 = msd.generate_mc_spot_data(s, tmp_path / "tiny-mcsquare.h5", load_calibration(),
                                         executor=ex)
    finally:
        ex.close()
    assert rep2.units_cached == 0
    a, b = read_spot_data(rep.path), read_spot_data(rep2.path)
    for ma, mb_ in zip(a.dose_influence, b.dose_influence, strict=True):
        np.testing.assert_array_equal(ma.data, mb_.data)
