"""The phase stack holds the spot file's matrices once (issue 13, memory).

* ``read_spot_data`` lays every phase end to end in one buffer, and a stack over those
  matrices is a view of it, not a copy;
* a stack restricted to a plan's spot set shares the parent's memory and gives, bit for bit,
  the products of a stack built from copied columns (``restrict_to_spots``);
* matrices that do not lie end to end (the generic case) are still stacked correctly.
"""

import numpy as np
import pytest
import scipy.sparse as sp

from ipao.core.store import read_spot_data, write_spot_data
from ipao.dose.products import PhaseStack, layer_matrix
from ipao.optimize.common import restrict_to_spots
from ipao.optimize.objectives import ObjectiveSet
from ipao.optimize.problem import PowerMean, RobustRows, ScenarioSet
from synthetic import make_spot_data


@pytest.fixture(scope="module")
def stored(tmp_path_factory):
    data = make_spot_data(n_spots_per_layer=20, n_layers=3, seed=11)
    path = tmp_path_factory.mktemp("mem") / "syn.h5"
    write_spot_data(path, data)
    return data, path


def test_read_matrices_lie_end_to_end_and_the_stack_is_a_view(stored):
    data, path = stored
    back = read_spot_data(path)
    stack = PhaseStack(back.dose_influence)
    for p, m in enumerate(back.dose_influence):
        assert np.shares_memory(stack.data, m.data)
        assert np.shares_memory(stack.indices, m.indices)
        ref = sp.csc_array(data.dose_influence[p])
        assert (abs(stack.phase_matrix(p) - ref.astype(np.float32)) > 0).nnz == 0
    assert stack.nnz == sum(m.nnz for m in data.dose_influence)


def test_matrices_in_separate_buffers_are_copied_into_one_stack(stored):
    data, _ = stored
    mats = [sp.csc_array(m).astype(np.float32) for m in data.dose_influence]
    stack = PhaseStack(mats)
    assert not np.shares_memory(stack.data, mats[0].data)
    rng = np.random.default_rng(2)
    phases = rng.integers(0, len(mats), data.n_spots)
    x = rng.uniform(0.1, 2.0, data.n_spots)
    want = sum(m.astype(np.float64) @ np.where(phases == p, x, 0.0) for p, m in enumerate(mats))
    assert np.allclose(stack.dose(phases, x), want, rtol=1e-12, atol=0)


def test_a_view_of_part_of_a_buffer_is_not_mistaken_for_the_whole(stored):
    # two phases whose data are slices of one buffer with a gap between them
    data, _ = stored
    m0, m1 = (sp.csc_array(m).astype(np.float32) for m in data.dose_influence[:2])
    buf = np.concatenate([m0.data, np.full(5, 7.0, np.float32), m1.data])
    a = sp.csc_array((buf[:m0.nnz], m0.indices, m0.indptr), shape=m0.shape)
    b = sp.csc_array((buf[m0.nnz + 5:], m1.indices, m1.indptr), shape=m1.shape)
    stack = PhaseStack([a, b])
    assert np.array_equal(stack.data, np.concatenate([m0.data, m1.data]))


def test_restricted_stack_shares_memory_and_equals_copied_columns(stored):
    data, path = stored
    back = read_spot_data(path)
    full = PhaseStack(back.dose_influence)
    rng = np.random.default_rng(5)
    keep = np.sort(rng.choice(back.n_spots, size=back.n_spots * 2 // 3, replace=False))
    restricted = full.restricted(keep)
    copied = PhaseStack(restrict_to_spots(back, keep).dose_influence)
    assert restricted.data is full.data and restricted.n_spots == keep.size
    assert restricted.nnz == copied.nnz
    m = keep.size
    phases = rng.integers(0, full.n_phases, m)
    x = rng.uniform(0.0, 2.0, m)
    r = rng.normal(size=full.n_vox)
    assert np.array_equal(restricted.dose(phases, x), copied.dose(phases, x))
    assert np.array_equal(restricted.project(phases, r), copied.project(phases, r))
    sub = np.arange(0, m, 3)
    assert np.array_equal(restricted.dose(phases[sub], x[sub], sub),
                          copied.dose(phases[sub], x[sub], sub))
    for a, b in zip(layer_matrix(restricted, sub, phases[sub]),
                    layer_matrix(copied, sub, phases[sub]), strict=True):
        assert np.array_equal(a, b)
    for p in range(full.n_phases):
        pa, pb = restricted.phase_matrix(p), copied.phase_matrix(p)
        assert np.array_equal(pa.indptr, pb.indptr) and np.array_equal(pa.data, pb.data)
        assert np.array_equal(pa.indices, pb.indices)
    sa, sb = restricted.submatrix(sub, phases[sub]), copied.submatrix(sub, phases[sub])
    assert (abs(sa - sb) > 0).nnz == 0


def test_robust_scenarios_on_a_restricted_stack_equal_the_copied_ones(stored):
    from ipao.core.config import load_experiment_config
    data, path = stored
    back = read_spot_data(path)
    full = PhaseStack(back.dose_influence)
    keep = np.arange(1, back.n_spots, 2)
    restricted = full.restricted(keep)
    copied = PhaseStack(restrict_to_spots(back, keep).dose_influence)
    obj = ObjectiveSet.from_spot_data(load_experiment_config(), back)
    rng = np.random.default_rng(9)
    scen = [rng.integers(0, full.n_phases, keep.size) for _ in range(5)]
    x = rng.uniform(0.1, 2.0, keep.size)
    f1, g1 = ScenarioSet(restricted, obj, scen, 0, PowerMean(8.0),
                         RobustRows(restricted, obj)).value_grad(x)
    f2, g2 = ScenarioSet(copied, obj, scen, 0, PowerMean(8.0),
                         RobustRows(copied, obj)).value_grad(x)
    assert f1 == f2 and np.array_equal(g1, g2)


def test_restricted_rejects_spots_outside_the_stack(stored):
    data, _ = stored
    stack = PhaseStack(data.dose_influence)
    with pytest.raises(ValueError):
        stack.restricted(np.array([0, data.n_spots]))


def test_extra_amplitude_phases_are_read_into_the_same_buffers(tmp_path):
    # make beyond on P114: a stack of all 10 + k phases must be a view, not a second copy
    data = make_spot_data(n_spots_per_layer=20, n_layers=3, seed=12)
    extra = [sp.csc_array(m * 1.5).astype(np.float32) for m in data.dose_influence[:2]]
    path = write_spot_data(tmp_path / "x.h5", data, extra_dose=((1.15, 1.3), extra))
    back = read_spot_data(path, extra_dose=True)
    amps, mats = back.extra_dose
    assert amps == (1.15, 1.3) and back.n_phases == 10
    stack = PhaseStack(back.dose_influence)
    full = PhaseStack(back.dose_influence + list(mats))
    assert full.n_phases == 12
    assert np.shares_memory(full.data, stack.data) and np.shares_memory(full.indices, stack.indices)
    assert np.shares_memory(full.data, mats[1].data)
    for j, m in enumerate(extra):
        assert (abs(full.phase_matrix(10 + j) - m) > 0).nnz == 0
    # the 10 phases read with the extras are the ones read without them
    plain = PhaseStack(read_spot_data(path).dose_influence)
    np.testing.assert_array_equal(plain.data, stack.data)
    np.testing.assert_array_equal(plain.indptr, stack.indptr)
    assert read_spot_data(path).extra_dose is None


def test_streamed_phases_are_written_one_at_a_time_and_equal_a_list_write(tmp_path):
    import dataclasses
    import gc
    import weakref

    data = make_spot_data(n_spots_per_layer=20, n_layers=3, seed=13)
    mats = [sp.csc_array(m).astype(np.float32) for m in data.dose_influence]
    alive = []

    def phases():
        for m in mats:
            gc.collect()
            alive.append(sum(r() is not None for r in refs))  # earlier phases still held
            c = m.copy()
            refs.append(weakref.ref(c))
            yield c
            del c  # the generator's own reference; what is left is the writer's

    refs: list = []
    shell = dataclasses.replace(data, dose_influence=[])
    streamed = write_spot_data(tmp_path / "s.h5", shell, phases=phases())
    assert alive == [0] * 10  # the writer keeps no phase once it is written
    listed = write_spot_data(tmp_path / "l.h5", data)
    a, b = read_spot_data(streamed), read_spot_data(listed)
    for x, y in zip(a.dose_influence, b.dose_influence, strict=True):
        assert (x != y).nnz == 0
    assert a.provenance == b.provenance


@pytest.mark.parametrize("n, bad, message", [(9, None, "9 phase matrices"),
                                             (11, None, "more than 10"),
                                             (10, 4, "phase 4 has NaN")])
def test_a_bad_phase_stream_leaves_no_file(tmp_path, n, bad, message):
    import dataclasses

    from ipao.core.errors import StoreError

    data = make_spot_data(n_spots_per_layer=10, n_layers=2, seed=14)
    asked = []

    def phases():
        for p in range(n):
            asked.append(p)
            m = sp.csc_array(data.dose_influence[p % 10]).astype(np.float32)
            if p == bad:
                m.data[0] = np.nan
            yield m

    out = tmp_path / "bad.h5"
    with pytest.raises(StoreError, match=message):
        write_spot_data(out, dataclasses.replace(data, dose_influence=[]), phases=phases())
    assert not out.exists() and not list(tmp_path.iterdir())
    if bad is not None:
        assert asked[-1] == bad  # stopped at the bad phase, without computing the rest


def test_generate_holds_at_most_two_phases(monkeypatch, tmp_path):
    # the reference phase (the OAR check's uniform start needs it first) and the current one
    import gc
    import weakref

    import ipao.dose.generate as gen

    real = gen.phase_matrix
    refs, alive = [], []

    def counted(*args, **kwargs):
        gc.collect()
        alive.append(sum(r() is not None for r in refs))
        m = real(*args, **kwargs)
        refs.append(weakref.ref(m))
        return m

    monkeypatch.setattr(gen, "phase_matrix", counted)
    path, report = gen.generate_phantom("tiny", tmp_path, progress=False)
    assert len(alive) == 10 and max(alive) <= 1, alive
    assert report.oar_d2_percent["CTV"] > 100 and all(n > 0 for n in report.nnz)


@pytest.mark.parametrize("restrict", [False, True])
def test_row_restricted_stack_equals_scipy_row_slicing(stored, restrict):
    # RobustRows (IPRO, 4DRO) builds it once per optimize run; it must be the old construction
    # (scipy row slicing of every phase, then a stack) entry for entry, in the same order
    _, path = stored
    stack = PhaseStack(read_spot_data(path).dose_influence)
    if restrict:
        stack = stack.restricted(np.array([0, 3, 4, 7, 12, 13, 19, 25, 40, 59]))
    rng = np.random.default_rng(5)
    rows = np.sort(rng.choice(stack.n_vox, stack.n_vox // 3, replace=False))
    old = PhaseStack([stack.phase_matrix(p)[rows, :] for p in range(stack.n_phases)])
    new = stack.row_restricted(rows)
    assert new.n_vox == rows.size and new.n_spots == stack.n_spots and new.is_compact
    np.testing.assert_array_equal(new.indptr, old.indptr)
    np.testing.assert_array_equal(new.indices, old.indices)
    np.testing.assert_array_equal(new.data, old.data)
    assert new.data.dtype == np.float32 and new.indices.dtype == np.int32
    with pytest.raises(ValueError, match="sorted, unique"):
        stack.row_restricted(rows[::-1])
