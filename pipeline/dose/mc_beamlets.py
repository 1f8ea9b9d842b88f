"""MCsquare's beamlets as ipao's matrix columns: its sparse beamlet file, the pull-back to the
reference phase, and one work unit (phase, field, batch of spots) run and cached.

MCsquare's sparse beamlet file (``Outputs/Sparse_Dose.txt`` + ``.bin``,
:func:`read_sparse_header`, :func:`read_sparse_beamlets`; learnt from the strings of the
binary and from the reader of opentps-core 2.0.0, and checked against ``Dose.mhd`` of the same
spot): the header is ``key = value`` lines (``NbrSpots``, ``ImageSize`` nx ny nz,
``VoxelSpacing`` mm, ``SimulationMode = Beamlet``, ``BinaryFile``); the binary is, per spot,
five little-endian 4-byte words (uint32 number of non-zero voxels, uint32 beam id, uint32 layer
id, float32 spot x, y in mm), then runs of (uint32 count, uint32 first voxel index, count
float32 values) until the spot's count is reached. A voxel index is MCsquare's storage order
(x fastest, x reversed against ipao's, :func:`.mcsquare_io.to_mcsquare`), a value eV/g per
primary (as ``Dose.mhd``; in beamlet mode every spot gets ``Num_Primaries`` primaries).

A unit (:class:`UnitJob`, picklable, so a Dask worker runs it from itself alone) is one
MCsquare beamlet run (``Beamlet_Mode``, sparse output at threshold 0, :func:`beamlet_config`)
of the spots of one field (with its range shifter, MCsquare's own water slab,
:class:`.mcsquare_io.RangeShifterSlab`) on one phase's CT; :func:`run_unit` scales it to Gy
per MU (the open beam's protons per MU: MCsquare loses the slab's share itself), pulls it
back (:func:`trilinear_matrix`), drops entries below the relative cut-off of each spot's maximum
(:func:`cut_columns`) and caches the result by a hash of everything it depends on
(:func:`unit_key`). :func:`noise_estimate` is the per-voxel relative noise of two independent
runs. Used by :mod:`.mc_spot_data`.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import scipy.sparse as sp

from ..core.errors import IpaoError

#: version of the unit cache's content (changes invalidate old entries)
_CACHE_TAG = b"ipao-mc-beamlets-v1"


class SparseFormatError(IpaoError):
    """An MCsquare sparse beamlet file is not what MCsquare writes."""


# --------------------------------------------------------------------------- the sparse format
def read_sparse_header(path: str | Path) -> dict:
    """The header of an MCsquare sparse file (``Sparse_Dose.txt``): ``n_spots``, ``shape``
    (nx, ny, nz), ``spacing_mm``, ``mode`` (the ``SimulationMode`` lines), ``binary`` (path)."""
    path = Path(path)
    try:
        lines = path.read_text().splitlines()
    except OSError as exc:
        raise SparseFormatError(f"{path}: {exc.strerror}") from None
    out: dict = {"mode": []}
    for line in lines:
        if line.startswith("#") or "=" not in line:
            continue
        k, v = (s.strip() for s in line.split("=", 1))
        try:
            if k == "NbrSpots":
                out["n_spots"] = int(v)
            elif k == "ImageSize":
                out["shape"] = tuple(int(x) for x in v.split())
            elif k == "VoxelSpacing":
                out["spacing_mm"] = tuple(float(x) for x in v.split())
            elif k == "SimulationMode":
                out["mode"].append(v)
            elif k == "BinaryFile":
                out["binary"] = path.parent / v
        except ValueError:
            raise SparseFormatError(f"{path}: bad {k} value {v!r}") from None
    missing = [k for k in ("n_spots", "shape", "binary") if k not in out]
    if missing or len(out["shape"]) != 3:
        raise SparseFormatError(f"{path}: not an MCsquare sparse header (missing "
                                f"{', '.join(missing) or 'a 3-value ImageSize'})")
    return out


def parse_sparse_beamlets(raw: bytes, n_spots: int, shape: tuple[int, int, int]
                          ) -> tuple[sp.csc_array, np.ndarray]:
    """The beamlets of a sparse binary (module docstring) as a CSC matrix (grid voxels in
    ipao's flat C order, x ipao's, x spots) of float32 eV/g per primary, and the spots'
    header words (n_spots, 5): non-zeros, beam id, layer id (as floats) and x, y mm."""
    nx, ny, nz = (int(n) for n in shape)
    n_vox = nx * ny * nz
    if len(raw) % 4:
        raise SparseFormatError(f"sparse beamlets: {len(raw)} bytes is not a whole number of words")
    words = np.frombuffer(raw, dtype="<u4")
    floats = words.view("<f4")
    pos, total = 0, words.size
    indptr = np.zeros(n_spots + 1, np.int64)
    rows_parts, val_parts = [], []
    heads = np.zeros((n_spots, 5), np.float64)
    for s in range(n_spots):
        if pos + 5 > total:
            raise SparseFormatError(f"sparse beamlets: the file ends in spot {s} of {n_spots}")
        nnz = int(words[pos])
        heads[s] = (nnz, words[pos + 1], words[pos + 2], floats[pos + 3], floats[pos + 4])
        pos += 5
        got = 0
        starts, counts = [], []
        while got < nnz:
            if pos + 2 > total:
                raise SparseFormatError(f"sparse beamlets: the file ends in spot {s}'s values")
            n, first = int(words[pos]), int(words[pos + 1])
            if n == 0 or pos + 2 + n > total or first + n > n_vox:
                raise SparseFormatError(f"sparse beamlets: spot {s} has a run of {n} values at "
                                        f"voxel {first} outside the {n_vox}-voxel grid or file")
            starts.append((first, pos + 2))
            counts.append(n)
            pos += 2 + n
            got += n
        if got != nnz:
            raise SparseFormatError(f"sparse beamlets: spot {s} has {got} values, its header {nnz}")
        if counts:
            c = np.asarray(counts, np.int64)
            first = np.asarray([a for a, _ in starts], np.int64)
            at = np.asarray([b for _, b in starts], np.int64)
            offs = np.arange(int(c.sum())) - np.repeat(np.cumsum(c) - c, c)
            rows_parts.append(np.repeat(first, c) + offs)
            val_parts.append(floats[np.repeat(at, c) + offs])
        indptr[s + 1] = indptr[s] + got
    if pos != total:
        raise SparseFormatError(f"sparse beamlets: {total - pos} words after the last of "
                                f"{n_spots} spots")
    mc_flat = np.concatenate(rows_parts) if rows_parts else np.zeros(0, np.int64)
    vals = np.concatenate(val_parts).astype(np.float32) if val_parts else np.zeros(0, np.float32)
    # MCsquare's storage: index = i_s + nx (j + ny k), its i_s = nx - 1 - ipao's i
    i_s = mc_flat % nx
    j = (mc_flat // nx) % ny
    k = mc_flat // (nx * ny)
    flat = ((nx - 1 - i_s) * ny + j) * nz + k
    mat = sp.csc_array((vals, flat, indptr), shape=(n_vox, n_spots))
    mat.sort_indices()
    return mat, heads


def read_sparse_beamlets(header_path: str | Path) -> tuple[sp.csc_array, dict]:
    """An MCsquare sparse beamlet file (header + binary) as :func:`parse_sparse_beamlets`'s
    matrix, with the header."""
    head = read_sparse_header(header_path)
    if head["mode"] and "Beamlet" not in head["mode"]:
        raise SparseFormatError(f"{header_path}: SimulationMode {head['mode']}, not Beamlet")
    try:
        raw = Path(head["binary"]).read_bytes()
    except OSError as exc:
        raise SparseFormatError(f"{head['binary']}: {exc.strerror}") from None
    mat, heads = parse_sparse_beamlets(raw, head["n_spots"], head["shape"])
    head["spots"] = heads
    return mat, head


def write_sparse_beamlets(path: str | Path, columns: list[tuple[np.ndarray, np.ndarray]],
                          shape: tuple[int, int, int], spacing_mm: float = 3.0) -> Path:
    """Write a sparse beamlet file as MCsquare does (for tests): ``columns`` are (storage flat
    indices, values) per spot; consecutive indices form one run. Returns the header path."""
    path = Path(path)
    out = bytearray()
    for s, (idx, val) in enumerate(columns):
        idx = np.asarray(idx, np.int64)
        val = np.asarray(val, np.float32)
        out += np.array([idx.size, 1, s + 1], "<u4").tobytes() + np.array([0, 0], "<f4").tobytes()
        if idx.size:
            breaks = np.flatnonzero(np.diff(idx) != 1) + 1
            for a, b in zip(np.r_[0, breaks], np.r_[breaks, idx.size], strict=True):
                out += np.array([b - a, idx[a]], "<u4").tobytes() + val[a:b].astype("<f4").tobytes()
    binary = path.with_suffix(".bin")
    binary.write_bytes(bytes(out))
    path.write_text("# MCsquare sparse matrix format\nSimulationMode = Beamlet\n"
                    f"NbrSpots = {len(columns)}\nImageSize = {shape[0]} {shape[1]} {shape[2]}\n"
                    f"VoxelSpacing = {spacing_mm:f} {spacing_mm:f} {spacing_mm:f}\n"
                    f"BinaryFile = {binary.name}\n")
    return path


# --------------------------------------------------------------------------- pull-back
def trilinear_matrix(grid, points_cm: np.ndarray) -> sp.csr_array:
    """The (n_points, grid voxels) matrix of trilinear interpolation at ``points_cm`` between
    voxel centres: the rule of :func:`ipao.evaluate.dose_comparison.sample_trilinear` (the
    outer half voxel takes the nearest centre's value, 0 beyond the grid)."""
    shape = np.asarray(grid.shape, np.int64)
    idx = grid.to_index_coords(np.asarray(points_cm, float).reshape(-1, 3))
    n = idx.shape[0]
    beyond = np.any((idx < -0.5) | (idx > shape - 0.5), axis=1)
    c = np.clip(idx, 0.0, shape - 1.0)
    lo = np.minimum(np.floor(c).astype(np.int64), np.maximum(shape - 2, 0))
    t = c - lo
    rows, cols, vals = [], [], []
    for dx in (0, 1):
        for dy in (0, 1):
            for dz in (0, 1):
                ii = np.minimum(lo + np.array([dx, dy, dz]), shape - 1)
                w = (np.where(dx, t[:, 0], 1 - t[:, 0]) * np.where(dy, t[:, 1], 1 - t[:, 1])
                     * np.where(dz, t[:, 2], 1 - t[:, 2]))
                w = np.where(beyond, 0.0, w)
                rows.append(np.arange(n))
                cols.append((ii[:, 0] * shape[1] + ii[:, 1]) * shape[2] + ii[:, 2])
                vals.append(w)
    r, cc, v = np.concatenate(rows), np.concatenate(cols), np.concatenate(vals)
    keep = v > 0
    mat = sp.csr_array((v[keep], (r[keep], cc[keep])), shape=(n, int(np.prod(shape))))
    mat.sum_duplicates()
    return mat


def cut_columns(mat, rel_cutoff: float) -> sp.csc_array:
    """``mat`` (CSC) without the entries below ``rel_cutoff`` of their column's largest one,
    float32, indices sorted."""
    m = sp.csc_array(mat)
    m.sum_duplicates()
    col = np.repeat(np.arange(m.shape[1]), np.diff(m.indptr))
    peak = np.zeros(m.shape[1])
    if m.nnz:
        np.maximum.at(peak, col, m.data)
    keep = (m.data > 0) & (m.data >= rel_cutoff * peak[col])
    out = sp.csc_array((m.data[keep].astype(np.float32), (m.indices[keep], col[keep])),
                       shape=m.shape)
    out.sort_indices()
    return out


# --------------------------------------------------------------------------- seeds, config
def unit_seed(seed: int, phase: int, field_index: int, batch: int, kind: int = 0) -> int:
    """MCsquare's ``RNG_Seed`` of one unit: a fixed function of the command's seed, the phase,
    the field, the batch and the kind (0: the data, 1 and 2: the noise estimate's two runs), in
    1 .. 2^31 - 2 (0 would seed from the clock)."""
    k = (((int(phase) * 16 + int(field_index)) * 4096 + int(batch)) * 4 + int(kind))
    return 1 + (int(seed) * 1_000_003 + 7919 * k) % 2_147_483_645


def beamlet_config(config: str) -> str:
    """An MCsquare ``config.txt`` (:func:`.mcsquare_io.config_text`) turned to beamlet mode:
    every spot simulated alone with ``Num_Primaries``, its dose as a sparse file (threshold 0:
    every voxel touched), no MetaImage, no batch uncertainty (beamlet mode has none)."""
    rep = {"Beamlet_Mode": "True", "Beamlet_Parallelization": "False",
           "Dose_MHD_Output": "False", "Dose_Sparse_Output": "True",
           "Compute_stat_uncertainty": "False"}
    out = []
    for line in config.splitlines():
        k = line.split("\t", 1)[0]
        out.append(f"{k}\t{rep[k]}" if k in rep else line)
    out.append("Dose_Sparse_Threshold\t0.0")
    return "\n".join(out) + "\n"


# --------------------------------------------------------------------------- one unit
@dataclass
class Unit:
    """One work unit: the spots (indices into the MC file's spot table) of one field, run in
    one MCsquare beamlet run on phase ``phase``'s CT."""

    phase: int
    field: int
    batch: int
    spots: np.ndarray
    seed: int
    kind: int = 0


@dataclass
class UnitJob:
    """Everything a unit needs, picklable (a Dask worker runs it from this alone)."""

    unit: Unit
    mcsquare_dir: str
    beam_model: object
    hu: np.ndarray              # the phase's CT numbers (ipao's axis order)
    calibration: object          # ScannerCalibration
    grid: object
    gantry_deg: float
    isocentre_cm: tuple
    energy_mev: np.ndarray
    y_cm: np.ndarray
    z_cm: np.ndarray
    primaries: int
    threads: int
    pull: sp.csr_array | None   # rows x grid voxels; None: keep the grid (noise estimate)
    rel_cutoff: float
    cache_dir: str
    range_shifter_wet_cm: float = 0.0       # the field's range shifter (0: none)
    range_shifter_distance_cm: float = 30.0


def _mc_engine(job: UnitJob):
    from .mcsquare import McsquareCT, McsquareEngine, find_mcsquare
    from .mcsquare_io import McField

    install = find_mcsquare(job.mcsquare_dir)
    eng = McsquareEngine(install, job.beam_model, threads=job.threads, cache_dir=None)
    ct = McsquareCT(name=f"phase{job.unit.phase}", hu=job.hu, calibration=job.calibration,
                    grid=job.grid)
    fld = McField(float(job.gantry_deg), tuple(job.isocentre_cm), np.asarray(job.energy_mev),
                  np.asarray(job.y_cm), np.asarray(job.z_cm), np.ones(len(job.energy_mev)),
                  float(job.range_shifter_wet_cm), float(job.range_shifter_distance_cm))
    files = eng.inputs(ct, [fld], int(job.primaries), int(job.unit.seed))
    files["config.txt"] = beamlet_config(files["config.txt"])
    return eng, ct, files


def _pull_digest(pull) -> str:
    if pull is None:
        return "grid"
    h = hashlib.sha256()
    for a in (pull.indptr, pull.indices, pull.data):
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()


def unit_key(job: UnitJob, pull_digest: str | None = None) -> str:
    """The unit's cache key: MCsquare's inputs (as :meth:`McsquareEngine.key`, threads left
    out), the pull-back matrix and the cut-off."""
    eng, ct, files = _mc_engine(job)
    h = hashlib.sha256(_CACHE_TAG)
    h.update(eng.key(ct, files).encode())
    h.update((pull_digest or _pull_digest(job.pull)).encode())
    h.update(f"{float(job.rel_cutoff):.9g}".encode())
    return h.hexdigest()


def unit_cache_file(cache_dir: str | Path, key: str) -> Path:
    return Path(cache_dir) / "beamlets" / key[:2] / f"{key}.npz"


def load_unit(path: Path) -> tuple[sp.csc_array, dict] | None:
    """A cached unit (matrix, meta), or None when absent or unreadable."""
    if not path.is_file():
        return None
    try:
        with np.load(path) as z:
            mat = sp.csc_array((z["data"], z["indices"], z["indptr"]), shape=tuple(z["shape"]))
            meta = json.loads(str(z["meta"]))
        return mat, meta
    except (OSError, KeyError, ValueError):
        return None


def run_unit(job: UnitJob, key: str | None = None) -> dict:
    """Run one unit with MCsquare (unless cached) and cache its matrix: Gy per MU, the pulled-
    back rows (or the grid, ``pull`` None) x the unit's spots, cut. Returns the unit's meta."""
    from ..core.atomic import atomic_output
    from .mcsquare import EV_PER_G_TO_GY, McsquareFailed

    key = key or unit_key(job)
    cache = unit_cache_file(job.cache_dir, key)
    hit = load_unit(cache)
    if hit is not None:
        return {**hit[1], "cached": True}
    eng, ct, files = _mc_engine(job)
    try:
        with eng.run_in_scratch(ct, files, "Sparse_Dose.txt") as (_, seconds, outputs):
            raw, head = read_sparse_beamlets(outputs / "Sparse_Dose.txt")
    except McsquareFailed as exc:
        raise McsquareFailed(f"unit phase {job.unit.phase} field {job.unit.field} batch "
                             f"{job.unit.batch}: {exc}") from None
    finally:
        eng.close()
    if head["n_spots"] != len(job.energy_mev) or tuple(head["shape"]) != tuple(job.grid.shape):
        raise SparseFormatError(f"MCsquare wrote {head['n_spots']} beamlets on {head['shape']} "
                                f"for {len(job.energy_mev)} spots on {tuple(job.grid.shape)}")
    scale = np.asarray(eng.beam_model.protons_per_mu_at(np.asarray(job.energy_mev)), float) \
        * EV_PER_G_TO_GY
    raw = sp.csc_array(raw.astype(np.float64) @ sp.diags_array(scale))
    mat = raw if job.pull is None else sp.csc_array(job.pull @ raw)
    mat = cut_columns(mat, job.rel_cutoff) if job.pull is not None else sp.csc_array(
        mat, dtype=np.float32)
    meta = {"phase": job.unit.phase, "field": job.unit.field, "batch": job.unit.batch,
            "kind": job.unit.kind, "seed": int(job.unit.seed), "primaries": int(job.primaries),
            "n_spots": int(len(job.energy_mev)), "seconds": seconds, "threads": int(job.threads),
            "mcsquare": eng.install.version, "binary": eng.install.binary.name,
            "grid_nnz": int(raw.nnz)}
    with atomic_output(cache, "wb") as fh:
        np.savez(fh, data=mat.data.astype(np.float32), indices=mat.indices.astype(np.int32),
                 indptr=mat.indptr.astype(np.int64), shape=np.asarray(mat.shape, np.int64),
                 meta=np.array(json.dumps(meta)))
    return {**meta, "cached": False}


def run_unit_task(args: tuple[UnitJob, str]) -> dict:
    """:func:`run_unit` for an executor (a Dask worker): ``(job, key)``."""
    job, key = args
    return run_unit(job, key)


# --------------------------------------------------------------------------- noise
def noise_estimate(a: sp.csc_array, b: sp.csc_array) -> list[float]:
    """Per spot: the relative standard deviation of one run's dose in the voxels above half
    the spot's maximum, from two independent runs ``a``, ``b`` (grid x spots):
    ``std(a - b) / sqrt(2) / mean((a + b) / 2)`` over the voxels where ``(a + b) / 2`` is at
    least half its maximum."""
    out = []
    for s in range(a.shape[1]):
        da = a[:, [s]].toarray().ravel()
        db = b[:, [s]].toarray().ravel()
        m = 0.5 * (da + db)
        if not m.max() > 0:
            out.append(float("nan"))
            continue
        sel = m >= 0.5 * m.max()
        out.append(float(np.std(da[sel] - db[sel]) / np.sqrt(2.0) / np.mean(m[sel])))
    return out


