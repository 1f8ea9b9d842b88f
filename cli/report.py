"""``ipao report``: tables (CSV) and figures (PNG) of the study."""

from __future__ import annotations

from pathlib import Path

import typer

from ipao.cli.common import user_errors
from ipao.core.config import load_experiment_config


@user_errors
def report(
    results: Path = typer.Argument(Path("results"), help="Results directory (one folder per phantom)."),
    config: Path = typer.Option(None, "--config", help="Experiment configuration TOML, for the prescription (default: experiment.toml of --data, else the packaged one)."),
    spot_dir: Path = typer.Option(None, "--spot-dir", help="Where the spot-data files are (default: data/)."),
    figures: bool = typer.Option(True, "--figures/--no-figures", help="Also draw the figures."),
) -> None:
    """Summarise evaluated scenarios: percentiles, IQR, bootstrap CIs, delivery time, figures.

    Writes metrics.csv (phantom x method x metric, % of prescription), summary.csv,
    delivery_time.csv, nominal_ipao_vs_ipo.csv (the method's own diagnostic: IPAO against IPO
    in the nominal scenario), ipao_layers.csv and figures/*.png into the results directory, and prints
    the summary as Markdown.
    """
    from ipao.core.atomic import check_output_path
    from ipao.report.tables import (
        build_report,
        compact_summary,
        load_results,
        markdown,
        nominal_ipao_vs_ipo,
        summary_table,
    )

    for name in ("metrics.csv", "summary.csv", "delivery_time.csv", "ipao_layers.csv"):
        check_output_path(results / name, inputs=[config])
    cfg = load_experiment_config(config)
    files = build_report(results, cfg.prescription_gy, figures=figures, spot_dir=spot_dir)
    comp = compact_summary(summary_table(load_results(results), cfg.prescription_gy))
    typer.echo("CTV dose, % of prescription (sampled scenarios):\n")
    typer.echo(markdown(comp))
    diag = nominal_ipao_vs_ipo(load_results(results), cfg.prescription_gy, results)
    if len(diag):
        typer.echo("\nIPAO versus IPO in the nominal scenario (CTV, % of prescription):\n")
        typer.echo(markdown(diag, 3))
    typer.echo("")
    for name, path in files.items():
        typer.echo(f"  {name:<16s} {path}")
