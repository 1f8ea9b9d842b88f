"""``ipao export-plan``: a spot file's plans and doses as DICOM RT Ion Plan + RT Dose."""

from __future__ import annotations

from pathlib import Path

import typer

from ipao.cli.common import user_errors


@user_errors
def export_plan(
    spot_file: Path = typer.Argument(..., help="Spot file of ipao generate or ipao import, "
                                               "with plans (ipao optimize)."),
    out: Path = typer.Option(..., "--out", "-o",
                             help="New (or empty) directory for RP_<method>.dcm and RD_<method>.dcm."),
    methods: str = typer.Option(
        None, "--methods", "-m",
        help="Comma-separated plans (default: every stored plan and ipao)."),
    scenario: int = typer.Option(
        -1, "--scenario",
        help="Breathing scenario of the doses and of IPAO's delivered weights: -1 the nominal "
             "(default), i >= 0 evaluate's scenario i."),
    dicom: Path = typer.Option(
        None, "--dicom",
        help="The 4DCT folder (ipao export-dicom's or the imported one): its structure set "
             "is checked and its patient name and ID are used."),
    ipao_start: str = typer.Option("4dro", "--ipao-start",
                                   help="Stored plan IPAO starts from (e.g. imported)."),
    config: Path = typer.Option(None, "--config",
                                help="Experiment TOML (minimum spot weight, timing; default: "
                                     "experiment.toml of --data, else the packaged one)."),
) -> None:
    """Write each stored plan (and IPAO as delivered in a scenario) as a DICOM RT Ion Plan and
    its dose as an RT Dose, in the 4DCT's Frame of Reference and referencing its structure
    set (docs/data-format.md, "DICOM plans and doses")."""
    from ipao.dicom.plan_export import export_plans

    ms = None if methods is None else tuple(m.strip() for m in methods.split(",") if m.strip())
    report = export_plans(spot_file, out, ms, scenario, config, dicom, ipao_start=ipao_start)
    typer.echo(report.format_report())
