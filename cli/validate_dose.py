"""``ipao validate-dose``: ipao's dose engine against Monte Carlo (MCsquare) on a spot file."""

from __future__ import annotations

import math
from pathlib import Path

import typer

from ipao.cli.common import user_errors
from ipao.core.errors import IpaoError


def _count(value: str, what: str) -> int:
    try:
        v = float(value)
    except ValueError:
        raise IpaoError(f"{what}: not a number: {value!r}") from None
    if not math.isfinite(v) or v < 1 or v != int(v) or v > 1e12:
        raise IpaoError(f"{what} must be a whole number of primaries, 1 to 1e12, got {value}")
    return int(v)


@user_errors
def validate_dose(
    spot_file: Path = typer.Argument(..., help="Spot-data file (from `ipao generate` or `ipao import`) with its density."),
    engine: str = typer.Option("mcsquare", "--engine", help="Reference engine: mcsquare (the Monte Carlo of `make mc-env`)."),
    spots_per_field: int = typer.Option(16, "--spots-per-field", help="Spots sampled per field by where their central axis stops (in the proportions 5 CTV : 4 lung beyond : 3 lung before : 3 lung beside : 1 tissue after a long lung path); 0 = no spots."),
    spot_fields: str = typer.Option("", "--spot-fields", help="Gantry angles (degrees, comma-separated) of the fields the spots come from (default: the fields along a grid axis)."),
    primaries: str = typer.Option("2e5", "--primaries", help="MC primaries (protons) per spot, in the phantom and in water each."),
    plan: str = typer.Option("4dro", "--plan", help="Stored plan computed per field and in sum."),
    no_plan: bool = typer.Option(False, "--no-plan", help="Spots only."),
    plan_primaries: str = typer.Option("1.2e7", "--plan-primaries", help="MC primaries (protons) per plan field."),
    plan_in_water: bool = typer.Option(False, "--plan-in-water/--no-plan-in-water", help="Also compute the plan in the water box (one more MC run per field, as long as the phantom's: 5-8 min at 1.2e7 primaries on 2 cores)."),
    threads: int = typer.Option(2, "--threads", help="MCsquare threads."),
    seed: int = typer.Option(1, "--seed", help="Seed of the spot sample and of every MCsquare run (RNG_Seed derived per run)."),
    out: Path = typer.Option(Path("results/mc"), "--out", "-o", help="Directory of the tables, figure and MC statistics."),
    cache: Path = typer.Option(Path("data/mc-cache"), "--cache", help="Directory of the MC dose cache (keyed by a hash of the MC inputs)."),
    no_cache: bool = typer.Option(False, "--no-cache", help="Run every MC simulation, keep none."),
    mcsquare: Path = typer.Option(None, "--mcsquare", envvar="IPAO_MCSQUARE", help="MCsquare directory (default: ./.mcsquare, made by `make mc-env`)."),
    ipao_engine: str = typer.Option(None, "--ipao-engine", help="Variant of ipao's analytical engine, passed as engine= to ipao.dose.field_dose_influence (default: its default)."),
    beam_model: Path = typer.Option(None, "--beam-model", help="Beam-model TOML (default: the one the spot file records, else the packaged one)."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bar."),
) -> None:
    """Measure ipao's pencil beam against MCsquare: sampled spots in the phantom and in water,
    and a stored plan per field and in sum, at the reference phase.

    Writes <out>/<name>_spots.csv, _plan.csv, _plan_depth.csv, _mc.json (MC statistics),
    _summary.md and _mc.png (docs/method.md §4.3, docs/results-format.md). MC doses are cached,
    so re-running after a change of ipao's engine runs no Monte Carlo.
    """
    from ipao.validate_dose import ValidateSettings
    from ipao.validate_dose import validate_dose as run

    try:
        fields = tuple(float(v) for v in spot_fields.split(",") if v.strip())
    except ValueError:
        raise IpaoError(f"--spot-fields: not a list of angles: {spot_fields!r}") from None
    if spots_per_field < 0:
        raise IpaoError(f"--spots-per-field must be >= 0, got {spots_per_field}")
    if threads < 1:
        raise IpaoError(f"--threads must be >= 1, got {threads}")
    settings = ValidateSettings(
        engine=engine, spots_per_field=spots_per_field, spot_fields=fields or None,
        primaries=_count(primaries, "--primaries"), plan=None if no_plan else plan,
        plan_primaries=_count(plan_primaries, "--plan-primaries"), plan_in_water=plan_in_water,
        threads=threads, seed=seed, out_dir=out, cache_dir=None if no_cache else cache,
        mcsquare_dir=mcsquare, ipao_engine=ipao_engine, beam_model=beam_model,
        progress=not quiet)
    report = run(spot_file, settings)
    for line in report.lines:
        typer.echo(line)
    for p in report.outputs:
        typer.echo(f"wrote {p}")
