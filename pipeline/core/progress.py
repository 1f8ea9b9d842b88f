"""Progress bars: a live tqdm bar on a terminal; elsewhere (a log file, a pipe) a plain line now
and then, so that ``ipao bench > bench.log`` does not fill the log with carriage-return redraws.

Every progress bar of ipao comes from :func:`progress_bar`. When its stream is not a terminal it
writes one whole line per refresh, at most every ``$IPAO_PROGRESS_EVERY_S`` seconds (default
:data:`DEFAULT_EVERY_S`), and a last line when it closes. The lines keep tqdm's
``done/total [elapsed<remaining, rate]`` so that ``make reproduce`` (which reads its stages'
stderr through a pipe, and asks for frequent lines) can still show scenarios done and an ETA.
"""

from __future__ import annotations

import math
import os
import sys
from typing import Any

#: environment variable: seconds between two progress lines when the output is not a terminal
EVERY_S_ENV = "IPAO_PROGRESS_EVERY_S"
DEFAULT_EVERY_S = 30.0
# the bar without its bar: what a log needs
_LINE_FORMAT = "{desc}: {percentage:3.0f}% {n_fmt}/{total_fmt} [{elapsed}<{remaining}, {rate_fmt}{postfix}]"


def every_s() -> float:
    """Seconds between progress lines off a terminal (``$IPAO_PROGRESS_EVERY_S``; a value that
    is not a non-negative number gives the default)."""
    try:
        v = float(os.environ.get(EVERY_S_ENV, DEFAULT_EVERY_S))
    except ValueError:
        return DEFAULT_EVERY_S
    return v if math.isfinite(v) and v >= 0 else DEFAULT_EVERY_S


class _Lines:
    """A stream for tqdm that turns its redraws (``\\r`` + status + padding) into whole lines;
    the clearing write of a bar that does not stay (blanks only) writes nothing."""

    def __init__(self, stream):
        self._stream = stream
        self._last = ""

    def write(self, s: str) -> None:
        text = s.replace("\r", "").strip()
        if text and text != self._last:  # closing repeats the last refresh
            self._stream.write(text + "\n")
            self._last = text

    def flush(self) -> None:
        self._stream.flush()


def _is_terminal(stream) -> bool:
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError, OSError):
        return False


def progress_bar(iterable=None, *, disable: bool = False, file=None, **kwargs: Any):
    """A ``tqdm`` bar (same arguments) that is live on a terminal and, on any other stream
    (default ``sys.stderr``), a plain line every :func:`every_s` seconds and one at the end."""
    from tqdm import tqdm

    stream = sys.stderr if file is None else file
    if disable or _is_terminal(stream):
        return tqdm(iterable, disable=disable, file=file, **kwargs)
    every = every_s()
    kwargs.update(file=_Lines(stream), mininterval=every, maxinterval=max(every, 1.0),
                  ascii=True, ncols=None, dynamic_ncols=False, leave=True)
    if kwargs.get("total", None if iterable is None else _len(iterable)) is not None:
        kwargs.setdefault("bar_format", _LINE_FORMAT)
    return tqdm(iterable, **kwargs)


def _len(iterable) -> int | None:
    try:
        return len(iterable)
    except TypeError:
        return None
