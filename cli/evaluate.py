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
                                        "imported (the plan ipao import --plan read); files get "
                                        "-from-<plan> in their name."),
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
    for name in (f"scenarios_{tag}.csv", f"dvh_{tag}.h5", f"layers_{tag}.csv",
                 f"timings_{tag}.csv", f"cycles{model_suffix(motion)}.csv"):
        check_output_path(out / name, inputs=[spot_file, config, motion_trace])
    try:
        executor = make_executor(workers, scheduler, dask_local)
    except (OSError, TimeoutError) as exc:
        raise IpaoError(f"cannot start the executor ({str(exc).splitlines()[0][:100] if str(exc) else type(exc).__name__})") from None
    try:
        summary = evaluate_file(spot_file, out, names, scenarios, predictor, config, executor,
                                force=force, progress=not quiet, ipao_solver=solver, ipao_budget=budget,
                                ablation=ablation, ablations_file=ablations, motion=motion,
                                timing=timing, ipao_clock=ipao_timing, motion_trace=motion_trace,
                                ipao_start=ipao_start)
    finally:
        executor.close()
    rate = scenarios_per_second(summary)
    typer.echo(f"{summary['scenarios']} scenarios ({summary['evaluated_now']} evaluated now, "
               f"{summary['seconds']:.1f} s, {rate:.2f} scenarios/s with {executor.name}"
               f" x{executor.workers})")
    for f in summary["files"]:
        typer.echo(f"  wrote {f}")
