"""Shared pieces of the command-line interface: one-line errors, exit code 2."""

from __future__ import annotations

import functools
import logging
import os
import sys
import warnings
from collections.abc import Callable
from pathlib import Path

import typer

from ipao.core.errors import IpaoError

EXIT_USAGE = 2


def fail(message: str) -> None:
    """Print ``error: message`` on stderr and exit with status 2."""
    typer.echo(f"error: {message}", err=True)
    raise typer.Exit(EXIT_USAGE)


class _WarningLine(logging.Handler):
    """Warnings of the ``ipao`` logger (e.g. a removed leftover) as ``warning: ...`` on stderr."""

    def emit(self, record: logging.LogRecord) -> None:
        typer.echo(f"warning: {record.getMessage()}", err=True)


def _warning_line(message, category, filename, lineno, file=None, line=None) -> None:
    """A Python warning (e.g. the report skipping an unreadable file) as one ``warning: ...``
    line, without the source path and line that ``warnings`` would add."""
    text = str(message).strip().splitlines()
    typer.echo(f"warning: {text[0] if text else category.__name__}", err=True)


def _log_to_stderr() -> None:
    log = logging.getLogger("ipao")
    if not any(isinstance(h, _WarningLine) for h in log.handlers):
        log.addHandler(_WarningLine(logging.WARNING))
        log.propagate = False


def user_errors(fn: Callable) -> Callable:
    """Turn :class:`IpaoError` (and a few OS errors) into one line and exit code 2."""

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
        _log_to_stderr()
        try:
            with warnings.catch_warnings():
                warnings.showwarning = _warning_line
                return fn(*args, **kwargs)
        except IpaoError as exc:
            fail(str(exc))
        except PermissionError as exc:
            fail(f"{exc.filename}: permission denied")
        except KeyboardInterrupt:
            typer.echo("interrupted", err=True)
            sys.exit(130)

    return wrapper


# ---- Monte Carlo options shared by `ipao generate --engine mcsquare` and `ipao import
# --engine mcsquare` (one definition: the two commands run the same MC units)
MC_PRIMARIES = typer.Option(
    5000, "--primaries-per-spot", help="--engine mcsquare: MCsquare primaries per spot.")
MC_BATCH_SPOTS = typer.Option(
    128, "--batch-spots", help="--engine mcsquare: spots per MCsquare run (one work unit per "
                               "phase, field and batch; each cached, so a killed run resumes).")
MC_THREADS = typer.Option(
    None, "--threads", help="--engine mcsquare: MCsquare threads per run (default: the local "
                            "cores).")
MC_SCHEDULER = typer.Option(
    None, "--scheduler", help="--engine mcsquare: run the units on this Dask scheduler "
                              "(tcp://host:port; a shared file system for --mc-cache).")
MC_SEED = typer.Option(1, "--seed", help="--engine mcsquare: the seed every unit's RNG_Seed "
                                         "derives from.")
MC_CACHE = typer.Option(
    Path("data/mc-cache"), "--mc-cache", help="--engine mcsquare: where finished units are kept "
                                        "(resume).")
MC_DIR = typer.Option(
    None, "--mcsquare", help="--engine mcsquare: the MCsquare directory (default "
                             "$IPAO_MCSQUARE, else ./.mcsquare; `make mc-env`).")
