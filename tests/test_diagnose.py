"""The one-layer-loss probes' measures (ipao.evaluate.diagnose) on hand-made columns."""

import numpy as np
import pytest
import scipy.sparse as sp


def _stack(columns):
    from ipao.dose.products import PhaseStack

    return PhaseStack([sp.csc_array(np.array(columns, dtype=np.float32).T)])


def test_peak_depth_is_the_maximum_of_the_depth_dose_and_the_plateau_is_in_front_of_it():
    from ipao.evaluate.diagnose import peak_depths, proximal_dose

    depth = np.arange(10, dtype=float)
    # spot 0: plateau 1 from depth 0 to 5, peak 4 at depth 6; spot 1: peak at depth 3
    c0 = [1, 1, 1, 1, 1, 1, 4, 0, 0, 0]
    c1 = [1, 1, 2, 5, 0, 0, 0, 0, 0, 0]
    stack = _stack([c0, c1])
    peaks = peak_depths(stack, np.array([0, 1]), np.zeros(2, dtype=np.int64), depth, 1.0)
    np.testing.assert_allclose(peaks, [6.0, 3.0])
    ctv = np.zeros(10, dtype=bool)
    ctv[4:8] = True
    # proximal: more than 1.5 in front of the peak (depth < 4.5 and < 1.5)
    prox, tot, prox_ctv, tot_ctv = proximal_dose(stack, np.array([0, 1]), np.zeros(2, dtype=np.int64),
                                                 np.array([2.0, 1.0]), depth, peaks - 1.5, ctv)
    assert tot == pytest.approx(2 * 10 + 9)
    assert prox == pytest.approx(2 * 5 + 1 * 2)        # spot 0 depths 0..4, spot 1 depths 0..1
    assert tot_ctv == pytest.approx(2 * 6)             # spot 0 at depths 4, 5, 6
    assert prox_ctv == pytest.approx(2 * 1)            # spot 0 at depth 4 only


def test_reordered_fields_keep_each_fields_spots_in_delivery_order():
    from ipao.core.store import SpotTable
    from ipao.evaluate.diagnose import _reordered

    f = np.array([0, 0, 0, 1, 1, 2], dtype=np.int32)
    lay = np.array([0, 0, 1, 2, 3, 4], dtype=np.int32)
    e = np.array([100.0, 100, 90, 110, 100, 120])
    t = SpotTable(f, lay, e, np.arange(6.0), np.zeros(6))
    perm, new = _reordered(t, [2, 1, 0])
    np.testing.assert_array_equal(perm, [5, 3, 4, 0, 1, 2])
    np.testing.assert_array_equal(new.field, [0, 1, 1, 2, 2, 2])
    np.testing.assert_array_equal(new.layer, [0, 1, 2, 3, 3, 4])
    np.testing.assert_array_equal(new.energy_mev, e[perm])
