"""``ipao generate``: 4D phantoms and their per-phase dose-influence matrices."""

from __future__ import annotations

from pathlib import Path

import typer

from ipao.cli.common import user_errors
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
        "pencil-v1", "--engine",
        help="Dose engine: pencil-v1 (default, the published results), pencil-v2 (geometric "
             "Fermi-Eyges spread by material, voxel-mean dose) or pencil-v2-sub (v2 with 3x3 "
             "sub-beams, for measurement); docs/method.md §4.2; a non-default engine writes "
             "<phantom>-<engine>.h5."),
    extend: Path = typer.Option(
        None, "--extend",
        help="Add the --extra-amplitudes phases to this existing spot-data file of the phantom "
             "instead of generating a new one (its plans stay valid)."),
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
    from ipao.dose.engine import engine_options
    engine_options(engine)  # one-line error for an unknown engine
    from ipao.dose.generate import check_extra_amplitudes
    try:
        extras = [float(v) for v in extra_amplitudes.split(",") if v.strip()]
    except ValueError:
        raise IpaoError(f"--extra-amplitudes {extra_amplitudes!r} is not a comma-separated list of "
                        "numbers") from None
    extras = check_extra_amplitudes(extras)
    if extend is not None:
        from ipao.dose.generate import extend_spot_file
        if not extras:
            raise IpaoError("--extend needs --extra-amplitudes")
        if lung_texture is not None:
            raise IpaoError("--extend adds phases to an existing file; --lung-texture cannot change it")
        if engine != "pencil-v1":
            raise IpaoError("--extend uses the file's own dose engine; --engine cannot change it")
        bm = None
        if beam_model is not None:
            from ipao.dose import BeamModel
            bm = BeamModel.from_toml(beam_model)
        path = extend_spot_file(extend, extras, beam_model=bm, progress=not quiet)
        typer.echo(f"  added extra phases at amplitudes {', '.join(f'{a:g}' for a in extras)} to {path}")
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
    if failed:
        raise IpaoError(f"phantom(s) {', '.join(failed)} outside the matching tolerances (see above)")
