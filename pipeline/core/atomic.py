"""Atomic writing of tables (CSV) and figures: temporary file in the same directory + rename.

Every file ipao writes goes through :func:`atomic_path`, which first passes the target through
:func:`check_output_path`, the one output-path guard of the project: the target must not be a
directory or one of the command's inputs, its name must fit the file system, a read-only file
is not replaced and a read-only directory not written into (read-only by its mode bits too, which
root's writes would otherwise ignore), and a symbolic link is followed so that the real file gets the new content
(the link stays a link). The temporary name is short and recognisable (``.<name>.XXXXXXXX.tmp``,
the name cut so the whole stays within 255 bytes), and the writer holds an advisory lock on it
while it writes, so that a leftover of a killed writer (no lock any more) can be told from the
file of a writer still at work, and removed by the next write of the same target.
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import logging
import os
import re
import shutil
import stat
import struct
import tempfile
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from .errors import IpaoError

log = logging.getLogger("ipao")

NAME_MAX = 255  # bytes in one path component on the usual Linux/macOS file systems
_TMP_SUFFIX = ".tmp"
_TMP_RANDOM = 8  # length of mkstemp's random part
# dot + stem + dot + random + suffix must fit NAME_MAX
_TMP_STEM_MAX = NAME_MAX - 2 - _TMP_RANDOM - len(_TMP_SUFFIX)


def _default_mode() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return 0o666 & ~mask


def _try_lock(fd: int) -> bool | None:
    """Take a non-blocking exclusive open-file-description lock on ``fd`` (opened read-write).

    Returns True if taken, False if another open file holds it, None where the platform has
    no such locks. OFD locks (not ``flock``): HDF5 flocks the files it writes itself, and
    unlike classic POSIX locks they survive the closing of other descriptors of the file.
    """
    cmd = getattr(fcntl, "F_OFD_SETLK", None)
    if cmd is None:
        return None
    # struct flock: l_type, l_whence, l_start, l_len (0 = to the end), l_pid (0 for OFD locks)
    arg = struct.pack("hhqqi4x", fcntl.F_WRLCK, os.SEEK_SET, 0, 0, 0)
    try:
        fcntl.fcntl(fd, cmd, arg)
    except OSError as exc:
        if exc.errno in (errno.EAGAIN, errno.EACCES):
            return False
        return None
    return True


def _tmp_stem(name: str) -> str:
    """The part of a target's name that its temporary files carry (cut to fit NAME_MAX)."""
    return os.fsdecode(os.fsencode(name)[:_TMP_STEM_MAX])


def _same_file(a: Path, b: Path) -> bool:
    try:
        return os.path.samefile(a, b)
    except OSError:
        return os.path.realpath(a) == os.path.realpath(b)


def check_output_path(path: str | Path, inputs: Iterable[str | Path | None] = (),
                      what: str = "output file") -> Path:
    """Validate an output file before any work starts; return the path to really write.

    Parameters
    ----------
    path : path-like
        The file a command is asked to write.
    inputs : iterable of path-like or None
        Files the same command reads; writing over one of them is refused (``None`` skipped).
    what : str
        How the message names the file (e.g. ``"--csv"``).

    Returns
    -------
    pathlib.Path
        The file to replace: ``path`` itself, or the final target of a symbolic link.

    Raises
    ------
    IpaoError
        The target is a directory, one of ``inputs``, read-only, or its name is too long.
    """
    path = Path(path)
    if str(path) in ("", ".") or path.name in ("", ".", ".."):
        raise IpaoError(f"{path}: {what} must name a file, not a directory")
    if len(os.fsencode(path.name)) > NAME_MAX:
        raise IpaoError(f"{path.name[:40]}...: {what} name is longer than {NAME_MAX} bytes")
    try:
        target = Path(os.path.realpath(path)) if path.is_symlink() else path
        if target.is_dir():
            raise IpaoError(f"{path}: {what} is a directory, expected a file name")
    except OSError as exc:
        raise IpaoError(f"{path}: unusable {what} ({exc.strerror})") from None
    if len(os.fsencode(target.name)) > NAME_MAX:
        raise IpaoError(f"{path}: {what} links to a name longer than {NAME_MAX} bytes")
    for inp in inputs:
        if inp is None:
            continue
        inp = Path(inp)
        if inp.exists() and target.exists() and _same_file(inp, target) \
                or os.path.realpath(inp) == os.path.realpath(target):
            raise IpaoError(f"{path}: {what} is also an input of this command ({inp}); "
                            "choose another output name")
    parent = target.parent if str(target.parent) else Path(".")
    while not parent.exists() and parent != parent.parent:
        parent = parent.parent  # the nearest ancestor that exists will hold the new directories
    if not parent.is_dir():
        raise IpaoError(f"{target.parent}: cannot create output directory ({parent} is a file)")
    # a directory whose mode has no write bit says "keep" even to root, who passes os.access
    if not os.access(parent, os.W_OK | os.X_OK) or not parent.stat().st_mode & 0o222:
        raise IpaoError(f"{parent}: output directory is read-only; not writing into it")
    if target.exists():
        if not target.is_file():
            raise IpaoError(f"{path}: {what} exists and is not a regular file")
        # no write bit for anyone also counts: root passes os.access, but the mode says "keep"
        if not os.access(target, os.W_OK) or not target.stat().st_mode & 0o222:
            raise IpaoError(f"{path}: {what} is read-only; not replacing it")
    return target


def _leftover_pattern(target: Path) -> re.Pattern:
    return re.compile(rf"^\.{re.escape(_tmp_stem(target.name))}\.[A-Za-z0-9_]{{{_TMP_RANDOM}}}"
                      rf"{re.escape(_TMP_SUFFIX)}$")


def clean_leftovers(target: str | Path) -> list[Path]:
    """Remove temporary files of earlier, killed writes of ``target``; return what was removed.

    A temporary file whose advisory lock can be taken has no live writer (the kernel drops the
    lock of a killed process), so it is a leftover; one still locked belongs to a running
    writer and is left alone.
    """
    target = Path(target)
    directory = target.parent if str(target.parent) else Path(".")
    try:
        names = os.listdir(directory)
    except OSError:
        return []
    pattern = _leftover_pattern(target)
    removed = []
    for name in names:
        if not pattern.match(name):
            continue
        p = directory / name
        try:
            fd = os.open(p, os.O_RDWR | os.O_NOFOLLOW)
        except OSError:
            continue
        try:
            if not stat.S_ISREG(os.fstat(fd).st_mode):
                continue
            locked = _try_lock(fd)
            if locked is False:
                continue  # a writer is at work on it
            if locked is None:  # cannot tell a live writer from a dead one: only report
                log.warning("%s may be left over from an interrupted write of %s; remove it "
                            "if no other ipao is running", p, target)
                continue
            with contextlib.suppress(OSError):
                p.unlink()
                removed.append(p)
        finally:
            os.close(fd)
    for p in removed:
        log.warning("removed %s, left over from an interrupted write of %s", p, target)
    return removed


@contextlib.contextmanager
def atomic_path(path: str | Path, copy_existing: bool = False,
                inputs: Iterable[str | Path | None] = ()):
    """Yield a temporary path beside ``path``; on success rename it over ``path``.

    The target is checked by :func:`check_output_path` (a symbolic link is followed: the file
    it points to is replaced, the link stays). The directory is created if needed. On any
    exception the temporary file is removed and ``path`` is left as it was. With
    ``copy_existing`` the temporary file starts as a copy of ``path`` (for in-place updates of
    a large file). A replaced file keeps its permission bits; a new one gets the umask's.
    """
    target = check_output_path(path, inputs)
    directory = target.parent if str(target.parent) else Path(".")
    try:
        directory.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise IpaoError(f"{directory}: cannot create output directory ({exc.strerror})") from None
    if not os.access(directory, os.W_OK):
        raise IpaoError(f"{directory}: output directory is not writable")
    clean_leftovers(target)
    mode = stat.S_IMODE(target.stat().st_mode) if target.exists() else _default_mode()
    try:
        fd, tmp_name = tempfile.mkstemp(prefix=f".{_tmp_stem(target.name)}.", suffix=_TMP_SUFFIX,
                                        dir=directory)
    except OSError as exc:
        raise IpaoError(f"{directory}: cannot create a temporary file ({exc.strerror})") from None
    tmp = Path(tmp_name)
    try:
        # held until the rename: tells a live writer's file from a killed writer's leftover
        _try_lock(fd)
        if copy_existing:
            shutil.copyfile(target, tmp)
        yield tmp
        with open(tmp, "rb+") as fh:
            os.fsync(fh.fileno())
        os.chmod(tmp, mode)
        os.replace(tmp, target)
    except BaseException:
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise
    finally:
        os.close(fd)


@contextlib.contextmanager
def atomic_output(path: str | Path, mode: str = "w", inputs: Iterable[str | Path | None] = ()):
    """Open a temporary file beside ``path`` for writing; rename it over ``path`` on success."""
    with atomic_path(path, inputs=inputs) as tmp, open(tmp, mode) as fh:
        yield fh


def write_csv_atomic(path: str | Path, columns: dict[str, np.ndarray],
                     header_comment: str | None = None) -> None:
    """Write equal-length columns as CSV (``#`` comment line first if given), atomically."""
    import pandas as pd

    frame = pd.DataFrame(columns)
    with atomic_output(path) as fh:
        if header_comment:
            fh.write(f"# {header_comment}\n")
        frame.to_csv(fh, index=False, float_format="%.10g")


def write_frame_atomic(path: str | Path, frame, header_comment: str | None = None) -> None:
    """Write a pandas DataFrame as CSV atomically."""
    with atomic_output(path) as fh:
        if header_comment:
            fh.write(f"# {header_comment}\n")
        frame.to_csv(fh, index=False, float_format="%.10g")


def save_figure_atomic(fig, path: str | Path, dpi: int = 150) -> None:
    """Save a matplotlib figure as PNG atomically."""
    with atomic_output(path, "wb") as fh:
        fig.savefig(fh, format="png", dpi=dpi, bbox_inches="tight")
