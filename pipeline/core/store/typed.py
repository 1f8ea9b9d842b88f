"""The typed HDF5 reader: every attribute and dataset is checked before its value is used.

Part of :mod:`ipao.core.store` (import from there). :func:`typed_value` and :func:`typed_attr`
check the kind, shape and range of an attribute, :func:`_dataset` and :func:`_group` the kind and
rank of a dataset or group, :func:`open_h5` opens an ipao spot-data file (format name and schema
version checked); every failure is a one-line :class:`ipao.errors.StoreError`. The spot-data
file (:mod:`.spot_data`) and the plan files (:mod:`.plans`) read through these.
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from ..errors import StoreError
from ..schema import FORMAT_NAME, SCHEMA_VERSION

# dtype kinds accepted for each expected type (numpy's dtype.kind letters)
_KINDS = {"int": "iu", "float": "iuf", "bool": "b", "str": "SUO"}
_KIND_NAMES = {"i": "integer", "u": "unsigned integer", "f": "float", "c": "complex",
               "b": "boolean", "S": "bytes", "U": "string", "O": "object/string",
               "V": "compound/opaque", "M": "datetime", "m": "timedelta"}


def _describe(value) -> str:
    if isinstance(value, h5py.Empty):
        return "an empty (null) value"
    if isinstance(value, str | bytes | np.bytes_):
        return f"the string {value[:40]!r}"
    arr = np.asarray(value)
    kind = _KIND_NAMES.get(arr.dtype.kind, str(arr.dtype))
    return f"{kind} of shape {arr.shape}" if arr.shape else f"{kind} {arr.item()!r}"[:80]


def typed_value(value, src: str, where: str, kind: str, shape: tuple | None = None,
                lo: float | None = None, hi: float | None = None, lo_open: bool = False,
                finite: bool = True):
    """Check the type, shape and range of a value read from HDF5; return it converted.

    Parameters
    ----------
    value : object
        As h5py returns it (numpy scalar or array, ``str``, ``bytes``, ``h5py.Empty``).
    src, where : str
        File and object (``"/geometry@grid_shape"``) for the message.
    kind : {"int", "float", "bool", "str"}
    shape : tuple or None
        Expected shape; ``None`` entries match any length, ``()`` a scalar (a one-element
        array is accepted for a scalar). ``None``: any shape.
    lo, hi, lo_open : float or None, bool
        Allowed range ``[lo, hi]`` (``(lo, hi]`` with ``lo_open``) of every element; floats
        must also be finite (unless ``finite`` is false).

    Returns
    -------
    ``str``, Python ``int``/``float``/``bool`` for a scalar, else an int64/float64/bool array.

    Raises
    ------
    StoreError
        Wrong kind (e.g. a string where a number belongs, complex, bytes), shape or range.
    """
    if isinstance(value, h5py.Empty):
        raise StoreError(f"{src}: '{where}' is {_describe(value)}, expected a {kind}")
    if kind == "str":
        if isinstance(value, np.ndarray) and value.size == 1 and value.dtype.kind in "SUO":
            value = value.reshape(()).item()
        if isinstance(value, bytes | np.bytes_):
            try:
                value = bytes(value).decode("utf-8")
            except UnicodeDecodeError:
                raise StoreError(f"{src}: '{where}' is not UTF-8 text") from None
        if not isinstance(value, str):
            raise StoreError(f"{src}: '{where}' is {_describe(value)}, expected a string")
        return value
    arr = np.asarray(value)
    if arr.dtype.kind not in _KINDS[kind]:
        raise StoreError(f"{src}: '{where}' is {_describe(value)}, expected {'an' if kind == 'int' else 'a'} "
                         f"{kind}{' array' if shape else ''}")
    if shape == () and arr.size == 1:
        arr = arr.reshape(())
    if shape is not None and (arr.ndim != len(shape) or any(
            want is not None and have != want for have, want in zip(arr.shape, shape, strict=True))):
        want_text = "a scalar" if shape == () else "shape (" + ", ".join(
            "n" if w is None else str(w) for w in shape) + ("," if len(shape) == 1 else "") + ")"
        raise StoreError(f"{src}: '{where}' has shape {arr.shape}, expected {want_text}")
    if kind == "float":
        arr = arr.astype(np.float64)
        if finite and not np.all(np.isfinite(arr)):
            raise StoreError(f"{src}: '{where}' has NaN/Inf values")
    elif kind == "int" and arr.size and (arr.max() > np.iinfo(np.int64).max):
        raise StoreError(f"{src}: '{where}' holds integers beyond 64 bits")
    if kind in ("int", "float") and arr.size and (
            (lo is not None and (arr.min() < lo or (lo_open and arr.min() == lo)))
            or (hi is not None and arr.max() > hi)):
        left = "(" if lo_open else "["
        raise StoreError(f"{src}: '{where}' has values outside {left}{lo}, {hi}] "
                         f"(min {arr.min()}, max {arr.max()})")
    if kind == "int":
        arr = arr.astype(np.int64)
    return arr.item() if arr.ndim == 0 else arr


def _group(h5, key: str, src: str) -> h5py.Group:
    """``h5[key]``, which must be a group (not a dataset or a link to nothing)."""
    try:
        obj = h5[key] if key in h5 else None
    except (KeyError, OSError):
        obj = None
    if obj is None:
        raise StoreError(f"{src}: missing group '/{key}'")
    if not isinstance(obj, h5py.Group):
        raise StoreError(f"{src}: '/{key}' is a dataset, expected a group")
    return obj


def typed_attr(obj, key: str, src: str, where: str, kind: str, shape: tuple | None = None,
               default=None, **limits):
    """Attribute ``key`` of ``obj`` read through :func:`typed_value` (``default`` if absent and
    given, else a missing attribute is an error)."""
    if key not in obj.attrs:
        if default is not None:
            return default
        raise StoreError(f"{src}: missing attribute '{key}' on '{where}'")
    try:
        value = obj.attrs[key]
    except (OSError, TypeError, ValueError) as exc:
        raise StoreError(f"{src}: cannot read attribute '{key}' on '{where}' ({str(exc)[:80]})") from None
    return typed_value(value, src, f"/{where.strip('/')}@{key}", kind, shape, **limits)


def _plain_attr(value):
    """A provenance/plan attribute as a plain Python value (scalars unwrapped, bytes decoded)."""
    if isinstance(value, h5py.Empty):
        return None
    if isinstance(value, bytes | np.bytes_):
        return bytes(value).decode("utf-8", "replace")
    if isinstance(value, np.ndarray):
        return value.reshape(()).item() if value.size == 1 and value.ndim <= 1 and \
            value.dtype.kind in "iufbSUO" else value
    return value.item() if hasattr(value, "item") and np.ndim(value) == 0 else value


@contextlib.contextmanager
def open_h5(path: str | Path, format_name: str = FORMAT_NAME, schema_version: int = SCHEMA_VERSION,
            what: str = "spot-data") -> Iterator[h5py.File]:
    """Open an ipao spot-data file (or another ipao file: its ``format_name``, newest
    ``schema_version`` and ``what`` for the messages) for reading, with one-line errors for the
    usual failures."""
    path = Path(path)
    if not path.exists():
        raise StoreError(f"{path}: file not found")
    if path.is_dir():
        raise StoreError(f"{path}: is a directory, expected an HDF5 file")
    if not os.access(path, os.R_OK):
        raise StoreError(f"{path}: file is not readable (permission denied)")
    try:
        h5 = h5py.File(path, "r")
    except OSError as exc:
        kind = "truncated or corrupt HDF5 file" if h5py.is_hdf5(path) else "not an HDF5 file"
        raise StoreError(f"{path}: {kind} ({str(exc).splitlines()[0][:120]})") from None
    try:
        fmt = _plain_attr(h5.attrs["format"]) if "format" in h5.attrs else None
        if not isinstance(fmt, str) or fmt != format_name:
            shown = fmt if isinstance(fmt, str | None) else _describe(fmt)
            raise StoreError(f"{path}: not an ipao {what} file (attribute 'format' is {shown!r})")
        if "schema_version" not in h5.attrs:
            raise StoreError(f"{path}: missing or invalid schema_version attribute")
        version = typed_attr(h5, "schema_version", str(path), "/", "int", (), lo=1, hi=2**31)
        if version > schema_version:
            raise StoreError(f"{path}: schema version {version} is newer than this ipao supports "
                             f"({schema_version}); upgrade ipao")
        if version < 1:
            raise StoreError(f"{path}: missing or invalid schema_version attribute")
        yield h5
    finally:
        h5.close()


def _dataset(h5: h5py.File, key: str, src: str, ndim: int | None = None,
             kind: str | None = None) -> np.ndarray:
    """Dataset ``/key`` as an array; its dtype kind (``kind`` as in :func:`typed_value`) and
    number of dimensions are checked before it is read."""
    try:
        obj = h5[key] if key in h5 else None
    except (KeyError, OSError, TypeError):
        obj = None  # a path through a dataset, a broken link
    if obj is None:
        raise StoreError(f"{src}: missing dataset '/{key}'")
    if not isinstance(obj, h5py.Dataset):
        raise StoreError(f"{src}: '/{key}' is a group, expected a dataset")
    if kind is not None and obj.dtype.kind not in _KINDS[kind]:
        raise StoreError(f"{src}: '/{key}' has dtype {obj.dtype} "
                         f"({_KIND_NAMES.get(obj.dtype.kind, 'unknown')}), expected {kind}")
    if ndim is not None and obj.ndim != ndim:
        raise StoreError(f"{src}: '/{key}' has {obj.ndim} dimensions, expected {ndim}")
    try:
        arr = obj[()]
    except (OSError, TypeError, ValueError) as exc:
        raise StoreError(f"{src}: cannot read '/{key}' (file truncated or corrupt: {str(exc)[:80]})") from None
    if ndim is not None and np.ndim(arr) != ndim:
        raise StoreError(f"{src}: '/{key}' has {np.ndim(arr)} dimensions, expected {ndim}")
    return arr


def _attr(obj, key: str, src: str, where: str):
    if key not in obj.attrs:
        raise StoreError(f"{src}: missing attribute '{key}' on '{where}'")
    return obj.attrs[key]


def _safe_attrs(obj) -> list[tuple[str, Any]]:
    """``obj.attrs.items()`` without the attributes h5py cannot read (those are skipped)."""
    out = []
    for k in obj.attrs:
        with contextlib.suppress(OSError, TypeError, ValueError):
            out.append((k, obj.attrs[k]))
    return out


def _write_attrs(obj, attrs: dict[str, Any]) -> None:
    for k, v in attrs.items():
        obj.attrs[k] = v
