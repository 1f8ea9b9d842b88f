"""``ipao import``: a DICOM 4DCT + RT Structure Set -> spot data (as ``ipao generate`` for a phantom)."""

from __future__ import annotations

from pathlib import Path

import typer

from ipao.cli.common import (
    MC_BATCH_SPOTS,
    MC_CACHE,
    MC_DIR,
    MC_PRIMARIES,
    MC_SCHEDULER,
    MC_SEED,
    MC_THREADS,
    user_errors,
)
from ipao.core.errors import IpaoError


@user_errors
def import_dicom(
    dicom: Path = typer.Argument(..., help="Folder with the 10 phase CT series and one RT Structure Set."),
    patient: Path = typer.Option(
        ..., "--patient", "-p",
        help="Patient TOML: name, [patient] mean_period_s and sd_period_s, [plan] "
             "(data/patients/example.toml; a phantom TOML serves, its phantom-only keys left out)."),
    config: Path = typer.Option(
        None, "--config", "-c",
        help="Import TOML: [roi_names] synonyms, [phases], [grid], [registration] "
             "(default: dicom_import.toml of --data, else the packaged one)."),
    calibration: Path = typer.Option(
        None, "--calibration", help="HU calibration TOML (default: the packaged hu_calibration.toml)."),
    out: Path = typer.Option(None, "--out", "-o",
                             help="Directory for <name>.h5 (default: --data, else ./data)."),
    beam_model: Path = typer.Option(None, "--beam-model", help="Beam-model TOML (default: the packaged one)."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="Only the final report."),
    plan: str = typer.Option(
        None, "--plan",
        help="An RT Ion Plan (PBS protons) on this 4DCT, or 'auto' for the one in the folder: "
             "its spots become the file's (no spot grid of ipao's) and its MU the start plan "
             "'imported' (ipao evaluate -m imported, --ipao-start imported)."),
    uncertainty: str = typer.Option(
        "", "--uncertainty", metavar="NAMES",
        help="Also compute the dose of the same spots under setup and range errors (names or "
             "sets as for ipao generate --uncertainty: x+3mm, range-3.5%, lung), one sidecar "
             "each in <name>.uncertainty/, with the registration of this run."),
    engine: str = typer.Option(
        None, "--engine",
        help="mcsquare: also compute every spot's dose with MCsquare (beamlets) on every phase, "
             "on this 4DCT's own CT numbers and HU calibration, pulled back through this run's "
             "registration, each field's range shifter MCsquare's own -> <name>-mcsquare.h5 "
             "(with --plan: the plan's spots). docs/method.md §4.2."),
    primaries: float = MC_PRIMARIES,
    batch_spots: int = MC_BATCH_SPOTS,
    threads: int = MC_THREADS,
    scheduler: str = MC_SCHEDULER,
    seed: int = MC_SEED,
    mc_cache: Path = MC_CACHE,
    mcsquare: Path = MC_DIR,
) -> None:
    """Import a patient's 4DCT: check the DICOM, map the ROIs, register the reference phase to
    every phase, build the plan geometry and the 10 dose matrices, write <name>.h5 (layout:
    docs/data-format.md). Bad input is refused in one line and nothing is written."""
    from ipao.core.config import output_data_dir
    from ipao.dicom.spot_import import import_dicom as run

    mc = None
    if engine is not None:
        import math
        import os

        from ipao.dose.mc_spot_data import ENGINE, McSettings
        if engine != ENGINE:
            raise IpaoError(f"--engine {engine}: the import computes with ipao's analytical "
                            f"engine; --engine {ENGINE} adds the Monte Carlo spot file")
        if not (math.isfinite(primaries) and primaries == int(primaries)):
            raise IpaoError(f"--primaries-per-spot must be a whole number, got {primaries}")
        mc = McSettings(spots_from=Path("-"), plan="-", primaries=int(primaries),
                        batch_spots=batch_spots, threads=threads or (os.cpu_count() or 1),
                        seed=seed, scheduler=scheduler, cache_dir=mc_cache, mcsquare_dir=mcsquare,
                        progress=not quiet)
    elif scheduler is not None:
        raise IpaoError("--scheduler is for --engine mcsquare")
    errors = []
    if uncertainty.strip():
        from ipao.dose.uncertainty import scenario_list
        errors = scenario_list(uncertainty)  # one-line errors before any reading
    out = out if out is not None else output_data_dir()
    if out.exists() and not out.is_dir():
        raise IpaoError(f"{out}: --out must be a directory")
    bm = None
    if beam_model is not None:
        from ipao.dose import BeamModel
        bm = BeamModel.from_toml(beam_model)
    progress = None if quiet else (lambda line: typer.echo(line))
    executor = None
    if mc is not None and scheduler:
        from ipao.evaluate.dask_executor import DaskExecutor
        executor = DaskExecutor(scheduler=scheduler)
    import signal

    def _stop(signum, frame):  # a kill ends MCsquare and cleans its scratch; units done stay
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, _stop) if mc is not None else None
    try:
        # what was left out or chosen for the user is said even with --quiet
        _, report = run(dicom, patient, out, import_toml=config, calibration=calibration,
                        beam_model=bm, progress=progress,
                        warn=lambda line: typer.echo(f"note: {line}"),
                        rt_plan=plan, errors=errors, mc=mc, mc_executor=executor)
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)
        if executor is not None:
            executor.close()
    typer.echo(report.format_report(registration=quiet))  # else the log has printed it
