"""Provenance: which ipao made a result (version, a hash of its sources, the git commit).

Results record these so that a table can be traced to the code that made it, and so that the
resume and skip logic (``ipao evaluate``, ``make reproduce``) never mixes results of different
code. Works the same from a source checkout and from an installed wheel: the source hash covers
the files that are actually imported; the git commit is added only when ipao runs from a checkout.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import importlib.util
import subprocess
from functools import lru_cache
from pathlib import Path
from typing import Any

#: Folder of the ``ipao`` package (``pipeline/`` in a checkout, ``site-packages/ipao`` installed).
PACKAGE_DIR = Path(__file__).resolve().parents[1]


def _source_dirs() -> list[Path]:
    # located, not imported: core sits below the CLI
    spec = importlib.util.find_spec("ipao.cli")
    cli = [Path(p).resolve() for p in (spec.submodule_search_locations or [])] if spec else []
    return [PACKAGE_DIR, *cli]


def ipao_version() -> str:
    """The installed distribution's version (``0+unknown`` when run from an uninstalled tree)."""
    from importlib.metadata import PackageNotFoundError, version
    try:
        return version("ipao")
    except PackageNotFoundError:
        return "0+unknown"


@lru_cache(maxsize=1)
def source_fingerprint() -> str:
    """sha256 (16 hex digits) of ipao's own Python sources, by path and content.

    Covers the ``ipao`` package and ``ipao.cli`` wherever they are installed, so results made by
    other code are never reused.
    """
    h = hashlib.sha256()
    n = 0
    for folder in _source_dirs():
        for p in sorted(folder.rglob("*.py")):
            h.update(f"{folder.name}/{p.relative_to(folder).as_posix()}".encode())
            h.update(p.read_bytes())
            n += 1
    if n == 0:  # an empty hash would make every version look the same
        raise RuntimeError(f"no ipao sources found under {PACKAGE_DIR}")
    return h.hexdigest()[:16]


def checkout_root() -> Path | None:
    """The git checkout ipao runs from (editable install), or None for an installed package."""
    root = PACKAGE_DIR.parent
    return root if PACKAGE_DIR.name == "pipeline" and (root / ".git").exists() else None


@lru_cache(maxsize=1)
def git_commit() -> str:
    """Commit of the checkout (``-dirty`` with uncommitted changes); ``none`` when installed."""
    root = checkout_root()
    if root is None:
        return "none"
    try:
        rev = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True,
                             text=True, timeout=10)
        if rev.returncode != 0:
            return "unknown"
        dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=10)
        return rev.stdout.strip() + ("-dirty" if dirty.stdout.strip() else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def version_line() -> str:
    """``ipao --version``: the version, the source hash and the git commit, as results record
    them (``source_hash`` in plan files and run records, ``ipao=``/``git=`` in CSV headers)."""
    return f"ipao {ipao_version()} source_hash={source_fingerprint()} git={git_commit()}"


def provenance(**extra: Any) -> dict[str, Any]:
    """Provenance attributes: version, source hash, git commit, UTC timestamp, plus ``extra``."""
    out = {"ipao_version": ipao_version(), "source_hash": source_fingerprint(),
           "git_commit": git_commit(),
           "created_utc": _dt.datetime.now(_dt.UTC).strftime("%Y-%m-%dT%H:%M:%SZ")}
    out.update({k: v for k, v in extra.items() if v is not None})
    return out
