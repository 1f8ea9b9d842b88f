"""Shared pieces of the command-line interface: one-line errors, exit code 2."""

from __future__ import annotations

import functools
import logging
import os
import sys
import warnings
from collections.abc import Callable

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
