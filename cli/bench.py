"""``ipao bench``: layer-solver and replay benchmarks -> results/bench.json."""

from __future__ import annotations

from pathlib import Path

import typer

from ipao.cli.common import user_errors
from ipao.core.errors import IpaoError


@user_errors
def bench(
    spot_file: Path = typer.Argument(Path("data/P114.h5"), help="Spot-data file with a 4DRO plan (default: P114, the largest)."),
    scenarios: int = typer.Option(2, "--scenarios", "-n", help="IPAO replays whose layer problems are recorded."),
    max_clarabel: int = typer.Option(40, "--max-clarabel", help="Layer problems also solved by Clarabel (slow)."),
    field_scenarios: int = typer.Option(1, "--field-scenarios", help="IPAO replays with the field horizon (every remaining layer of the field re-optimized) whose problems are recorded and solved by the dense and the active-newton solvers; 0 = skip."),
    max_field_clarabel: int = typer.Option(6, "--max-field-clarabel", help="Field-horizon problems also solved by Clarabel and OSQP (slow: minutes each on P114)."),
    out: Path = typer.Option(Path("results/bench.json"), "--out", "-o", help="JSON report."),
    config: Path = typer.Option(None, "--config", help="Experiment configuration (default: experiment.toml of --data, else the packaged one)."),
    solvers: bool = typer.Option(True, "--solvers/--no-solvers", help="The layer-solver and replay sections (need SPOT_FILE)."),
    dicom: bool = typer.Option(False, "--dicom/--no-dicom", help="Also import a synthetic clinical-size 4DCT (512 x 512 x 120, 10 phases; about 10 min) and time it stage by stage (needs the dicom extra)."),
    dicom_phantom: str = typer.Option("P101", "--dicom-phantom", help="Phantom whose anatomy fills the clinical-size 4DCT."),
) -> None:
    """Time every layer solver on the same recorded IPAO problems, and the scenario replays.

    Reports p50/p99/max per-layer solve time, gap and speed-up relative to Clarabel, replay time
    per scenario against the floor of one pass over the plan's nonzeros, peak memory; and the
    same for the field horizon (dense projected Newton against active-newton, Clarabel, OSQP).
    With --dicom, the wall time per stage and the peak memory of importing a clinical-size
    4DCT (`ipao bench --no-solvers --dicom -o results/bench_dicom.json` runs that alone).
    """
    from ipao.bench import format_bench, run_bench, write_bench
    from ipao.core.atomic import check_output_path

    if not solvers and not dicom:
        raise IpaoError("nothing to run: --no-solvers needs --dicom")
    if scenarios < 1 or max_clarabel < 1:
        raise IpaoError("--scenarios and --max-clarabel must be >= 1")
    if not 0 <= field_scenarios <= scenarios or max_field_clarabel < 0:
        raise IpaoError("--field-scenarios must be in 0..--scenarios and --max-field-clarabel >= 0")
    check_output_path(out, inputs=[spot_file, config], what="--out")
    if dicom:
        from ipao.core.config import load_phantom_config
        from ipao.dicom.bench import require_dicom_extra
        require_dicom_extra()  # before minutes of work
        load_phantom_config(dicom_phantom)
    rep = {}
    if solvers:
        rep = run_bench(spot_file, scenarios, max_clarabel, config,
                        field_scenarios=field_scenarios, max_field_clarabel=max_field_clarabel)
    if dicom:
        from ipao.bench import machine
        from ipao.dicom.bench import run_dicom_bench
        rep.setdefault("machine", machine())
        rep["dicom_import"] = run_dicom_bench(dicom_phantom, progress=typer.echo)
    write_bench(rep, out)
    if solvers:
        typer.echo(format_bench(rep))
    if dicom:
        from ipao.dicom.bench import format_dicom_bench
        typer.echo(format_dicom_bench(rep["dicom_import"]))
    typer.echo(f"\nwrote {out}")
