"""``ipao generate``: 4D phantoms and their per-phase dose-influence matrices."""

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
from ipao.core.config import load_phantom_config
from ipao.core.errors import IpaoError


@user_errors
def generate(
    phantom: str = typer.Option("all", "--phantom", "-p",
                                help="P101, P111, P114, tiny, all (= the three study phantoms), or a phantom TOML."),
    out: Path = typer.Option(None, "--out", "-o",
                             help="Directory for <phantom>.h5 (default: --data, else ./data)."),
    figures: Path = typer.Option(Path("results"), "--figures",
                                 help="Directory for <phantom>/phantom.png (slices, ROIs, beams, motion)."),
    beam_model: Path = typer.Option(None, "--beam-model", help="Beam-model TOML (default: beam_model.toml of --data, else the packaged one)."),
    quiet: bool = typer.Option(False, "--quiet", "-q", help="No progress bar."),
    motion_scale: float = typer.Option(
        1.0, "--motion-scale",
        help="Scale the phantom's calibrated breathing motion by FACTOR (ablation on interplay "
             "strength); writes <phantom>-m<FACTOR>.h5 and records the factor in provenance."),
    extra_amplitudes: str = typer.Option(
        "", "--extra-amplitudes",
        help="Comma-separated amplitudes beyond end-inhale (> 0.9, e.g. 1.15,1.3): extra phases "
             "deformed to them, stored as extra dose matrices for --motion irregular/recorded."),
    lung_texture: float = typer.Option(
        None, "--lung-texture", metavar="SD",
        help="Give the lung parenchyma a random density texture of relative standard deviation "
             "SD (0-1; integral scale anatomy.lung_texture_length_cm, default 0.6 cm), a data "
             "ablation on Bragg-peak spread in lung; writes <phantom>-t<SD>.h5."),
    engine: str = typer.Option(
        None, "--engine",
        help="Dose engine: pencil-v2 (default, the published results: geometric Fermi-Eyges "
             "spread by material, voxel-mean dose), pencil-v1 (the engine of results/engine-v1/: "
             "water's spread at each point's WEPL, point dose); for measurement against MC: "
             "pencil-v2-sub (3x3 sub-beams), pencil-v2-halo (a nuclear halo), pencil-v2-fine "
             "and pencil-v2-fine-halo (narrow sub-pencils), pencil-v2-mcidd (MCsquare's depth dose "
             "in water); mcsquare (Monte Carlo beamlets of the spots of a "
             "plan of --spots-from); docs/method.md §4.2; a non-default engine writes "
             "<phantom>-<engine>.h5."),
    spots_from: Path = typer.Option(
        None, "--spots-from",
        help="--engine mcsquare: the analytical spot file whose stored plan (--plan) gives the "
             "spots MC computes; writes <its stem>-mcsquare.h5 with its voxel rows."),
    plan: str = typer.Option("4dro", "--plan", help="--engine mcsquare: the plan of --spots-from "
                             "whose spot set is computed."),
    primaries: float = MC_PRIMARIES,
    batch_spots: int = MC_BATCH_SPOTS,
    threads: int = MC_THREADS,
    scheduler: str = MC_SCHEDULER,
    seed: int = MC_SEED,
    mc_cache: Path = MC_CACHE,
    mcsquare: Path = MC_DIR,
    extend: Path = typer.Option(
        None, "--extend",
        help="Add the --extra-amplitudes phases, or the --uncertainty scenarios, to this "
             "existing spot-data file of the phantom instead of generating a new one (its plans "
             "stay valid)."),
    uncertainty: str = typer.Option(
        "", "--uncertainty", metavar="NAMES",
        help="Also compute the dose of the same spots under setup and range errors, one sidecar "
             "file each in <stem>.uncertainty/: comma-separated scenario names (x+3mm, y-3mm, "
             "z+2mm: the patient shifted along patient x/y/z relative to the beams; range+3.5%: "
             "stopping power 3.5 % higher; joined by _ for a combined one, x+3mm_range-3.5%) or "
             "sets: lung (+-3 mm per axis, +-3.5 % range: 8), lung-combined (12), lung-all (20). "
             "Scenarios already stored are kept. P101: about 2 min and 1.9 GB per scenario."),
    force: bool = typer.Option(False, "--force", help="--uncertainty: recompute scenarios "
                                                      "already stored."),
) -> None:
    """Build matched 4D thorax phantoms, their plans and 10 dose-influence matrices each.

    Prints the three matching numbers against the spec's patient table (CTV volume, mean ITV
    motion, spot count) and writes data/<phantom>.h5 (layout: docs/data-format.md).
    """
    import math

    from ipao.core.atomic import check_output_path
    from ipao.core.config import output_data_dir, phantom_config_path
    from ipao.dose.generate import generate_phantom

    if not (math.isfinite(motion_scale) and 0.0 <= motion_scale <= 3.0):
        raise IpaoError(f"--motion-scale must be a number in [0, 3], got {motion_scale}")
    if lung_texture is not None and not (math.isfinite(lung_texture) and 0.0 <= lung_texture <= 1.0):
        raise IpaoError(f"--lung-texture must be a number in [0, 1], got {lung_texture}")
    if engine == "mcsquare" and uncertainty.strip():
        raise IpaoError("--uncertainty is for the analytical engines (Monte Carlo error scenarios "
                        "are not offered)")
    if engine == "mcsquare":
        _generate_mc(phantom, out, spots_from, plan, primaries, batch_spots, threads, scheduler,
                     seed, mc_cache, mcsquare, beam_model, quiet, motion_scale, lung_texture,
                     extra_amplitudes, extend)
        return
    if spots_from is not None:
        raise IpaoError("--spots-from is for --engine mcsquare")
    from ipao.dose.engine import engine_options
    engine_options(engine)  # one-line error for an unknown engine
    from ipao.dose.generate import check_extra_amplitudes
    try:
        extras = [float(v) for v in extra_amplitudes.split(",") if v.strip()]
    except ValueError:
        raise IpaoError(f"--extra-amplitudes {extra_amplitudes!r} is not a comma-separated list of "
                        "numbers") from None
    extras = check_extra_amplitudes(extras)
    scenarios = []
    if uncertainty.strip():
        from ipao.dose.uncertainty import scenario_list
        scenarios = scenario_list(uncertainty)  # one-line errors for bad names, before any work
    if extend is not None:
        from ipao.dose.generate import extend_spot_file
        if not extras and not scenarios:
            raise IpaoError("--extend needs --extra-amplitudes or --uncertainty")
        if lung_texture is not None:
            raise IpaoError("--extend adds phases to an existing file; --lung-texture cannot change it")
        if engine is not None:
            raise IpaoError("--extend uses the file's own dose engine; --engine cannot change it")
        bm = None
        if beam_model is not None:
            from ipao.dose import BeamModel
            bm = BeamModel.from_toml(beam_model)
        if not extend.is_file():
            raise IpaoError(f"{extend}: no such spot-data file")
        if extras:
            path = extend_spot_file(extend, extras, beam_model=bm, progress=not quiet)
            typer.echo(f"  added extra phases at amplitudes {', '.join(f'{a:g}' for a in extras)} "
                       f"to {path}")
        if scenarios:
            _perturbed(extend, scenarios, bm, quiet, force)
        return
    out = out if out is not None else output_data_dir()
    from ipao.dose.generate import stem_suffix
    suffix = stem_suffix(motion_scale, lung_texture, engine)
    names = ["P101", "P111", "P114"] if phantom == "all" else [phantom]
    configs = [load_phantom_config(name) for name in names]  # one-line errors for bad names
    if out.exists() and not out.is_dir():
        raise IpaoError(f"{out}: --out must be a directory")
    if figures.exists() and not figures.is_dir():
        raise IpaoError(f"{figures}: --figures must be a directory")
    bm_path = beam_model
    if bm_path is None:
        from ipao.dose import default_beam_model_path
        bm_path = default_beam_model_path()
    # every output is checked before the first (minutes-long) phantom is built
    for name, cfg in zip(names, configs, strict=True):
        inputs = [phantom_config_path(name), bm_path]
        check_output_path(out / f"{cfg.name}{suffix}.h5", inputs=inputs, what="spot-data file")
        check_output_path(figures / cfg.name / f"phantom{suffix}.png", inputs=inputs, what="picture")
    if not out.is_dir():
        try:
            out.mkdir(parents=True)
        except OSError as exc:
            raise IpaoError(f"{out}: cannot create output directory ({exc.strerror})") from None
    bm = None
    if beam_model is not None:
        from ipao.dose import BeamModel
        bm = BeamModel.from_toml(beam_model)
    failed = []
    for cfg in configs:
        fig = figures / cfg.name / f"phantom{suffix}.png"
        path, report = generate_phantom(cfg, out, progress=not quiet, figure_path=fig, beam_model=bm,
                                        motion_factor=motion_scale, extra_amplitudes=extras,
                                        lung_texture_sd=lung_texture, engine=engine)
        typer.echo(report.format_report())
        typer.echo(f"  picture {fig}")
        if not all(m.ok for m in report.matches):
            failed.append(cfg.name)
        if scenarios:
            _perturbed(path, scenarios, bm, quiet, force)
    if failed:
        raise IpaoError(f"phantom(s) {', '.join(failed)} outside the matching tolerances (see above)")


def _perturbed(spot_file: Path, scenarios, bm, quiet: bool, force: bool) -> None:
    """The perturbed dose of ``scenarios`` for ``spot_file``, one line per scenario."""
    from ipao.core.store import uncertainty_dir
    from ipao.dose.perturbed import generate_perturbed

    typer.echo(f"perturbed dose: {len(scenarios)} scenarios -> {uncertainty_dir(spot_file)}")
    for r in generate_perturbed(spot_file, scenarios, beam_model=bm, progress=not quiet,
                                force=force):
        typer.echo(r.line())


def _generate_mc(phantom, out, spots_from, plan, primaries, batch_spots, threads, scheduler,
                 seed, mc_cache, mcsquare, beam_model, quiet, motion_scale, lung_texture,
                 extra_amplitudes, extend) -> None:
    """``--engine mcsquare``: MC beamlets of the spots of a plan of ``--spots-from``
    (:mod:`ipao.dose.mc_spot_data`)."""
    import math
    import os

    from ipao.core.atomic import check_output_path
    from ipao.core.config import output_data_dir
    from ipao.dose.mc_spot_data import (
        McSettings,
        check_settings,
        generate_mc_spot_data,
        mc_output_path,
    )
    from ipao.dose.mcsquare import find_mcsquare

    if spots_from is None:
        raise IpaoError("--engine mcsquare needs --spots-from FILE (an analytical spot file with "
                        "a stored plan: MC computes that plan's spots)")
    if motion_scale != 1.0 or lung_texture is not None or extra_amplitudes.strip() or extend:
        raise IpaoError("--engine mcsquare takes the phantom of --spots-from as it is; "
                        "--motion-scale, --lung-texture, --extra-amplitudes and --extend do not apply")
    if not (math.isfinite(primaries) and primaries == int(primaries)):
        raise IpaoError(f"--primaries-per-spot must be a whole number, got {primaries}")
    s = McSettings(spots_from=spots_from, plan=plan, primaries=int(primaries),
                   batch_spots=batch_spots, threads=threads or (os.cpu_count() or 1), seed=seed,
                   scheduler=scheduler, cache_dir=mc_cache, mcsquare_dir=mcsquare,
                   progress=not quiet)
    check_settings(s)
    find_mcsquare(mcsquare)  # one line when MCsquare is absent, before anything is built
    if phantom not in ("all",):
        from ipao.core.store import read_spot_data
        name = read_spot_data(spots_from, matrices=False).name
        if phantom != name:
            raise IpaoError(f"--phantom {phantom}: --spots-from {spots_from} is phantom {name}")
    out_dir = out if out is not None else output_data_dir()
    if out_dir.exists() and not out_dir.is_dir():
        raise IpaoError(f"{out_dir}: --out must be a directory")
    target = mc_output_path(spots_from, out_dir)
    check_output_path(target, inputs=[spots_from], what="spot-data file")
    out_dir.mkdir(parents=True, exist_ok=True)
    bm = None
    if beam_model is not None:
        from ipao.dose import BeamModel
        bm = BeamModel.from_toml(beam_model)
    from ipao.dicom.hu_calibration import load_calibration
    executor = None
    if scheduler:
        from ipao.evaluate.dask_executor import DaskExecutor
        executor = DaskExecutor(scheduler=scheduler)
    import signal

    def _stop(signum, frame):  # a kill ends MCsquare and cleans its scratch; units done stay
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, _stop)
    try:
        report = generate_mc_spot_data(s, target, load_calibration(), beam_model=bm,
                                       executor=executor)
    finally:
        signal.signal(signal.SIGTERM, previous)
        if executor is not None:
            executor.close()
    typer.echo("\n".join(report.lines))
