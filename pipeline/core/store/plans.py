"""Plans in sidecar files beside the spot file: ``<dir>/<stem>.plans/<method>.h5``.

Part of :mod:`ipao.core.store` (import from there; the layout is docs/data-format.md). One small
HDF5 file per plan (:func:`plan_file`), each written atomically on its own, so storing a plan
writes about the plan's own size and never copies the spot file. Every reader finds plans
through :func:`read_plan` / :func:`list_plans` (which also read plans that older versions stored
under ``/plans`` of the spot file). A plan records the identity of the spot file it was made
for, so a plan for another version of the file (regenerated since) is refused.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from ..atomic import atomic_path
from ..errors import StoreError
from .typed import _dataset, _group, _plain_attr, _safe_attrs, _write_attrs, open_h5, typed_value

PLAN_FORMAT_NAME = "ipao-plan"
PLAN_SCHEMA_VERSION = 1
# Plans hold MU per spot; real spots carry 0.01-100 MU. Far above this, delivery times stop
# being computable (alpha(x) x overflows the millisecond clock) and the plan is not a plan.
MAX_SPOT_WEIGHT_MU = 1.0e4


@dataclass
class Plan:
    """A stored plan: weights (MU, delivery order) with its history and attributes.

    Attributes
    ----------
    weights : (n_spots,) float64
        One weight per spot of the file's spot table, MU; 0 for spots outside the plan.
    spots : (m,) int64 or None
        Sorted indices (into the spot table) of the spots the plan uses: the ones spot
        filtering kept (docs/method.md §7.1.1). Spots outside are not delivered and take no
        delivery time. ``None``: every spot of the table.
    """

    method: str
    weights: np.ndarray
    attrs: dict[str, Any] = field(default_factory=dict)
    arrays: dict[str, np.ndarray] = field(default_factory=dict)
    spots: np.ndarray | None = None

    @property
    def spot_index(self) -> np.ndarray:
        """The plan's spot indices, (m,) int64 (all spots when ``spots`` is None)."""
        return np.arange(self.weights.size) if self.spots is None else self.spots


def plans_dir(path: str | Path) -> Path:
    """The sidecar directory of a spot file's plans: ``<dir>/<stem>.plans``, beside the real file
    when ``path`` is a symbolic link (so the linked file's plans are the file's own)."""
    path = Path(os.path.realpath(path))
    return path.with_name(path.stem + ".plans")


def check_plans_dir(path: str | Path) -> Path:
    """:func:`plans_dir` of ``path``, refused with a one-line :class:`StoreError` (saying what
    to do) when something other than a directory has its name: the plans would otherwise just
    seem missing, and ``ipao optimize`` could not store any."""
    d = plans_dir(path)
    if d.exists() and not d.is_dir() or d.is_symlink() and not d.exists():
        raise StoreError(f"{d}: is not a directory, but ipao keeps the plans of {Path(path).name} "
                         f"there ({d.name}/<method>.h5); move that file away")
    return d


def plan_file(path: str | Path, method: str) -> Path:
    """The file of plan ``method`` of spot file ``path``: ``<dir>/<stem>.plans/<method>.h5``."""
    return plans_dir(path) / f"{method}.h5"


def _spot_file_identity(path: str | Path) -> tuple[int, str]:
    """(number of spots, identity string) of a spot file, so that a plan made for another
    version of the file (regenerated) is refused rather than silently applied."""
    import hashlib
    with open_h5(path) as h5:
        if "spots/field" not in h5:
            raise StoreError(f"{path}: missing dataset '/spots/field'")
        h = hashlib.sha256()
        for k in ("field", "layer", "energy_mev", "y_cm", "z_cm"):
            if f"spots/{k}" in h5:
                h.update(np.ascontiguousarray(h5[f"spots/{k}"][()]).tobytes())
        created = h5.attrs.get("created_utc", "")
        created = created.decode() if isinstance(created, bytes) else str(created)
        return int(h5["spots/field"].shape[0]), f"{created}/{h.hexdigest()[:16]}"


def _check_plan_spots(src: str, method: str, weights: np.ndarray, spots) -> np.ndarray | None:
    if spots is None:
        return None
    idx = np.asarray(spots)
    if idx.ndim != 1 or not np.issubdtype(idx.dtype, np.integer):
        raise StoreError(f"{src}: plan '{method}' spot set must be a 1-d integer array")
    idx = idx.astype(np.int64)
    if idx.size == 0 or idx[0] < 0 or idx[-1] >= weights.size or np.any(np.diff(idx) <= 0):
        raise StoreError(f"{src}: plan '{method}' spot set must be sorted unique indices in "
                         f"0..{weights.size - 1}")
    outside = np.ones(weights.size, dtype=bool)
    outside[idx] = False
    if np.any(weights[outside] != 0.0):
        raise StoreError(f"{src}: plan '{method}' has non-zero weights on "
                         f"{int(np.count_nonzero(weights[outside]))} spots outside its spot set")
    return idx


def write_plan(path: str | Path, plan: Plan) -> Path:
    """Store ``plan`` for spot file ``path`` in its own sidecar file, atomically.

    The plan file (:func:`plan_file`) is written under a temporary name beside its target and
    renamed over it, so a crash leaves the previous version of that plan intact and the other
    plans and the spot file untouched; the bytes written are the plan's own (weights, spot set,
    histories, attributes) plus HDF5 headers. Returns the plan file's path.
    """
    path = Path(path)
    if not path.exists():
        raise StoreError(f"{path}: spot-data file not found")
    w = np.asarray(plan.weights, dtype=np.float64)
    if not np.all(np.isfinite(w)):
        raise StoreError(f"{path}: plan '{plan.method}' has non-finite weights")
    n_spots, identity = _spot_file_identity(path)
    if w.shape != (n_spots,):
        raise StoreError(f"{path}: plan '{plan.method}' has {w.size} weights, the spot table has "
                         f"{n_spots}")
    check_plan_weights(w, str(path), plan.method)
    spots = _check_plan_spots(str(path), plan.method, w, plan.spots)
    target = plan_file(path, plan.method)
    with atomic_path(target) as tmp, h5py.File(tmp, "w") as h5:
        h5.attrs["format"] = PLAN_FORMAT_NAME
        h5.attrs["schema_version"] = PLAN_SCHEMA_VERSION
        h5.attrs["method"] = plan.method
        h5.attrs["spot_file"] = path.name
        h5.attrs["spot_file_identity"] = identity
        h5.attrs["n_spots"] = n_spots
        g = h5.create_group("plan")
        g.create_dataset("weights", data=w)
        if spots is not None:
            g.create_dataset("spots", data=spots)
        a = g.create_group("arrays")
        for k, arr in plan.arrays.items():
            a.create_dataset(k, data=np.asarray(arr))
        _write_attrs(g, plan.attrs)
    return target


def list_plans(path: str | Path) -> list[str]:
    """Methods with a stored plan for spot file ``path`` (sidecar files and legacy groups)."""
    with open_h5(path) as h5:
        legacy = set(_group(h5, "plans", str(path))) if "plans" in h5 else set()
    d = check_plans_dir(path)
    side = {p.stem for p in d.glob("*.h5")} if d.is_dir() else set()
    return sorted(legacy | side)


def _read_plan_file(file: Path, spot_path: str | Path, method: str):
    src = str(file)
    try:
        h5 = h5py.File(file, "r")
    except OSError as exc:
        raise StoreError(f"{src}: unreadable plan file ({str(exc).splitlines()[0][:100]})") from None
    with h5:
        fmt = h5.attrs.get("format")
        fmt = fmt.decode() if isinstance(fmt, bytes) else fmt
        if fmt != PLAN_FORMAT_NAME:
            raise StoreError(f"{src}: not an ipao plan file (attribute 'format' is {fmt!r})")
        if int(h5.attrs.get("schema_version", -1)) > PLAN_SCHEMA_VERSION:
            raise StoreError(f"{src}: plan schema is newer than this ipao supports; upgrade ipao")
        n_spots, identity = _spot_file_identity(spot_path)
        stored = h5.attrs.get("spot_file_identity", "")
        stored = stored.decode() if isinstance(stored, bytes) else str(stored)
        if stored != identity:
            raise StoreError(f"{src}: plan '{method}' was made for another version of "
                             f"{spot_path} (regenerated since?); run `ipao optimize {spot_path} "
                             f"--method {method}` again")
        if "plan" in h5:
            _group(h5, "plan", src)  # a dataset in its place is named as such
        if "plan/weights" not in h5:
            raise StoreError(f"{src}: missing dataset '/plan/weights'")
        g = _group(h5, "plan", src)
        weights = _dataset(h5, "plan/weights", src, 1, "float").astype(np.float64)
        spots = _dataset(h5, "plan/spots", src, 1, "int") if "plan/spots" in h5 else None
        arrays = ({k: _dataset(h5, f"plan/arrays/{k}", src) for k in _group(h5, "plan/arrays", src)}
                  if "arrays" in g else {})
        attrs = _plan_attrs(g, src, "plan")
    return weights, spots, arrays, attrs, n_spots


def read_plan(path: str | Path, method: str, n_spots: int | None = None) -> Plan:
    """Read plan ``method`` of spot file ``path``: the one function every reader uses.

    Looks for the sidecar file (:func:`plan_file`) first, then for a group ``/plans/<method>``
    in the spot file itself (written by ipao before the sidecar files). Checks the weights are
    finite, match the spot count, and vanish outside the plan's spot set.
    """
    src = str(path)
    file = check_plans_dir(path) / f"{method}.h5"
    if file.exists():
        weights, spots, arrays, attrs, n_table = _read_plan_file(file, path, method)
        src = str(file)
        n_spots = n_table if n_spots is None else n_spots
    else:
        with open_h5(path) as h5:
            key = f"plans/{method}"
            if "plans" in h5:
                _group(h5, "plans", src)
            if key not in h5:
                have = list_plans(path)
                raise StoreError(f"{src}: no plan '{method}' (stored plans: "
                                 f"{', '.join(have) or 'none'}; run `ipao optimize {src} "
                                 f"--method {method}`)")
            g = _group(h5, key, src)
            weights = _dataset(h5, key + "/weights", src, 1, "float").astype(np.float64)
            spots = _dataset(h5, key + "/spots", src, 1, "int") if key + "/spots" in h5 else None
            arrays = {k: _dataset(h5, f"{key}/{k}", src) for k in g
                      if k not in ("weights", "spots") and isinstance(g.get(k), h5py.Dataset)}
            attrs = _plan_attrs(g, src, key)
            if n_spots is None and "spots/field" in h5:
                n_spots = h5["spots/field"].shape[0]
    if n_spots is not None and weights.shape != (n_spots,):
        raise StoreError(f"{src}: plan '{method}' has {weights.size} weights, the spot table has {n_spots}")
    if not np.all(np.isfinite(weights)):
        raise StoreError(f"{src}: plan '{method}' has NaN/Inf weights")
    check_plan_weights(weights, src, method)
    spots = _check_plan_spots(src, method, weights, spots)
    return Plan(method, weights, attrs, arrays, spots)


def check_plan_weights(weights: np.ndarray, src: str, method: str) -> None:
    """Plan weights must lie in [0, MAX_SPOT_WEIGHT_MU] MU (finiteness is checked by the caller)."""
    if weights.size and (weights.min() < 0 or weights.max() > MAX_SPOT_WEIGHT_MU):
        raise StoreError(f"{src}: plan '{method}' has weights outside [0, {MAX_SPOT_WEIGHT_MU:g}] MU "
                         f"(min {weights.min():.4g}, max {weights.max():.4g})")


# plan attributes whose values other stages use, and their types
_PLAN_ATTR_KINDS = {"config_hash": "str", "budget": "str", "solver": "str", "method": "str",
                    "objective": "float", "wall_s": "float", "iterations": "int"}


def _plan_attrs(g: h5py.Group, src: str, key: str) -> dict[str, Any]:
    attrs = {}
    for k, v in _safe_attrs(g):
        kind = _PLAN_ATTR_KINDS.get(k)
        attrs[k] = typed_value(v, src, f"/{key}@{k}", kind, () if kind != "str" else None,
                               finite=False) if kind else _plain_attr(v)
    return attrs
