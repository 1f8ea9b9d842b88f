"""``ipao evaluate``: replay breathing scenarios for every plan and run IPAO."""

from __future__ import annotations

import re
from pathlib import Path

import typer

from ipao.cli.common import user_errors
from ipao.core.config import MAX_SCENARIOS
from ipao.core.errors import IpaoError

# a Dask scheduler address: [protocol://]host:port (host name, IPv4, or [IPv6])
_SCHEDULER = re.compile(r"((tcp|tls|ucx|ws|wss|inproc)://)?([A-Za-z0-9_.-]+|\[[0-9A-Fa-f:.]+\]):(\d{1,5})")


def check_scheduler(address: str) -> str:
    """Return ``address`` if it has the form ``[tcp://]HOST:PORT``; else a one-line error."""
    m = _SCHEDULER.fullmatch(address.strip())
    if not m or not 0 < int(m.group(4)) < 65536:
        raise IpaoError(f"--scheduler {address!r} is not a scheduler address (expected "
                        "tcp://HOST:PORT, e.g. tcp://10.0.0.5:8786)")
    return address.strip()


@user_errors
def evaluate(
    spot_file: Path = typer.Argument(..., help="Spot-data file with plans (data/<phantom>.h5)."),
    methods: str = typer.Option("4dro,ipo,ipro,ipao", "--methods", "-m",
                                help="Comma-separated methods: 4dro, ipo, ipro, ipao, imported (a "
                                     "plan of ipao import --plan); or, alone, "
                                     "ipao-NAME: IPAO as the variant NAME of data/ablations.toml "
                                     "(e.g. ipao-field, the named field-horizon method)."),
    scenarios: int = typer.Option(None, "--scenarios", "-n",
                                  help="Number of sampled breathing scenarios (default: experiment config, 500)."),
    workers: int = typer.Option(2, "--workers", "-j", help="Local worker processes (1 = in this process)."),
    predictor: str = typer.Option("study", "--predictor",
                                  help="IPAO phase predictor: study, oracle, adaptive-period or adaptive."),
    out: Path = typer.Option(None, "--out", "-o", help="Results directory (default: results/<phantom>)."),
    config: Path = typer.Option(None, "--config", help="Experiment configuration TOML (default: experiment.toml of --data, else the packaged one)."),
    solver: str = typer.Option("newton", "--solver", help="IPAO layer solver: newton, lbfgs or clarabel."),
    budget: str = typer.Option("study", "--budget",
                               help="IPAO layer budget: study (20 iterations) or converge (to tolerance)."),
    scheduler: str = typer.Option(None, "--scheduler", help="Dask scheduler address tcp://HOST:PORT."),
    dask_local: int = typer.Option(None, "--dask-local", help="Run on a Dask LocalCluster of N worker processes."),
    force: bool = typer.Option(False, "--force", help="Discard results of a different run in the output directory."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bar."),
    ablation: str = typer.Option(None, "--ablation",
                                 help="Run IPAO only, as the named variant of data/ablations.toml "
                                      "(start plan, predictor, horizon, rest dose, layer iterations); "
                                      "files are named after it."),
    ablations: Path = typer.Option(None, "--ablations",
                                   help="Ablation file (default: ablations.toml of --data, else the packaged one)."),
    motion: str = typer.Option("study", "--motion",
                               help="Breathing model: study, irregular ([motion.irregular]) or recorded "
                                    "(--motion-trace)."),
    motion_trace: Path = typer.Option(None, "--motion-trace",
                                      help="Recorded breathing trace, CSV with time_s, amplitude [, field]."),
    timing: str = typer.Option("nominal", "--timing",
                               help="Delivery-time model: nominal (the study) or uncertain "
                                    "([timing_uncertainty])."),
    ipao_timing: str = typer.Option("nominal", "--ipao-timing",
                                    help="With --timing uncertain: IPAO plans with the nominal model "
                                         "(nominal) or re-times from the true start of each layer (retime)."),
    ipao_start: str = typer.Option("4dro", "--ipao-start",
                                   help="Stored plan IPAO starts from: 4dro (the study) or, e.g., "
                                        "imported (the plan ipao import --plan read) or "
                                        "4dro-robust; files get -from-<plan> in their name."),
    uncertainty: str = typer.Option(
        "", "--uncertainty", metavar="NAMES",
        help="Deliver every plan on the dose under these setup / range errors (comma-separated: "
             "nominal, x+3mm, range-3.5%, x+3mm_range+3.5%, or the sets lung, lung-combined, "
             "lung-all; stored by ipao generate --uncertainty) while IPAO plans on its model "
             "(the nominal dose). One run per scenario on the same breathing scenarios, files "
             "<tag>-<scenario>; then uncertainty_<tag>.csv and .png over them."),
) -> None:
    """Replay the nominal and N sampled breathing scenarios for every plan, and run IPAO.

    Every method sees the same scenarios (the phantom's evaluation seed). Finished scenario
    chunks are checkpointed: run the same command again after an interruption and it resumes.
    """
    from ipao.core.atomic import check_output_path
    from ipao.core.store import read_spot_data
    from ipao.evaluate.executors import make_executor
    from ipao.evaluate.runner import (
        evaluate_file,
        model_suffix,
        named_ipao_method,
        scenarios_per_second,
    )

    # a method named twice is evaluated once (its rows would otherwise count twice in report)
    names = tuple(dict.fromkeys(m.strip().lower() for m in methods.split(",") if m.strip()))
    if ablation is not None and methods == "4dro,ipo,ipro,ipao":
        names = ("ipao",)
    names, ablation = named_ipao_method(names, ablation)
    if scenarios is not None and not 1 <= scenarios <= MAX_SCENARIOS:
        raise IpaoError(f"--scenarios must be >= 1 and <= {MAX_SCENARIOS}, got {scenarios}")
    if scheduler is not None:
        scheduler = check_scheduler(scheduler)
    if workers < 1:
        raise IpaoError(f"--workers must be >= 1, got {workers}")
    if solver not in ("newton", "lbfgs", "clarabel"):
        raise IpaoError(f"unknown solver '{solver}' (known: newton, lbfgs, clarabel)")
    if budget not in ("study", "converge"):
        raise IpaoError(f"unknown budget '{budget}' (known: study, converge)")
    if dask_local is not None and dask_local < 1:
        raise IpaoError(f"--dask-local must be >= 1, got {dask_local}")
    if out is None:
        meta = read_spot_data(spot_file, matrices=False)
        out = Path("results") / meta.name
    if out.exists() and not out.is_dir():
        raise IpaoError(f"{out}: --out must be a directory")
    motion, timing, ipao_timing = motion.strip().lower(), timing.strip().lower(), ipao_timing.strip().lower()
    start = "" if ablation is not None or ipao_start == "4dro" else f"-from-{ipao_start}"
    tag = (ablation or predictor) + start + model_suffix(motion, timing, ipao_timing)
    errors = _error_names(uncertainty)
    tags = [tag if e == "nominal" else f"{tag}-{e}" for e in errors] if errors else [tag]
    for t in tags:
        for name in (f"scenarios_{t}.csv", f"dvh_{t}.h5", f"layers_{t}.csv",
                     f"timings_{t}.csv", f"cycles{model_suffix(motion)}.csv"):
            check_output_path(out / name, inputs=[spot_file, config, motion_trace])
    if errors:
        for name in (f"uncertainty_{tag}.csv", f"uncertainty_{tag}.png"):
            check_output_path(out / name, inputs=[spot_file, config])
    if scheduler is None and dask_local is None:
        workers = _workers_for_memory(spot_file, workers, errors, ablation, ablations)
    try:
        executor = make_executor(workers, scheduler, dask_local)
    except (OSError, TimeoutError) as exc:
        raise IpaoError(f"cannot start the executor ({str(exc).splitlines()[0][:100] if str(exc) else type(exc).__name__})") from None
    summaries = []
    try:
        for e in errors or [""]:
            summary = evaluate_file(spot_file, out, names, scenarios, predictor, config, executor,
                                    force=force, progress=not quiet, ipao_solver=solver,
                                    ipao_budget=budget, ablation=ablation, ablations_file=ablations,
                                    motion=motion, timing=timing, ipao_clock=ipao_timing,
                                    motion_trace=motion_trace, ipao_start=ipao_start,
                                    uncertainty="" if e == "nominal" else e)
            summaries.append(summary)
            rate = scenarios_per_second(summary)
            label = f"[{e}] " if errors else ""
            typer.echo(f"{label}{summary['scenarios']} scenarios ({summary['evaluated_now']} "
                       f"evaluated now, {summary['seconds']:.1f} s, {rate:.2f} scenarios/s with "
                       f"{executor.name} x{executor.workers})")
            for f in summary["files"]:
                typer.echo(f"  wrote {f}")
    finally:
        executor.close()
    if errors:
        _uncertainty_report(out, spot_file, config, tag, errors)


def _workers_for_memory(spot_file: Path, workers: int, errors: list[str], ablation, ablations) -> int:
    """``--workers`` lowered to what the memory holds (ipao.evaluate.worker_memory), said in one
    line."""
    from ipao.core.config import load_ablations
    from ipao.evaluate.runner import model_error_names
    from ipao.evaluate.worker_memory import fitted_workers

    model_errors: tuple[str, ...] = ()
    if ablation is not None:
        try:
            model_errors = model_error_names(load_ablations(ablations).get(ablation))
        except IpaoError:
            pass  # evaluate_file names the problem
    n, warning = fitted_workers(spot_file, workers, errors, model_errors)
    if warning:
        typer.echo(warning, err=True)
    return n


def _error_names(spec: str) -> list[str]:
    """``--uncertainty``'s scenarios, canonical names, ``nominal`` kept where given."""
    from ipao.dose.uncertainty import scenario_list

    if not spec.strip():
        return []
    items = [s.strip() for s in spec.split(",") if s.strip()]
    out = []
    for item in items:
        names = ["nominal"] if item == "nominal" else [s.name for s in scenario_list(item)]
        out.extend(n for n in names if n not in out)
    return out


def _uncertainty_report(out: Path, spot_file: Path, config, tag: str, errors: list[str]) -> None:
    """uncertainty_<tag>.csv and .png over the runs just made (with the nominal run of the same
    tag when it is in ``out``)."""
    from ipao.core.atomic import write_frame_atomic
    from ipao.core.config import load_experiment_config
    from ipao.core.store import read_spot_data
    from ipao.report.uncertainty import Family, uncertainty_figure, uncertainty_table

    meta = read_spot_data(spot_file, matrices=False)
    cfg = load_experiment_config(config)
    scen = list(errors)
    if "nominal" not in scen and (out / f"scenarios_{tag}.csv").exists():
        scen.insert(0, "nominal")
    labels = {m: m for m in ("4dro", "ipo", "ipro", "4dro-robust", "imported")}
    labels["ipao"] = "ipao" if tag == "study" else f"ipao-{tag}"
    table = uncertainty_table(out, meta.name, scen, cfg.prescription_gy, (Family(tag, labels),),
                              require_all=True)
    write_frame_atomic(out / f"uncertainty_{tag}.csv", table.round(4))
    uncertainty_figure(table, out / f"uncertainty_{tag}.png")
    typer.echo(f"  wrote {out / f'uncertainty_{tag}.csv'}, {out / f'uncertainty_{tag}.png'}")
