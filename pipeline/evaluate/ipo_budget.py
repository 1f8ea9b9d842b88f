"""How far the study's IPO budget is from IPO's own optimum (issue 24;
results/notes/predictor-vs-horizon.md, "The plan horizon, measured").

IPAO's nominal loss is measured against IPO's nominal plan, made with the source study's budget
(N = 20 time-structure updates x 10 L-BFGS-B iterations, docs/method.md §7.4). When a controller
ends below IPO's nominal objective, the question is whether IPO was at the optimum of its own
problem. This probe re-makes IPO with larger budgets through the very path ``ipao optimize``
takes (:func:`ipao.optimize.run.optimize_file`, the 4DRO start re-made in the same way), on a
hard link to the spot file in a scratch directory, so the stored plans are not touched (a
symbolic link would not do: a linked file's plans are the real file's, ``plans_dir``).

Run: ``OPENBLAS_NUM_THREADS=1 python -m ipao.evaluate.ipo_budget data/P101.h5 --budgets
20x10,60x50`` (one BLAS thread, as ``ipao optimize`` pins it, for the study row to equal the
stored plan).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import tempfile
import time
from pathlib import Path

import pandas as pd

from ..core.atomic import write_frame_atomic
from ..core.config import ExperimentConfig, load_experiment_config
from ..core.errors import IpaoError
from ..core.store import read_plan


def parse_budgets(text: str) -> list[tuple[int, int]]:
    """``"20x10,60x50"`` -> [(20, 10), (60, 50)]: time-structure updates x iterations each."""
    out = []
    for part in text.split(","):
        try:
            updates, iterations = (int(v) for v in part.strip().lower().split("x"))
        except ValueError:
            raise IpaoError(f"budget '{part}': give UPDATESxITERATIONS, e.g. 20x10") from None
        if updates < 1 or iterations < 1:
            raise IpaoError(f"budget '{part}': both counts must be at least 1")
        out.append((updates, iterations))
    return out


def ipo_budget_probe(spot_file: str | Path, budgets: list[tuple[int, int]],
                     cfg: ExperimentConfig | None = None, log=print) -> pd.DataFrame:
    """IPO's nominal objective for each budget.

    Parameters
    ----------
    spot_file : spot-data HDF5 (its stored plans are not read or touched)
    budgets : (updates, iterations_per_update) pairs
    cfg : experiment configuration (default: :func:`load_experiment_config`'s, as
        ``ipao optimize`` reads it); only its budget is changed

    Returns
    -------
    DataFrame with phantom, updates, iterations_per_update, iterations, objective (IPO's
    nominal objective under its final weights' own timing), last_phase_changes (spots whose
    phase changed at the last re-timing) and seconds.
    """
    from ..optimize.run import optimize_file

    spot_file = Path(spot_file).resolve()
    if not spot_file.is_file():
        raise IpaoError(f"spot file {spot_file} not found")
    cfg = load_experiment_config() if cfg is None else cfg
    rows = []
    for updates, iterations in budgets:
        b = dataclasses.replace(cfg.budgets, time_structure_updates=updates,
                                iterations_per_update=iterations)
        run_cfg = dataclasses.replace(cfg, budgets=b)
        # beside the spot file: a hard link needs the same file system
        with tempfile.TemporaryDirectory(prefix=".ipao-ipo-budget-", dir=spot_file.parent) as tmp:
            link = Path(tmp) / spot_file.name
            os.link(spot_file, link)
            t0 = time.perf_counter()
            summary = optimize_file(link, "ipo", "study", run_cfg, progress=False)
            seconds = time.perf_counter() - t0
            changes = read_plan(link, "ipo").arrays.get("phase_changes")
        ipo = summary["methods"]["ipo"]
        row = {"phantom": spot_file.stem, "updates": updates,
               "iterations_per_update": iterations, "iterations": int(ipo["iterations"]),
               "objective": float(ipo["objective"]),
               "last_phase_changes": int(changes[-1]), "seconds": seconds}
        log(f"{row['phantom']} IPO {updates} x {iterations}: objective {row['objective']:.5g}, "
            f"{row['last_phase_changes']} spots changed phase at the last re-timing, "
            f"{seconds:.0f} s")
        rows.append(row)
    return pd.DataFrame(rows)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m ipao.evaluate.ipo_budget",
                                description=__doc__.split("\n")[0])
    p.add_argument("spot_files", nargs="+", type=Path)
    p.add_argument("--budgets", default="20x10,60x50",
                   help="comma-separated UPDATESxITERATIONS (the study's is 20x10)")
    p.add_argument("--config", type=Path, default=None)
    p.add_argument("--out", type=Path, default=None, help="CSV of the rows (default: print only)")
    a = p.parse_args(argv)
    try:
        cfg = load_experiment_config(a.config)
        budgets = parse_budgets(a.budgets)
        frame = pd.concat([ipo_budget_probe(f, budgets, cfg) for f in a.spot_files],
                          ignore_index=True)
    except IpaoError as exc:  # one line and exit code 2, as the other module entry points
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if a.out:
        write_frame_atomic(a.out, frame)
    return 0


if __name__ == "__main__":
    sys.exit(main())
