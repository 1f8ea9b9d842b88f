"""The ``ipao`` command: one sub-command per pipeline stage.

    ipao scenarios   sample breathing scenarios to CSV (inspect the motion model)
    ipao beam-model  depth-dose and spot-size summary of the beam model in water
    ipao generate    4D phantoms and per-phase dose-influence matrices -> data/<phantom>.h5
    ipao optimize    4DRO, IPO, IPRO plans -> <file stem>.plans/<method>.h5 beside the file
    ipao evaluate    replay breathing scenarios (and run IPAO) -> results/<phantom>/
    ipao report      tables and figures -> results/
    ipao export-dicom  a phantom as a DICOM 4DCT + RT Structure Set
    ipao export-plan   a spot file's plans and doses as DICOM RT Ion Plan + RT Dose
    ipao import      a DICOM 4DCT + RT Structure Set -> <name>.h5 (as generate)
    ipao validate-dose  the dose engine against Monte Carlo (MCsquare) -> results/mc/
"""

from __future__ import annotations

import os
from pathlib import Path

import typer

from ipao.cli import (
    beam_model,
    bench,
    evaluate,
    export_dicom,
    export_plan,
    generate,
    import_dicom,
    optimize,
    report,
    scenarios,
    validate_dose,
)

app = typer.Typer(
    name="ipao",
    help="Interplay-adaptive optimization of proton pencil-beam scanning for moving lung tumours.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    context_settings={"help_option_names": ["-h", "--help"]},
    rich_markup_mode=None,
)



def _version(value: bool) -> None:
    if value:
        from ipao.core.provenance import version_line
        typer.echo(version_line())
        raise typer.Exit()


@app.callback()
def _root(
    version: bool = typer.Option(False, "--version", is_eager=True, callback=_version,
                                 help="Print the version and the source hash results record."),
    data: Path = typer.Option(
        None, "--data", envvar="IPAO_DATA",
        help="Your data directory: configuration files found there (experiment.toml, "
             "beam_model.toml, phantoms/*.toml) replace the packaged defaults, and generated spot "
             "data goes there. Default: the packaged configuration, and ./data for output."),
) -> None:
    """Interplay-adaptive optimization of proton PBS for moving lung tumours.

    The study runs as: generate -> optimize -> evaluate -> report (or `make reproduce`).
    """
    if data is not None:
        os.environ["IPAO_DATA"] = str(data)


# (command name, function): each stage lives in its own module of ipao.cli, imported above by
# name so that tools which follow imports see the command line's structure.
COMMANDS = [
    ("scenarios", scenarios.scenarios),
    ("beam-model", beam_model.beam_model),
    ("generate", generate.generate),
    ("optimize", optimize.optimize),
    ("evaluate", evaluate.evaluate),
    ("report", report.report),
    ("bench", bench.bench),
    ("export-dicom", export_dicom.export_dicom),
    ("export-plan", export_plan.export_plan),
    ("import", import_dicom.import_dicom),
    ("validate-dose", validate_dose.validate_dose),
]

for _name, _func in COMMANDS:
    app.command(_name)(_func)


def main() -> None:  # pragma: no cover
    app()


if __name__ == "__main__":  # pragma: no cover
    main()
