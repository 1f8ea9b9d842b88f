"""The evaluation worker count the memory holds (ipao.evaluate.worker_memory)."""

import pytest

from ipao.evaluate.worker_memory import (
    WORKER_BASE_BYTES,
    fitted_workers,
    stacks_per_worker,
    worker_bytes,
    workers_that_fit,
)

RANGE = ("range+3.5%", "range-3.5%")

@pytest.mark.parametrize("errors, model, want", [
    ([], (), 1),                                            # the study: the nominal stack
    (["nominal"], (), 1),
    (["nominal", "x+3mm", "z-3mm"], (), 2),                 # one truth at a time
    (["nominal"], RANGE, 3),                                # the model's nominal and two errors
    (["range+3.5%"], RANGE, 3),                             # the truth is a model member
    (["nominal", "range-3.5%", "x+3mm"], RANGE, 4),         # a setup truth beside the model
])
def test_stacks_per_worker_counts_each_dose_once(errors, model, want):
    assert stacks_per_worker(errors, model) == want

def test_the_estimate_is_the_bytes_a_read_stack_holds(tiny_generated):
    from ipao.core.store import nominal_dose_bytes, read_spot_data
    from ipao.dose.products import PhaseStack

    path, _ = tiny_generated
    stack = PhaseStack(read_spot_data(path).dose_influence)
    held = stack.data.nbytes + stack.indices.nbytes + stack.indptr.nbytes
    assert nominal_dose_bytes(path) == pytest.approx(held, rel=0.01)
    assert worker_bytes(path, ["nominal", "x+3mm"]) == 2 * nominal_dose_bytes(path) + WORKER_BASE_BYTES

def test_workers_are_lowered_to_what_fits_and_never_below_one():
    gb = 10**9
    assert workers_that_fit(2, 11 * gb, 30 * gb) == 2
    assert workers_that_fit(2, 11 * gb, 16 * gb) == 1
    assert workers_that_fit(2, 20 * gb, 5 * gb) == 1
    assert workers_that_fit(8, 3 * gb, 16 * gb) == 5
    assert workers_that_fit(4, 3 * gb, None) == 4

def test_the_warnings_name_the_sizes(tiny_generated):
    from ipao.core.store import nominal_dose_bytes

    path, _ = tiny_generated
    per = nominal_dose_bytes(path) * 2 + WORKER_BASE_BYTES
    n, msg = fitted_workers(path, 2, ["x+3mm"], available=int(1.5 * per))
    assert n == 1 and msg.startswith("warning: --workers 2 lowered to 1") and "\n" not in msg
    n, msg = fitted_workers(path, 1, ["x+3mm"], available=per // 2)
    assert n == 1 and "may be killed for memory" in msg
    assert fitted_workers(path, 2, ["x+3mm"], available=3 * per) == (2, None)
