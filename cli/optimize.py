"""``ipao optimize``: 4DRO, IPO and IPRO plans -> the spot-data file's sidecar plan files."""

from __future__ import annotations

from pathlib import Path

import typer

from ipao.cli.common import user_errors
from ipao.core.errors import IpaoError


def format_summary(summary: dict) -> str:
    """The summary table: objective terms per method, nominal scenario and worst phase."""
    names = summary["term_names"]
    comp = summary["comparison"]
    head = ["method", "scenario"] + names + ["total"]
    rows = []
    for method, v in comp.items():
        rows.append([method, "nominal"] + [f"{t:.4g}" for t in v["nominal_terms"]]
                    + [f"{v['nominal']:.4g}"])
        rows.append([method, f"worst phase ({v['worst_phase_index']})"]
                    + [f"{t:.4g}" for t in v["worst_phase_terms"]] + [f"{v['worst_phase']:.4g}"])
    widths = [max(len(str(r[i])) for r in [head] + rows) for i in range(len(head))]
    lines = ["  ".join(str(c).rjust(w) if i > 1 else str(c).ljust(w)
                       for i, (c, w) in enumerate(zip(r, widths, strict=True)))
             for r in [head] + rows]
    lines.insert(1, "-" * len(lines[0]))
    info = []
    for m, v in summary["methods"].items():
        how = "reused stored plan" if v.get("reused") else \
            f"{v['iterations']} iterations, {v['wall_s']:.2f} s"
        info.append(f"{m}: {how}")
    worst = ", ".join(f"{m} {v['ipro_worst']:.4g}" for m, v in comp.items())
    sp = summary.get("spots", {})
    spot_lines = []
    if sp:
        how = "spot filtering on" if sp.get("filtering") else "spot filtering off"
        spot_lines.append(f"spots: grid {sp['grid']}, plan {sp['plan']} ({how})")
        fd = summary["methods"].get("4dro", {})
        bound = [f"{m} {100 * v['at_bound']:.1f} %" for m, v in summary["methods"].items()
                 if "at_bound" in v]
        before = ""
        if "below_threshold_first" in fd:
            before = (f"before filtering (first pass): {100 * fd['below_threshold_first']:.1f} % "
                      f"of grid spots below the threshold, removed per pass "
                      f"{fd['filter_removed']}; ")
        if bound:
            spot_lines.append(f"at the bound l: {before}after: " + ", ".join(bound)
                              + " of the plan's spots")
    oar = "; ".join(f"{m} " + ", ".join(f"{roi} {d:.1f} %" for roi, d in
                                        v.get("nominal_d2_percent", {}).items())
                    for m, v in comp.items())
    return "\n".join([f"budget: {summary['budget']}; " + "; ".join(info), *spot_lines, *lines,
                      f"worst case over IPRO's scenarios: {worst}",
                      f"OAR D2 in the nominal scenario (% of prescription): {oar}"])


@user_errors
def optimize(
    path: Path = typer.Argument(..., help="Spot-data HDF5 file (from `ipao generate` or your TPS)."),
    method: str = typer.Option("all", "--method", "-m",
                               help="4dro | ipo | ipro | all (or a comma-separated list); or, "
                                    "alone, 4dro-robust: 4DRO robust to the phases and to setup "
                                    "and range errors (needs ipao generate --uncertainty)."),
    budget: str = typer.Option(
        "default", "--budget", "-b",
        help="study (the source study's iteration counts) | converge (to budgets.converge_rtol) "
             "| default (= budgets.default of the config, 'study' as shipped)."),
    config: Path = typer.Option(None, "--config", "-c",
                                help="Experiment configuration TOML (default: experiment.toml of --data, else the packaged one)."),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="Progress bars."),
    store_as: str = typer.Option("4dro", "--store-as",
                                 help="Store the 4DRO plan under this name (with --method 4dro), "
                                      "e.g. 4dro-converge for the IPAO start-plan ablation."),
    robust_errors: str = typer.Option(
        "lung", "--robust-errors", metavar="NAMES",
        help="--method 4dro-robust: the error scenarios (names or sets, as ipao generate "
             "--uncertainty) it is robust to."),
    robust_phases: str = typer.Option(
        "0,5", "--robust-phases",
        help="--method 4dro-robust: the breathing phases of each error scenario in the worst "
             "case (the 10 nominal phases always are); default end-inhale and end-exhale."),
) -> None:
    """Optimize 4DRO, IPO and IPRO plans and store them beside the spot-data file.

    Each plan goes to <file stem>.plans/<method>.h5; the spot-data file is only read.

    IPO and IPRO start from the 4DRO weights (a stored 4DRO plan with the same configuration
    and budget is reused, else 4DRO runs first).
    """
    from ipao.core.config import load_experiment_config
    from ipao.optimize.run import optimize_file, parse_methods  # noqa: F401

    if method.strip() == "4dro-robust":
        from ipao.optimize.run import optimize_fourdro_robust
        try:
            phases = tuple(int(p) for p in robust_phases.split(",") if p.strip())
        except ValueError:
            raise IpaoError(f"--robust-phases {robust_phases!r}: comma-separated phase numbers "
                            "0-9") from None
        summary = optimize_fourdro_robust(path, budget, load_experiment_config(config),
                                          progress=progress, errors=robust_errors, phases=phases)
        m = summary["methods"]["4dro-robust"]
        typer.echo(f"4dro-robust: worst case over {summary['robust_scenarios']} scenarios (10 "
                   f"phases + phases {summary['robust_phases']} of {summary['robust_errors']}): "
                   f"objective {m['objective']:.4g}, {m['iterations']} iterations, "
                   f"{m['wall_s']:.1f} s; {summary['spots']['plan']} of "
                   f"{summary['spots']['grid']} spots kept")
        return
    methods = parse_methods(method)  # validate before reading anything
    # optimize_file checks the plan files (<stem>.plans/<method>.h5) before any work
    cfg = load_experiment_config(config)
    summary = optimize_file(path, methods, budget, cfg, progress=progress, fourdro_name=store_as)
    typer.echo(format_summary(summary))
