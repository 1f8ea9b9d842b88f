"""The spot-data file ``data/<phantom>.h5``: write, read, validate, the extra-amplitude phases.

Part of :mod:`ipao.core.store` (import from there; the layout is docs/data-format.md). Writes
are atomic (:func:`ipao.core.atomic.atomic_path`). Reads validate the schema version, the
presence, shape and dtype of every dataset and the finiteness and sign of the dose-influence
matrices, and fail with a one-line :class:`ipao.errors.StoreError`.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import scipy.sparse as sp

from ..atomic import atomic_path
from ..config import MIN_PERIOD_S, check_phantom_name
from ..errors import ConfigError, StoreError
from ..schema import FORMAT_NAME, N_PHASES, REQUIRED_ROIS, SCHEMA_VERSION
from ..sparse import csc_view
from .typed import _dataset, _group, _plain_attr, _safe_attrs, _write_attrs, open_h5, typed_attr


@dataclass
class SpotTable:
    """Spots in delivery order (one row per spot).

    Attributes
    ----------
    field : (n,) int32
        Field index, non-decreasing.
    layer : (n,) int32
        Global energy-layer index over the plan, non-decreasing, one energy per layer.
    energy_mev : (n,) float64
    y_cm, z_cm : (n,) float64
        Beam's-eye-view position (y = fast scanning direction), cm.
    """

    field: np.ndarray
    layer: np.ndarray
    energy_mev: np.ndarray
    y_cm: np.ndarray
    z_cm: np.ndarray

    def __len__(self) -> int:
        return int(self.field.size)

    @property
    def n_layers(self) -> int:
        return int(self.layer.max()) + 1 if self.layer.size else 0

    @property
    def n_fields(self) -> int:
        return int(self.field.max()) + 1 if self.field.size else 0


@dataclass
class SpotData:
    """Everything optimize and evaluate need about one patient (see docs/architecture.md)."""

    name: str
    grid_shape: tuple[int, int, int]
    voxel_size_cm: float
    origin_cm: tuple[float, float, float]
    voxel_index: np.ndarray
    voxel_volume: np.ndarray
    rois: dict[str, np.ndarray]
    spots: SpotTable
    dose_influence: list[sp.csc_array]
    reference_phase: int = 0
    mean_period_s: float = 3.7
    sd_period_s: float = 0.4
    field_angles_deg: np.ndarray = field(default_factory=lambda: np.zeros(0))
    roi_masks: dict[str, np.ndarray] | None = None
    density: np.ndarray | None = None
    provenance: dict[str, Any] = field(default_factory=dict)
    #: ``(amplitudes, matrices)`` of the extra-amplitude phases when read with
    #: ``read_spot_data(extra_dose=True)`` (else None); not written by :func:`write_spot_data`,
    #: which takes them as its own argument
    extra_dose: tuple | None = None

    @property
    def n_voxels(self) -> int:
        return int(self.voxel_index.size)

    @property
    def n_spots(self) -> int:
        return len(self.spots)

    @property
    def n_phases(self) -> int:
        return len(self.dose_influence)


def write_spot_data(path: str | Path, data: SpotData, compression: str | None = None,
                    extra_dose: tuple | None = None, phases: Iterable | None = None) -> Path:
    """Write ``data`` to ``path`` atomically in the documented layout; returns the path.

    The data are validated first (same checks as reading), so an inconsistent object never
    reaches the disk. ``extra_dose``: ``(amplitudes, matrices)`` of the extra-amplitude phases
    (docs/data-format.md, ``/dose_extra``; read with :func:`read_extra_dose`).

    ``phases``: the phase matrices in phase order, when they are not ``data.dose_influence``:
    an iterable consumed one matrix at a time, each validated and written before the next is
    asked for, so that the caller need hold one phase only (``generate`` on P114 held all ten,
    4.1 GB, before writing). The file attributes are written after the last phase, so a
    generator may still add to ``data.provenance``. Fewer or more than 10 phases, or a bad
    matrix, raise :class:`StoreError` and leave no file.
    """
    streamed = phases is not None
    validate_spot_data(data, str(path), n_phases=N_PHASES if streamed else None,
                       matrices=not streamed)
    if extra_dose is not None:
        _check_extra_dose(extra_dose, data, str(path))
    path = Path(path)
    src = str(path)
    with atomic_path(path) as tmp, h5py.File(tmp, "w") as h5:
        g = h5.create_group("geometry")
        g.attrs["grid_shape"] = np.asarray(data.grid_shape, dtype=np.int64)
        g.attrs["voxel_size_cm"] = float(data.voxel_size_cm)
        g.attrs["origin_cm"] = np.asarray(data.origin_cm, dtype=np.float64)
        if data.density is not None:
            g.create_dataset("density", data=np.asarray(data.density, dtype=np.float32),
                             compression="gzip", compression_opts=4)
        if data.roi_masks:
            mg = g.create_group("roi_masks")
            for name, mask in data.roi_masks.items():
                mg.create_dataset(name, data=np.asarray(mask, dtype=bool), compression="gzip")
        v = h5.create_group("voxels")
        v.create_dataset("index", data=np.asarray(data.voxel_index, dtype=np.int64))
        v.create_dataset("volume_cm3", data=np.asarray(data.voxel_volume, dtype=np.float64))
        r = h5.create_group("rois")
        for name, rows in data.rois.items():
            r.create_dataset(name, data=np.asarray(rows, dtype=np.int64))
        m = h5.create_group("motion")
        m.attrs["n_phases"] = N_PHASES if streamed else data.n_phases
        m.attrs["reference_phase"] = int(data.reference_phase)
        m.attrs["mean_period_s"] = float(data.mean_period_s)
        m.attrs["sd_period_s"] = float(data.sd_period_s)
        s = h5.create_group("spots")
        s.create_dataset("field", data=data.spots.field.astype(np.int32))
        s.create_dataset("layer", data=data.spots.layer.astype(np.int32))
        s.create_dataset("energy_mev", data=data.spots.energy_mev.astype(np.float64))
        s.create_dataset("y_cm", data=data.spots.y_cm.astype(np.float64))
        s.create_dataset("z_cm", data=data.spots.z_cm.astype(np.float64))
        s.attrs["field_angles_deg"] = np.asarray(data.field_angles_deg, dtype=np.float64)
        d = h5.create_group("dose")
        d.attrs["unit"] = "Gy/MU"
        n = 0  # not enumerate(): its reused result tuple would hold the last matrix
        for mat in phases if streamed else data.dose_influence:
            if n >= N_PHASES:
                raise StoreError(f"{src}: more than {N_PHASES} phase matrices")
            if streamed:
                _validate_matrix(n, mat, data.n_voxels, data.n_spots, src)
            _write_matrix(d.create_group(f"phase_{n:02d}"), mat, compression)
            del mat  # a generator's matrix can go before the next is computed
            n += 1
        if n != N_PHASES:
            raise StoreError(f"{src}: {n} phase matrices, expected {N_PHASES}")
        if extra_dose is not None and len(extra_dose[0]):
            _write_extra_group(h5, *extra_dose, compression)
        h5.create_group("plans")
        h5.attrs["format"] = FORMAT_NAME
        h5.attrs["schema_version"] = SCHEMA_VERSION
        h5.attrs["name"] = data.name
        _write_attrs(h5, {k: v for k, v in data.provenance.items() if k not in ("format", "schema_version", "name")})
    return path


def _write_matrix(group: h5py.Group, mat, compression: str | None) -> None:
    """One CSC matrix in ``group`` (float32 data, int32 row indices, int64 pointers)."""
    mat = sp.csc_array(mat)
    group.attrs["shape"] = np.asarray(mat.shape, dtype=np.int64)
    group.create_dataset("data", data=mat.data.astype(np.float32), compression=compression)
    group.create_dataset("indices", data=mat.indices.astype(np.int32), compression=compression)
    group.create_dataset("indptr", data=mat.indptr.astype(np.int64))


def _write_extra_group(h5: h5py.File, amps, mats, compression: str | None = None) -> None:
    """``/dose_extra`` (docs/data-format.md), replacing one that is there."""
    if EXTRA_DOSE_GROUP in h5:
        del h5[EXTRA_DOSE_GROUP]
    xg = h5.create_group(EXTRA_DOSE_GROUP)
    xg.attrs["amplitudes"] = np.asarray(amps, dtype=np.float64)
    xg.attrs["half"] = "falling"
    xg.attrs["unit"] = "Gy/MU"
    for j, (amp, mat) in enumerate(zip(amps, mats, strict=True)):
        pg = xg.create_group(f"amp_{j:02d}")
        pg.attrs["amplitude"] = float(amp)
        _write_matrix(pg, mat, compression)


def add_extra_dose(path: str | Path, amplitudes, matrices) -> Path:
    """Add (or replace) the extra-amplitude phases of an existing spot file, atomically (a
    copy of the file gets them, then replaces it). Nothing else of the file changes, so its
    plans stay valid."""
    meta = read_spot_data(path, matrices=False)
    _check_extra_dose((amplitudes, matrices), meta, str(path))
    with atomic_path(path, copy_existing=True) as tmp, h5py.File(tmp, "a") as h5:
        _write_extra_group(h5, amplitudes, matrices)
    return Path(path)


#: HDF5 group of the extra-amplitude dose matrices (additive: files without it have none).
EXTRA_DOSE_GROUP = "dose_extra"
#: Most extra amplitudes a file may hold.
MAX_EXTRA_AMPLITUDES = 8


def _check_extra_dose(extra_dose, data: SpotData, src: str) -> None:
    amps, mats = extra_dose
    amps = np.asarray(amps, dtype=float)
    if amps.ndim != 1 or amps.size != len(mats) or amps.size > MAX_EXTRA_AMPLITUDES:
        raise StoreError(f"{src}: extra dose: {amps.size} amplitudes for {len(mats)} matrices "
                         f"(at most {MAX_EXTRA_AMPLITUDES})")
    if amps.size and (not np.all(np.isfinite(amps)) or amps[0] <= 0.9 or np.any(np.diff(amps) <= 0)):
        raise StoreError(f"{src}: extra amplitudes must increase strictly from above 0.9 (phase 0)")
    for m in mats:
        if tuple(m.shape) != (data.n_voxels, data.n_spots):
            raise StoreError(f"{src}: an extra dose matrix has shape {tuple(m.shape)}, expected "
                             f"({data.n_voxels}, {data.n_spots})")


def read_extra_dose(path: str | Path, matrices: bool = True) -> tuple[tuple[float, ...], list]:
    """The extra-amplitude phases of a spot file: ``(amplitudes, matrices)``.

    Phase ``N_PHASES + j`` is the anatomy at ``amplitudes[j]`` (beyond phase 0, end-inhale;
    docs/method.md §3.7). Files without ``/dose_extra`` (all older ones) give ``((), [])``.
    ``matrices=False`` reads the amplitudes only. To read them with the phases, in one buffer,
    use ``read_spot_data(path, extra_dose=True)``.
    """
    src = str(path)
    with open_h5(path) as h5:
        amps = _extra_amplitudes(h5, src)
        if not matrices or not amps:
            return amps, []
        n_vox = int(_dataset(h5, "voxels/index", src, 1, "int").size)
        n_spots = int(_dataset(h5, "spots/field", src, 1, "int").size)
        keys = [f"{EXTRA_DOSE_GROUP}/amp_{j:02d}" for j in range(len(amps))]
        return amps, _read_matrices(h5, keys, n_vox, n_spots, src)


def _extra_amplitudes(h5: h5py.File, src: str) -> tuple[float, ...]:
    """The amplitudes of ``/dose_extra``, checked; ``()`` when the file has none."""
    if EXTRA_DOSE_GROUP not in h5:
        return ()
    g = _group(h5, EXTRA_DOSE_GROUP, src)
    amps = typed_attr(g, "amplitudes", src, EXTRA_DOSE_GROUP, "float", None)
    amps = tuple(float(a) for a in np.atleast_1d(amps))
    if len(amps) > MAX_EXTRA_AMPLITUDES or (amps and (amps[0] <= 0.9 or np.any(np.diff(amps) <= 0))):
        raise StoreError(f"{src}: '/{EXTRA_DOSE_GROUP}' amplitudes {amps} must increase strictly "
                         f"from above 0.9 (at most {MAX_EXTRA_AMPLITUDES})")
    return amps


def _read_matrices(h5: h5py.File, keys: list[str], n_vox: int, n_spots: int,
                   src: str) -> list[sp.csc_array]:
    """The CSC matrices of the groups ``keys`` (phases, then any extra-amplitude phases), read
    into one float32 and one int32 buffer, one after the other.

    The matrices returned are views on consecutive slices of those buffers, so that
    :class:`ipao.dose.products.PhaseStack` can use them as they are: a stack built from
    separately read phases held the file twice while it was copied (P114: 4.1 GB of
    matrices, 12 GB peak per evaluate worker). Each matrix is validated before the next is read.
    """
    return _read_matrix_sources([(h5, key, src) for key in keys], n_vox, n_spots)


def _read_matrix_sources(sources: list, n_vox: int, n_spots: int) -> list[sp.csc_array]:
    """:func:`_read_matrices` for groups that may lie in several open files: ``sources`` is a
    list of ``(h5, key, src)``; every matrix goes into the same two buffers, in order."""
    sizes = []
    for h5, key, src in sources:
        _check_matrix_layout(h5, key, src)
        sizes.append(int(h5[key + "/data"].shape[0]))
        if int(h5[key + "/indices"].shape[0]) != sizes[-1]:
            raise StoreError(f"{src}: '/{key}' is not a valid CSC matrix (indptr/indices/data disagree)")
    offsets = np.concatenate([[0], np.cumsum(sizes, dtype=np.int64)])
    data_all = np.empty(int(offsets[-1]), dtype=np.float32)
    indices_all = np.empty(int(offsets[-1]), dtype=np.int32)
    mats = []
    for p, (h5, key, src) in enumerate(sources):
        lo, hi = int(offsets[p]), int(offsets[p + 1])
        mats.append(_read_matrix(h5, key, n_vox, n_spots, src, data_all[lo:hi],
                                 indices_all[lo:hi]))
    return mats


def _read_matrix(h5: h5py.File, key: str, n_vox: int, n_spots: int, src: str,
                 data: np.ndarray, indices: np.ndarray) -> sp.csc_array:
    """One phase's CSC matrix, its data and row indices read into ``data`` and ``indices``
    (float32 and int32 arrays of its nonzero count)."""
    g = _group(h5, key, src)
    shape = tuple(typed_attr(g, "shape", src, key, "int", (2,), lo=0).tolist())
    if shape != (n_vox, n_spots):
        raise StoreError(f"{src}: '/{key}' has shape {shape}, expected (voxels, spots) = "
                         f"({n_vox}, {n_spots})")
    _read_into(h5, key + "/data", src, data)
    _read_into(h5, key + "/indices", src, indices)
    indptr = _dataset(h5, key + "/indptr", src, 1, "int")
    if indptr.size != n_spots + 1 or indptr[0] != 0 or indptr[-1] != data.size \
            or np.any(np.diff(indptr) < 0):
        raise StoreError(f"{src}: '/{key}' is not a valid CSC matrix (indptr/indices/data disagree)")
    if indices.size and (indices.min() < 0 or indices.max() >= n_vox):
        raise StoreError(f"{src}: '/{key}/indices' has row indices outside 0..{n_vox - 1}")
    finite = np.isfinite(data)
    if not finite.all():
        raise StoreError(f"{src}: '/{key}/data' has {int((~finite).sum())} NaN/Inf entries")
    if np.any(data < 0):
        raise StoreError(f"{src}: '/{key}/data' has {int((data < 0).sum())} negative dose entries")
    # a view on the caller's buffers; the pointers take the int32 of the row indices (through
    # scipy's constructor, int64 pointers made it copy the indices to int64, twice their size)
    if data.size > np.iinfo(np.int32).max:
        raise StoreError(f"{src}: '/{key}' has more than 2^31 nonzeros (split the phase's spots)")
    return csc_view(data, indices, indptr, shape)


def _read_into(h5: h5py.File, key: str, src: str, out: np.ndarray) -> None:
    """Dataset ``/key`` (1-D, as many elements as ``out``) read into ``out``, converting."""
    obj = h5[key]
    try:
        if obj.dtype == out.dtype:
            obj.read_direct(out)
        else:  # e.g. int64 row indices written by another planning system
            vals = obj[()]
            if vals.dtype.kind in "iu" and vals.size and (
                    vals.min() < np.iinfo(out.dtype).min or vals.max() > np.iinfo(out.dtype).max):
                raise StoreError(f"{src}: '/{key}' has values outside the {out.dtype} range")
            out[...] = vals
    except (OSError, TypeError, ValueError) as exc:
        raise StoreError(f"{src}: cannot read '/{key}' (file truncated or corrupt: "
                         f"{str(exc)[:80]})") from None


def _check_matrix_layout(h5: h5py.File, key: str, src: str) -> None:
    """Dtype and rank of one phase's CSC arrays, without reading them (cheap, for the driver)."""
    for name, kind in (("data", "f"), ("indices", "iu"), ("indptr", "iu")):
        obj = h5.get(f"{key}/{name}")
        if not isinstance(obj, h5py.Dataset):
            raise StoreError(f"{src}: missing dataset '/{key}/{name}'")
        if obj.dtype.kind not in kind or (name == "data" and obj.dtype != np.float32):
            raise StoreError(f"{src}: '/{key}/{name}' has dtype {obj.dtype}, expected "
                             f"{'float32' if name == 'data' else 'integers'}")
        if obj.ndim != 1:
            raise StoreError(f"{src}: '/{key}/{name}' has {obj.ndim} dimensions, expected 1")


def read_spot_data(path: str | Path, matrices: bool = True, extras: bool = False,
                   extra_dose: bool = False) -> SpotData:
    """Read and validate a spot-data file.

    Parameters
    ----------
    path : path-like
    matrices : bool
        Load the dose-influence matrices (else ``dose_influence`` is empty; shapes still checked).
    extras : bool
        Also load the optional density and full-grid ROI masks (for pictures).
    extra_dose : bool
        With ``matrices``, also load the extra-amplitude phases (``/dose_extra``) into
        ``data.extra_dose``, in the same buffers right after the phases, so that a stack of all
        10 + k phases is a view too (P114: 0.8 GB more instead of a second 4.7 GB copy).
    """
    src = str(path)
    with open_h5(path) as h5:
        for grp in ("geometry", "voxels", "rois", "motion", "spots", "dose"):
            _group(h5, grp, src)
        g = h5["geometry"]
        # 2^31 grid points: far beyond any CT, and the flat voxel index stays int64-safe
        grid_shape = tuple(typed_attr(g, "grid_shape", src, "geometry", "int", (3,),
                                      lo=1, hi=2**31).tolist())
        voxel_size = typed_attr(g, "voxel_size_cm", src, "geometry", "float", (), lo=0.0,
                                hi=100.0, lo_open=True)
        origin = tuple(typed_attr(g, "origin_cm", src, "geometry", "float", (3,)).tolist())
        voxel_index = _dataset(h5, "voxels/index", src, 1, "int")
        volume = _dataset(h5, "voxels/volume_cm3", src, 1, "float")
        n_vox = voxel_index.size
        spots = SpotTable(*(_dataset(h5, f"spots/{k}", src, 1, kind) for k, kind in
                            (("field", "int"), ("layer", "int"), ("energy_mev", "float"),
                             ("y_cm", "float"), ("z_cm", "float"))))
        rois = {name: _dataset(h5, f"rois/{name}", src, 1, "int") for name in _group(h5, "rois", src)}
        m = h5["motion"]
        n_phases = typed_attr(m, "n_phases", src, "motion", "int", (), lo=1, hi=1000)
        dose_groups = sorted(k for k in h5["dose"] if k.startswith("phase_"))
        if len(dose_groups) != n_phases:
            raise StoreError(f"{src}: '/dose' has {len(dose_groups)} phase matrices, "
                             f"'/motion' says n_phases = {n_phases}")
        n_spots = len(spots)
        extra_amps: tuple[float, ...] = ()
        if matrices:
            keys = [f"dose/phase_{p:02d}" for p in range(n_phases)]
            if extra_dose:
                extra_amps = _extra_amplitudes(h5, src)
                keys += [f"{EXTRA_DOSE_GROUP}/amp_{j:02d}" for j in range(len(extra_amps))]
            mats = _read_matrices(h5, keys, n_vox, n_spots, src)
            mats, extra_mats = mats[:n_phases], mats[n_phases:]
        else:
            mats = []
            for p in range(n_phases):
                key = f"dose/phase_{p:02d}"
                shape = tuple(typed_attr(_group(h5, key, src), "shape", src, key, "int", (2,),
                                         lo=0).tolist())
                _check_matrix_layout(h5, key, src)
                if shape != (n_vox, n_spots):
                    raise StoreError(f"{src}: '/dose/phase_{p:02d}' has shape {shape}, expected "
                                     f"({n_vox}, {n_spots})")
        data = SpotData(
            name=_stored_name(h5, path), grid_shape=grid_shape,
            voxel_size_cm=voxel_size, origin_cm=origin, voxel_index=voxel_index,
            voxel_volume=volume, rois=rois, spots=spots, dose_influence=mats,
            reference_phase=typed_attr(m, "reference_phase", src, "motion", "int", (), lo=0,
                                       hi=n_phases - 1),
            mean_period_s=typed_attr(m, "mean_period_s", src, "motion", "float", (), lo=0.0,
                                     hi=60.0, lo_open=True),
            sd_period_s=typed_attr(m, "sd_period_s", src, "motion", "float", (), lo=0.0, hi=60.0),
            field_angles_deg=typed_attr(h5["spots"], "field_angles_deg", src, "spots", "float",
                                        (None,), default=np.zeros(0)),
            provenance={k: _plain_attr(v) for k, v in _safe_attrs(h5)},
        )
        if matrices and extra_dose:
            data.extra_dose = (extra_amps, extra_mats)
        if extras:
            if "density" in g:
                data.density = _dataset(h5, "geometry/density", src, 4, "float")
            if "roi_masks" in g:
                data.roi_masks = {k: _dataset(h5, f"geometry/roi_masks/{k}", src, 3, "bool")
                                  for k in _group(h5, "geometry/roi_masks", src)}
    validate_spot_data(data, src, n_phases=n_phases)
    return data


def _stored_name(h5: h5py.File, path: str | Path) -> str:
    """The phantom name attribute (a plain file name: it names results/<name>/)."""
    if "name" not in h5.attrs:
        return Path(path).stem
    name = typed_attr(h5, "name", str(path), "/", "str")
    try:
        return check_phantom_name(name, f"{path}: attribute 'name'")
    except ConfigError as exc:
        raise StoreError(str(exc)) from None


def validate_spot_data(data: SpotData, src: str, n_phases: int | None = None,
                       matrices: bool = True) -> None:
    """Check the consistency of a :class:`SpotData`; raise :class:`StoreError` naming the problem.

    ``matrices=False`` leaves ``data.dose_influence`` out (a writer streaming the phases checks
    each one with :func:`_validate_matrix` as it comes)."""
    n_phases = data.n_phases if n_phases is None else n_phases
    if n_phases != N_PHASES:
        raise StoreError(f"{src}: {n_phases} phases, expected {N_PHASES}")
    if len(data.grid_shape) != 3 or min(data.grid_shape) < 1:
        raise StoreError(f"{src}: geometry grid_shape {data.grid_shape} is not 3 positive integers")
    if not (np.isfinite(data.voxel_size_cm) and data.voxel_size_cm > 0):
        raise StoreError(f"{src}: geometry voxel_size_cm must be > 0, got {data.voxel_size_cm}")
    n_grid = math.prod(int(n) for n in data.grid_shape)  # Python ints: no int64 wrap-around
    vi = np.asarray(data.voxel_index)
    if vi.size == 0:
        raise StoreError(f"{src}: '/voxels/index' is empty")
    if not np.issubdtype(vi.dtype, np.integer) or vi.min() < 0 or vi.max() >= n_grid:
        raise StoreError(f"{src}: '/voxels/index' must hold integers in 0..{n_grid - 1}")
    vol = np.asarray(data.voxel_volume)
    if vol.shape != vi.shape:
        raise StoreError(f"{src}: '/voxels/volume_cm3' has shape {vol.shape}, expected {vi.shape}")
    if not np.all(np.isfinite(vol)) or np.any(vol <= 0):
        raise StoreError(f"{src}: '/voxels/volume_cm3' must be finite and > 0")
    for name in REQUIRED_ROIS:
        if name not in data.rois:
            raise StoreError(f"{src}: missing ROI '/rois/{name}'")
    for name, rows in data.rois.items():
        rows = np.asarray(rows)
        if rows.size == 0:
            raise StoreError(f"{src}: ROI '/rois/{name}' is empty")
        if not np.issubdtype(rows.dtype, np.integer) or rows.min() < 0 or rows.max() >= vi.size:
            raise StoreError(f"{src}: ROI '/rois/{name}' has row indices outside 0..{vi.size - 1}")
        if np.any(np.diff(rows) <= 0):
            raise StoreError(f"{src}: ROI '/rois/{name}' row indices must be sorted and unique")
    s = data.spots
    n = len(s)
    if n == 0:
        raise StoreError(f"{src}: spot table is empty")
    for key in ("layer", "energy_mev", "y_cm", "z_cm"):
        if getattr(s, key).shape != (n,):
            raise StoreError(f"{src}: '/spots/{key}' has shape {getattr(s, key).shape}, expected ({n},)")
    for key in ("energy_mev", "y_cm", "z_cm"):
        if not np.all(np.isfinite(getattr(s, key))):
            raise StoreError(f"{src}: '/spots/{key}' has NaN/Inf entries")
    if np.any(s.energy_mev <= 0):
        raise StoreError(f"{src}: '/spots/energy_mev' must be > 0")
    if s.field.min() != 0 or np.any(np.diff(s.field) < 0) or np.any(np.diff(s.field) > 1):
        raise StoreError(f"{src}: '/spots/field' must start at 0 and be non-decreasing by steps of "
                         "at most 1 (spots in delivery order)")
    if s.layer.min() != 0 or np.any(np.diff(s.layer) < 0) or np.any(np.diff(s.layer) > 1):
        raise StoreError(f"{src}: '/spots/layer' must start at 0 and be non-decreasing by steps of "
                         "at most 1 (global layer index in delivery order)")
    same_layer = np.diff(s.layer) == 0
    if np.any(same_layer & (np.diff(s.field) != 0)):
        raise StoreError(f"{src}: an energy layer spans two fields in '/spots'")
    if np.any(same_layer & (np.abs(np.diff(s.energy_mev)) > 1e-9)):
        raise StoreError(f"{src}: spots of one energy layer have different energies in '/spots'")
    if not 0 <= data.reference_phase < n_phases:
        raise StoreError(f"{src}: reference_phase {data.reference_phase} outside 0..{n_phases - 1}")
    if not (data.mean_period_s > 0 and data.sd_period_s >= 0
            and data.mean_period_s - 2 * data.sd_period_s >= MIN_PERIOD_S):
        raise StoreError(f"{src}: motion periods must satisfy mean - 2*sd >= {MIN_PERIOD_S} s, sd >= 0 "
                         f"(got {data.mean_period_s}, {data.sd_period_s})")
    if matrices:
        for p, mat in enumerate(data.dose_influence):
            _validate_matrix(p, mat, vi.size, n, src)


def _validate_matrix(phase: int, mat, n_vox: int, n_spots: int, src: str) -> None:
    """Shape, finiteness and sign of one phase's dose matrix (:class:`StoreError` otherwise)."""
    if not sp.issparse(mat) and not isinstance(mat, np.ndarray):
        raise StoreError(f"{src}: dose matrix of phase {phase} is not a matrix ({type(mat).__name__})")
    if mat.shape != (n_vox, n_spots):
        raise StoreError(f"{src}: dose matrix of phase {phase} has shape {mat.shape}, expected "
                         f"(voxels, spots) = ({n_vox}, {n_spots})")
    d = sp.csc_array(mat).data
    if not np.all(np.isfinite(d)):
        raise StoreError(f"{src}: dose matrix of phase {phase} has NaN/Inf entries")
    if np.any(d < 0):
        raise StoreError(f"{src}: dose matrix of phase {phase} has negative entries")
