"""``ipao export-dicom``: a phantom as a DICOM 4DCT (one CT series per phase) + RT Structure Set."""

from __future__ import annotations

from pathlib import Path

import typer

from ipao.cli.common import user_errors


@user_errors
def export_dicom(
    phantom: str = typer.Option(..., "--phantom", "-p",
                                help="P101, P111, P114, tiny, or a phantom TOML."),
    out: Path = typer.Option(..., "--out", "-o",
                             help="New (or empty) directory for CT_phase_00..09/ and RS_reference.dcm."),
    calibration: Path = typer.Option(
        None, "--calibration",
        help="HU calibration TOML (default: hu_calibration.toml of --data, else the packaged one)."),
) -> None:
    """Write a phantom as DICOM: CT numbers from its density through the inverse HU
    calibration, one CT series per breathing phase, and its ROIs as an RT Structure Set on
    the reference phase (layout: docs/data-format.md, "DICOM")."""
    from ipao.core.config import config_hash, load_phantom_config
    from ipao.core.errors import IpaoError
    from ipao.dicom.export import export_phantom_dicom
    from ipao.dicom.hu_calibration import load_calibration
    from ipao.model.phantom import build_phantom

    cfg = load_phantom_config(phantom)
    cal = load_calibration(calibration)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise IpaoError(f"{out}: exists and is not an empty directory; choose a new one")
    ph = build_phantom(cfg)
    report = export_phantom_dicom(ph, out, cal, identity=config_hash(cfg))
    typer.echo(report.format_report())
