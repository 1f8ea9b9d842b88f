"""Phase-mixed products with the dose-influence matrices.

The hot operation of the whole study is the 4D dose ``d = sum_k p_k^{s_k} x_k`` (spot k delivered
in phase s_k) and its transpose ``g_k = p_k^{s_k} . r``. Building a mixed matrix per scenario would
copy every nonzero; multiplying every phase's matrix by a masked weight vector would pass over all
phases' nonzeros. Instead the phases' CSC arrays are stacked once into one CSC array whose column
``s * n_spots + k`` is spot k in phase s, and numba kernels visit only the selected columns:
one pass over the nonzeros actually used, float32 storage, float64 accumulation.

numba is a dependency for exactly this: scipy.sparse upcasts a float32 matrix to float64 (a full
copy) when multiplied by a float64 vector, and has no "one column per spot from a chosen phase"
product.
"""

from __future__ import annotations

import numba
import numpy as np
import scipy.sparse as sp

from ..core.sparse import csc_view


@numba.njit(cache=True, nogil=True)
def _accumulate(data, indices, indptr, cols, x, out):
    for i in range(cols.size):
        c = cols[i]
        xi = np.float64(x[i])
        if xi == 0.0:
            continue
        for j in range(indptr[c], indptr[c + 1]):
            out[indices[j]] += np.float64(data[j]) * xi


@numba.njit(cache=True, nogil=True)
def _project(data, indices, indptr, cols, r, out):
    for i in range(cols.size):
        c = cols[i]
        acc = 0.0
        for j in range(indptr[c], indptr[c + 1]):
            acc += np.float64(data[j]) * r[indices[j]]
        out[i] = acc


def _end_to_end(arrays: list[np.ndarray]) -> np.ndarray | None:
    """One array over ``arrays`` when they lie end to end in one buffer (else ``None``).

    :func:`ipao.core.store.read_spot_data` reads every phase into one buffer; a stack over
    such matrices is then a view instead of a second copy of the whole file.
    """
    first = arrays[0]
    base = first if first.base is None else first.base
    if not isinstance(base, np.ndarray) or base.ndim != 1 or base.dtype != first.dtype \
            or not base.flags.c_contiguous:
        return None
    start = first.__array_interface__["data"][0]
    pos = start
    for a in arrays:
        if a.dtype != first.dtype or not a.flags.c_contiguous or a.ndim != 1 \
                or (a.size and a.__array_interface__["data"][0] != pos) \
                or (a.size and a.base is not base and a is not base):
            return None
        pos += a.nbytes
    offset = (start - base.__array_interface__["data"][0]) // base.itemsize
    total = (pos - start) // base.itemsize
    if offset < 0 or offset + total > base.size:
        return None
    return base[offset:offset + total]


def _stacked(arrays: list[np.ndarray], dtype) -> np.ndarray:
    """``arrays`` as one ``dtype`` array: a view when they already lie end to end, else a copy."""
    if all(a.dtype == dtype for a in arrays):
        view = _end_to_end(arrays)
        if view is not None:
            return view
    return np.concatenate([a.astype(dtype, copy=False) for a in arrays])


class PhaseStack:
    """All phases' dose-influence matrices stacked column-wise (one CSC, float32).

    Parameters
    ----------
    matrices : list of sparse arrays, each (n_vox, n_spots), Gy/MU
        One per phase, already mapped to the reference phase. When their data and row indices
        lie end to end in one float32 and one int32 buffer (as
        :func:`ipao.core.store.read_spot_data` reads them), the stack shares that memory.

    Attributes
    ----------
    data : (nnz,) float32; indices : (nnz,) int32; indptr : (n_phases * n_grid + 1,) int64
        The stored CSC arrays. For a stack made by :meth:`restricted` they are the parent's
        (column ``s * n_spots + k`` is then found through a column map; use :meth:`columns`).
    """

    def __init__(self, matrices: list):
        # CSC input is used as it is: scipy's constructor would copy views of a larger buffer
        mats = [m if sp.issparse(m) and m.format == "csc" else sp.csc_array(m) for m in matrices]
        if not mats:
            raise ValueError("no dose-influence matrices")
        self.n_vox, self.n_spots = mats[0].shape
        self.n_phases = len(mats)
        for m in mats:
            if m.shape != (self.n_vox, self.n_spots):
                raise ValueError("all phases' matrices must have the same shape")
            if not m.has_sorted_indices:
                m.sort_indices()
        self.data = _stacked([m.data for m in mats], np.float32)
        self.indices = _stacked([m.indices for m in mats], np.int32)
        nnz = np.cumsum([0] + [m.nnz for m in mats])
        self.indptr = np.concatenate(
            [mats[0].indptr[:1].astype(np.int64)]
            + [m.indptr[1:].astype(np.int64) + nnz[p] for p, m in enumerate(mats)])
        self._colmap: np.ndarray | None = None

    def restricted(self, spots: np.ndarray) -> PhaseStack:
        """The stack of the spots ``spots`` only, sharing this stack's memory (no copy).

        Parameters
        ----------
        spots : (m,) int
            Indices of the kept spots (a filtered plan's spot set, docs/method.md §7.1.1).

        Returns
        -------
        PhaseStack with n_spots = m, whose spot j is this stack's spot ``spots[j]``. Products
        visit the same stored columns as this stack would, so every dose and projection is
        bit-identical to one made from copied columns; P114 saves 3.3 GB.
        """
        spots = np.asarray(spots, dtype=np.int64)
        if spots.ndim != 1 or (spots.size and (spots.min() < 0 or spots.max() >= self.n_spots)):
            raise ValueError("spots must be a 1-D array of indices into the stack's spots")
        out = object.__new__(PhaseStack)
        out.n_vox, out.n_spots, out.n_phases = self.n_vox, int(spots.size), self.n_phases
        out.data, out.indices, out.indptr = self.data, self.indices, self.indptr
        out._colmap = self.columns(np.tile(spots, self.n_phases),
                                   np.repeat(np.arange(self.n_phases), spots.size))
        return out

    def row_restricted(self, rows: np.ndarray) -> PhaseStack:
        """A compact stack of every (spot, phase) column on the rows ``rows`` only.

        Parameters
        ----------
        rows : (r,) int, sorted, unique
            Rows kept; row ``rows[i]`` becomes row i.

        Returns
        -------
        PhaseStack with n_vox = r, the same spots and phases; its entries are this stack's, in
        the same order, in one new float32 and one int32 buffer (no per-phase matrices and no
        second concatenated copy: the robust rows of IPRO, built once per optimize run, cost
        P114's optimize more than a gigabyte above the stack while they were).
        """
        rows = np.asarray(rows, dtype=np.int64)
        if rows.ndim != 1 or (rows.size and (rows[0] < 0 or rows[-1] >= self.n_vox
                                             or np.any(np.diff(rows) <= 0))):
            raise ValueError("rows must be sorted, unique indices into the stack's rows")
        rowmap = np.full(self.n_vox, -1, dtype=np.int32)
        rowmap[rows] = np.arange(rows.size, dtype=np.int32)
        cols = self._colmap if self._colmap is not None else np.arange(self.indptr.size - 1)
        data, indices, indptr = _rows_of_columns(self.data, self.indices, self.indptr,
                                                 np.ascontiguousarray(cols, dtype=np.int64), rowmap)
        out = object.__new__(PhaseStack)
        out.n_vox, out.n_spots, out.n_phases = int(rows.size), self.n_spots, self.n_phases
        out.data, out.indices, out.indptr = data, indices, indptr
        out._colmap = None
        return out

    @property
    def is_compact(self) -> bool:
        """True when column ``s * n_spots + k`` of ``indptr`` is spot k in phase s (no map)."""
        return self._colmap is None

    def phase_matrix(self, phase: int) -> sp.csc_array:
        """The matrix of one phase as a scipy CSC array (float32), sharing this stack's memory
        (a copy of the columns for a :meth:`restricted` stack)."""
        if not self.is_compact:
            cols = self._colmap[phase * self.n_spots:(phase + 1) * self.n_spots]
            idx, ptr = _gather_ranges(self.indptr[cols], self.indptr[cols + 1])
            return sp.csc_array((self.data[idx], self.indices[idx], ptr),
                                shape=(self.n_vox, self.n_spots))
        a, b = phase * self.n_spots, (phase + 1) * self.n_spots
        ptr = self.indptr[a:b + 1]
        lo, hi = int(ptr[0]), int(ptr[-1])
        return csc_view(self.data[lo:hi], self.indices[lo:hi], ptr - lo,
                        (self.n_vox, self.n_spots))

    @property
    def nnz(self) -> int:
        if not self.is_compact:
            return int(np.sum(self.indptr[self._colmap + 1] - self.indptr[self._colmap]))
        return int(self.data.size)

    def columns(self, spots: np.ndarray, phases: np.ndarray) -> np.ndarray:
        """Stored column index of each (spot, phase) pair, (len(spots),) int64."""
        cols = (np.asarray(phases, dtype=np.int64) * self.n_spots
                + np.asarray(spots, dtype=np.int64))
        return cols if self._colmap is None else self._colmap[cols]

    def dose(self, phases: np.ndarray, weights: np.ndarray, spots: np.ndarray | None = None,
             out: np.ndarray | None = None) -> np.ndarray:
        """``out += sum_i p_{spots_i}^{phases_i} weights_i``; returns the (n_vox,) float64 dose, Gy.

        ``spots`` defaults to all spots (then ``phases`` and ``weights`` have length n_spots).
        ``phases`` may be a scalar (every spot in that phase).
        """
        weights = np.ascontiguousarray(weights, dtype=np.float64)
        if spots is None:
            spots = np.arange(weights.size)
        phases = np.broadcast_to(np.asarray(phases, dtype=np.int64), np.shape(spots))
        if out is None:
            out = np.zeros(self.n_vox)
        _accumulate(self.data, self.indices, self.indptr, self.columns(spots, phases), weights, out)
        return out

    def project(self, phases: np.ndarray, residual: np.ndarray,
                spots: np.ndarray | None = None) -> np.ndarray:
        """``g_i = p_{spots_i}^{phases_i} . residual``, shape (len(spots),), float64."""
        residual = np.ascontiguousarray(residual, dtype=np.float64)
        if spots is None:
            spots = np.arange(self.n_spots)
        phases = np.broadcast_to(np.asarray(phases, dtype=np.int64), np.shape(spots))
        out = np.empty(np.size(spots))
        _project(self.data, self.indices, self.indptr, self.columns(spots, phases), residual, out)
        return out

    def submatrix(self, spots: np.ndarray, phases: np.ndarray) -> sp.csc_array:
        """The selected columns as a float64 CSC array (n_vox, len(spots)) — for small problems."""
        cols = self.columns(spots, np.broadcast_to(np.asarray(phases), np.shape(spots)))
        idx, ptr = _gather_ranges(self.indptr[cols], self.indptr[cols + 1])
        return sp.csc_array((self.data[idx].astype(np.float64), self.indices[idx], ptr),
                            shape=(self.n_vox, cols.size))


@numba.njit(cache=True, nogil=True)
def _rows_of_columns(data, indices, indptr, cols, rowmap):
    """Columns ``cols`` (in that order) with only the entries whose row has ``rowmap >= 0``,
    relabelled to ``rowmap``: CSC arrays ``(data, indices, indptr)`` in two passes (count, fill)."""
    n = cols.size
    indptr_out = np.empty(n + 1, dtype=np.int64)
    indptr_out[0] = 0
    for i in range(n):
        c = cols[i]
        k = 0
        for p in range(indptr[c], indptr[c + 1]):
            if rowmap[indices[p]] >= 0:
                k += 1
        indptr_out[i + 1] = indptr_out[i] + k
    data_out = np.empty(indptr_out[n], dtype=np.float32)
    indices_out = np.empty(indptr_out[n], dtype=np.int32)
    for i in range(n):
        c = cols[i]
        q = indptr_out[i]
        for p in range(indptr[c], indptr[c + 1]):
            r = rowmap[indices[p]]
            if r >= 0:
                data_out[q] = data[p]
                indices_out[q] = r
                q += 1
    return data_out, indices_out, indptr_out


def _gather_ranges(starts: np.ndarray, stops: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Positions ``starts[i]:stops[i]`` concatenated, and the CSC pointer of those runs."""
    lengths = np.asarray(stops, dtype=np.int64) - np.asarray(starts, dtype=np.int64)
    ptr = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
    if not lengths.size or ptr[-1] == 0:
        return np.zeros(0, dtype=np.int64), ptr
    # position j of run i is starts[i] + (j - ptr[i])
    idx = np.arange(ptr[-1], dtype=np.int64) + np.repeat(np.asarray(starts, np.int64) - ptr[:-1],
                                                         lengths)
    return idx, ptr


#: Nonzeros per row block of :func:`_layer_csr`'s fill pass: a block's output (8 bytes per
#: nonzero) stays in L2. Without blocks the fill wrote every nonzero to a random place of the
#: whole output, about 10 ns per nonzero on P114 against 1.6 ns for the counting pass; with
#: blocks of this size a 168-spot P114 layer's extraction takes 7.0 instead of 8.3 ms (AMD EPYC,
#: 512 KiB L2; sizes 1024-65536 were not better; results/profile.md section 8).
LAYER_FILL_BLOCK = 4096


@numba.njit(cache=True, nogil=True)
def _layer_csr(data, indices, indptr, cols, mark, block=LAYER_FILL_BLOCK):
    """The selected columns restricted to the rows they touch, in two passes, as CSR.

    ``mark`` is an (n_vox,) int32 scratch array, all zero on entry; only the touched entries are
    written, so apart from zeroing it a layer costs O(its nonzeros), not O(n_vox). Pass 1 counts
    the nonzeros of every touched row, pass 2 fills the CSR one block of rows at a time (about
    ``block`` nonzeros; each column's rows are sorted, so a cursor per column finds the block's
    part). Returns ``rows`` (touched rows, sorted) and the CSR arrays ``(rptr, ridx, rdata)`` of
    the (n_rows, m) matrix, float32 as stored; within a row the columns are in ascending order."""
    m = cols.size
    nnz = 0
    for i in range(m):
        c = cols[i]
        nnz += indptr[c + 1] - indptr[c]
    touched = np.empty(nnz, dtype=np.int64)
    n_rows = 0
    for i in range(m):
        c = cols[i]
        for p in range(indptr[c], indptr[c + 1]):
            v = indices[p]
            if mark[v] == 0:
                touched[n_rows] = v
                n_rows += 1
            mark[v] += 1
    rows = np.sort(touched[:n_rows])
    rptr = np.empty(n_rows + 1, dtype=np.int64)
    rptr[0] = 0
    for k in range(n_rows):
        rptr[k + 1] = rptr[k] + mark[rows[k]]
        mark[rows[k]] = k  # from here on: the local row index
    fill = rptr[:-1].copy()
    ridx = np.empty(nnz, dtype=np.int32)
    rdata = np.empty(nnz, dtype=np.float32)
    cursor = np.empty(m, dtype=np.int64)
    for i in range(m):
        cursor[i] = indptr[cols[i]]
    r0 = 0
    while r0 < n_rows:
        r1 = r0 + 1
        while r1 < n_rows and rptr[r1] - rptr[r0] < block:
            r1 += 1
        limit = rows[r1] if r1 < n_rows else rows[n_rows - 1] + 1  # first row past the block
        for i in range(m):
            p = cursor[i]
            end = indptr[cols[i] + 1]
            while p < end and indices[p] < limit:
                r = mark[indices[p]]
                q = fill[r]
                ridx[q] = i
                rdata[q] = data[p]
                fill[r] = q + 1
                p += 1
            cursor[i] = p
        r0 = r1
    return rows, rptr, ridx, rdata


def layer_matrix(stack: PhaseStack, spots: np.ndarray, phases: np.ndarray):
    """A stack's (spot, phase) columns on the rows they touch: ``rows, rptr, ridx, rdata``.

    See :func:`_layer_csr` (a fresh scratch map per call keeps this safe under threads). A
    :class:`ipao.dose.scenario_stack.ScenarioStack` gives its members' blocks end to end."""
    if not isinstance(stack, PhaseStack):
        return stack.layer_matrix(spots, phases)
    cols = stack.columns(spots, np.broadcast_to(np.asarray(phases), np.shape(spots)))
    mark = np.zeros(stack.n_vox, dtype=np.int32)
    return _layer_csr(stack.data, stack.indices, stack.indptr,
                      np.ascontiguousarray(cols, dtype=np.int64), mark)


def expected_stack(stack: PhaseStack, occupancy: np.ndarray) -> PhaseStack:
    """A one-phase stack of the phase-averaged matrix ``sum_s occupancy_s P^s`` (float32).

    Column k is spot k's expected dose-influence when its phase is unknown and each phase is as
    likely as the fraction of breathing time spent in it: the controller's belief about a spot
    far ahead (docs/method.md §7.5.1, the in-horizon expectation). Built once per stack and
    occupancy and kept on the stack (:meth:`PhaseStack` attribute ``_expected``): one pass over
    every phase's nonzeros, and about 1.3 phases' worth of memory (the union of the phases' rows).
    """
    if not isinstance(stack, PhaseStack):  # a ScenarioStack: every member's, rows end to end
        return stack.expected(occupancy)
    occupancy = np.asarray(occupancy, dtype=np.float64)
    key = occupancy.tobytes()
    cache = getattr(stack, "_expected", None)
    if cache is None:
        cache = stack._expected = {}
    if key not in cache:
        total = None
        for phase, share in enumerate(occupancy):
            if share > 0.0:
                term = stack.phase_matrix(phase).astype(np.float64) * share
                total = term if total is None else total + term
        total = sp.csc_array(total)
        total.sort_indices()
        cache.clear()  # one belief per stack: the last one asked for
        cache[key] = PhaseStack([sp.csc_array((total.data.astype(np.float32), total.indices,
                                               total.indptr), shape=total.shape)])
    return cache[key]

