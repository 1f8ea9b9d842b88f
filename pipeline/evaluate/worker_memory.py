"""How many evaluation workers the machine's memory holds.

Every worker of ``ipao evaluate`` reads its own dose stacks: the nominal one (the plans' dose
and IPAO's model), the perturbed dose the patient receives under ``--uncertainty``, and the
error scenarios of an IPAO model that averages over them (docs/method.md §7.5.3; one copy each,
shared where they coincide). On P114 one stack is 4.9 GB, so two workers of an uncertainty run
need about 22 GB and two of ``ipao-model-range`` under a setup error about 40 GB: neither fits a
24 GB machine, and ``make beyond``'s ``-j 2`` would have the kernel kill a worker hours into the
run (P114's uncertainty runs were started with ``-j 1`` by hand for this). The estimate below is the stacks' bytes (the
spot file's nominal dose arrays, which a stack holds as they are on disk) plus a base per
process; the driver lowers the worker count to what fits, and says so.
"""

from __future__ import annotations

from pathlib import Path

#: A worker's memory besides its dose stacks: the spot table, objectives, scenario state, numba,
#: scipy and the interpreter. Measured: P114 ipao-model-range, one worker, nominal run: peak RSS
#: 15.20 GB with three stacks of 4.946 GB, i.e. 0.36 GB besides them; rounded up to 1 GB for what
#: other runs hold beside (an irregular-motion run's extra-amplitude phases, the merge).
WORKER_BASE_BYTES = 1_000_000_000


def stacks_per_worker(errors: list[str], model_errors: tuple[str, ...] = ()) -> int:
    """The most dose stacks one worker holds at once over a run's error scenarios ``errors``
    (canonical names, ``nominal`` or ``""`` for none), for an IPAO model over ``model_errors``."""
    most = 1
    for e in errors or [""]:
        held = set(model_errors) | ({e} if e and e != "nominal" else set())
        most = max(most, 1 + len(held))
    return most


def worker_bytes(spot_file: str | Path, errors: list[str], model_errors: tuple[str, ...] = ()) -> int:
    """Estimated peak bytes of one evaluation worker (see the module docstring)."""
    from ..core.store import nominal_dose_bytes

    return stacks_per_worker(errors, model_errors) * nominal_dose_bytes(spot_file) + WORKER_BASE_BYTES


def available_memory_bytes() -> int | None:
    """``MemAvailable`` of /proc/meminfo (memory the kernel can give without swapping, page cache
    included), or None where there is no such file."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        return None
    return None


def workers_that_fit(requested: int, per_worker: int, available: int | None) -> int:
    """``requested`` lowered to the number of workers of ``per_worker`` bytes that ``available``
    bytes hold, at least 1 (one worker is always tried); unchanged when ``available`` is unknown."""
    if available is None or per_worker <= 0:
        return requested
    return max(1, min(requested, available // per_worker))


def fitted_workers(spot_file: str | Path, requested: int, errors: list[str],
                   model_errors: tuple[str, ...] = (),
                   available: int | None = None) -> tuple[int, str | None]:
    """The local worker count to use and, when it is not ``requested`` or even one worker may
    not fit, a one-line warning saying why (``available`` default: :func:`available_memory_bytes`)."""
    per = worker_bytes(spot_file, errors, model_errors)
    avail = available_memory_bytes() if available is None else available
    n = workers_that_fit(requested, per, avail)
    if avail is None:
        return n, None
    if per > avail:
        return n, (f"warning: one evaluation worker holds about {per / 1e9:.1f} GB (dose stacks "
                   f"of {Path(spot_file).name}), {avail / 1e9:.1f} GB are available: it may be "
                   "killed for memory")
    if n < requested:
        return n, (f"warning: --workers {requested} lowered to {n}: each worker holds about "
                   f"{per / 1e9:.1f} GB (dose stacks of {Path(spot_file).name}), "
                   f"{avail / 1e9:.1f} GB are available")
    return n, None
