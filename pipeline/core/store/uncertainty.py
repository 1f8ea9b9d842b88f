"""Perturbed dose in sidecar files: ``<dir>/<stem>.uncertainty/<scenario>.h5``.

Part of :mod:`ipao.core.store` (import from there; the layout is docs/data-format.md,
"Perturbed dose"). One file per setup / range error scenario (:mod:`ipao.dose.uncertainty`),
holding the 10 phase matrices of the spot file's own spots and voxel rows computed under that
error, so that a run reads only the scenarios it asks for, a scenario can be added or deleted
without touching the spot file (1.6 GB for P101) or its plans, and each is written atomically.
A file records the identity of the spot file it was made for (as a plan does): a perturbed dose
of a regenerated spot file is refused.
"""

from __future__ import annotations

import shutil
from collections.abc import Iterable
from pathlib import Path

import h5py
import scipy.sparse as sp

from ..atomic import atomic_path
from ..errors import StoreError
from ..schema import N_PHASES
from .plans import _spot_file_identity
from .spot_data import _read_matrices, _validate_matrix, _write_matrix
from .typed import _dataset, _plain_attr, _safe_attrs, _write_attrs, open_h5, typed_attr

UNCERTAINTY_FORMAT_NAME = "ipao-perturbed-dose"
UNCERTAINTY_SCHEMA_VERSION = 1


def _open(f: Path):
    return open_h5(f, UNCERTAINTY_FORMAT_NAME, UNCERTAINTY_SCHEMA_VERSION, "perturbed-dose")


def uncertainty_dir(path: str | Path) -> Path:
    """The sidecar directory of a spot file's perturbed dose: ``<dir>/<stem>.uncertainty``."""
    p = Path(path)
    p = p.resolve() if p.is_symlink() else p
    return p.with_name(p.stem + ".uncertainty")


def uncertainty_file(path: str | Path, scenario: str) -> Path:
    """The perturbed-dose file of ``scenario`` (its canonical name) for spot file ``path``."""
    if not scenario or "/" in scenario or scenario.startswith("."):
        raise StoreError(f"'{scenario}' is not a scenario name")
    return uncertainty_dir(path) / f"{scenario}.h5"


def list_uncertainty(path: str | Path) -> list[str]:
    """Names of the error scenarios stored for spot file ``path`` (sorted; [] when none)."""
    d = uncertainty_dir(path)
    if not d.is_dir():
        return []
    return sorted(f.stem for f in d.glob("*.h5") if not f.name.startswith("."))


#: A perturbed scenario's file over the nominal dose's bytes: P101 0.98-1.03, P114 0.96-1.04
#: (8 scenarios each, measured); the margin covers the largest.
PERTURBED_SIZE_FACTOR = 1.05


def nominal_dose_bytes(path: str | Path) -> int:
    """Bytes of a spot file's nominal dose-influence arrays (every phase's ``dose/`` datasets):
    what one copy of it takes on disk and, read into a stack, in memory. A file without a
    ``dose`` group counts 0 (the readers name what is wrong with it)."""
    total = 0
    with open_h5(path) as h5:
        if isinstance(h5.get("dose"), h5py.Group):
            for phase in h5["dose"].values():
                if isinstance(phase, h5py.Group):
                    total += sum(ds.size * ds.dtype.itemsize for ds in phase.values()
                                 if isinstance(ds, h5py.Dataset))
    return int(total)


def check_room_for_uncertainty(path: str | Path, n_scenarios: int) -> int:
    """Refuse, before anything is computed, to write ``n_scenarios`` perturbed doses that the
    disk cannot hold (P114's ``lung`` set is 40 GB); returns the bytes expected.

    Each scenario is about the size of the spot file's nominal dose (its ``dose/`` datasets)
    times :data:`PERTURBED_SIZE_FACTOR`. A full disk would otherwise stop the run hours in, after
    the scenarios that fitted.

    Raises
    ------
    StoreError
        One line: the space needed and free, and how to need less.
    """
    nominal = nominal_dose_bytes(path)
    need = int(nominal * PERTURBED_SIZE_FACTOR) * int(n_scenarios)
    folder = uncertainty_dir(path)
    probe = folder if folder.is_dir() else folder.parent
    free = shutil.disk_usage(probe).free
    if need > free:
        def size(n: float) -> str:
            return f"{n / 1e9:.1f} GB" if n >= 1e9 else f"{n / 1e6:.0f} MB"
        raise StoreError(
            f"{folder}: {n_scenarios} perturbed dose scenario(s) need about {size(need)} "
            f"({size(nominal * PERTURBED_SIZE_FACTOR)} each), {size(free)} are free: "
            "generate fewer at a time (--uncertainty NAME,...), delete scenarios no run needs, or "
            "free space")
    return need


def write_uncertainty_dose(path: str | Path, attrs: dict, phases: Iterable,
                           n_voxels: int, n_spots: int) -> Path:
    """Write the perturbed dose of one scenario for spot file ``path``, atomically.

    Parameters
    ----------
    path : the spot file
    attrs : dict
        The scenario's attributes (``scenario``, ``setup_shift_cm``, ``range_error``,
        :meth:`ipao.dose.uncertainty.ErrorScenario.attrs`) and provenance.
    phases : iterable of (n_voxels, n_spots) CSC matrices, Gy/MU
        The 10 phases, consumed one at a time (each validated and written before the next).
    """
    name = str(attrs["scenario"])
    out = uncertainty_file(path, name)
    out.parent.mkdir(parents=True, exist_ok=True)
    n_id, identity = _spot_file_identity(path)
    if n_id != n_spots:
        raise StoreError(f"{path}: {n_id} spots, the perturbed dose has {n_spots}")
    src = str(out)
    with atomic_path(out) as tmp, h5py.File(tmp, "w") as h5:
        d = h5.create_group("dose")
        d.attrs["unit"] = "Gy/MU"
        n = 0
        for mat in phases:
            if n >= N_PHASES:
                raise StoreError(f"{src}: more than {N_PHASES} phase matrices")
            _validate_matrix(n, mat, n_voxels, n_spots, src)
            _write_matrix(d.create_group(f"phase_{n:02d}"), mat, None)
            del mat
            n += 1
        if n != N_PHASES:
            raise StoreError(f"{src}: {n} phase matrices, expected {N_PHASES}")
        h5.attrs["format"] = UNCERTAINTY_FORMAT_NAME
        h5.attrs["schema_version"] = UNCERTAINTY_SCHEMA_VERSION
        h5.attrs["spot_file"] = Path(path).name
        h5.attrs["spot_file_identity"] = identity
        h5.attrs["n_voxels"] = int(n_voxels)
        h5.attrs["n_spots"] = int(n_spots)
        _write_attrs(h5, {k: v for k, v in attrs.items()
                          if k not in ("format", "schema_version", "spot_file", "spot_file_identity")})
    return out


def uncertainty_attrs(path: str | Path, scenario: str) -> dict | None:
    """The attributes of a stored scenario, checked against the spot file; None when absent.

    Raises
    ------
    StoreError
        When the file is not a perturbed dose, or belongs to another version of the spot file.
    """
    f = uncertainty_file(path, scenario)
    if not f.is_file():
        return None
    src = str(f)
    with _open(f) as h5:
        attrs = {k: _plain_attr(v) for k, v in _safe_attrs(h5)}
    _, identity = _spot_file_identity(path)
    if attrs.get("spot_file_identity") != identity:
        raise StoreError(f"{src}: made for another version of {Path(path).name} (regenerated "
                         "since); run `ipao generate --uncertainty ... --extend` again")
    if attrs.get("scenario") != scenario:
        raise StoreError(f"{src}: holds scenario {attrs.get('scenario')!r}, not '{scenario}'")
    return attrs


def read_uncertainty_dose(path: str | Path, scenario: str,
                          phases: tuple[int, ...] | None = None) -> tuple[dict, list[sp.csc_array]]:
    """The attributes and the 10 phase matrices (or those of ``phases``) of a stored error
    scenario of spot file ``path`` (the matrices in one buffer, as
    :func:`ipao.core.store.read_spot_data` reads the nominal).

    Raises
    ------
    StoreError
        One line: the scenario is not stored (with the command that adds it), or its file is
        not valid.
    """
    attrs = uncertainty_attrs(path, scenario)
    if attrs is None:
        have = list_uncertainty(path)
        raise StoreError(f"{path}: no perturbed dose for uncertainty scenario '{scenario}' "
                         f"(stored: {', '.join(have) or 'none'}; add it with `ipao generate "
                         f"--uncertainty {scenario} --extend {path}`)")
    f = uncertainty_file(path, scenario)
    src = str(f)
    with _open(f) as h5:
        n_vox = int(typed_attr(h5, "n_voxels", src, "/", "int", lo=0))
        n_spots = int(typed_attr(h5, "n_spots", src, "/", "int", lo=0))
        keys = [f"dose/phase_{s:02d}" for s in (range(N_PHASES) if phases is None else phases)]
        mats = _read_matrices(h5, keys, n_vox, n_spots, src)
    with open_h5(path) as h5:
        n_rows = int(_dataset(h5, "voxels/index", str(path), 1, "int").size)
    if n_rows != n_vox:
        raise StoreError(f"{src}: {n_vox} voxel rows, the spot file has {n_rows}")
    return attrs, mats


def read_robust_stack(path: str | Path, scenarios: list[str], phases: tuple[int, ...]) -> list:
    """The spot file's 10 nominal phase matrices, then the phases ``phases`` of every stored
    scenario of ``scenarios``, all read into one float32 and one int32 buffer (views), so that a
    :class:`ipao.dose.products.PhaseStack` of them shares that memory instead of copying it (a
    copy held P114's 9 GB twice).

    Raises
    ------
    StoreError
        As :func:`read_uncertainty_dose`, for a scenario that is not stored or not valid.
    """
    import contextlib

    from .spot_data import _read_matrix_sources

    for name in scenarios:
        if uncertainty_attrs(path, name) is None:
            read_uncertainty_dose(path, name)  # its one-line error names the fix
    with contextlib.ExitStack() as files:
        h5 = files.enter_context(open_h5(path))
        src = str(path)
        n_vox = int(_dataset(h5, "voxels/index", src, 1, "int").size)
        n_spots = int(_dataset(h5, "spots/field", src, 1, "int").size)
        sources = [(h5, f"dose/phase_{s:02d}", src) for s in range(N_PHASES)]
        for name in scenarios:
            f = uncertainty_file(path, name)
            side = files.enter_context(_open(f))
            sources += [(side, f"dose/phase_{s:02d}", str(f)) for s in phases]
        return _read_matrix_sources(sources, n_vox, n_spots)
