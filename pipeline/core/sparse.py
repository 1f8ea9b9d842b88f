"""A CSC array over existing buffers, without scipy's copy of small views.

scipy's compressed-array constructor calls ``prune``, which copies ``data`` and ``indices``
when they are views of an array more than twice their size. A phase's matrix is a tenth of
the buffer that holds all phases (:func:`ipao.core.store.read_spot_data`), so every phase was
copied: the spot file then sat in memory twice (P114: 4.1 GB more per process).
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp


def csc_view(data: np.ndarray, indices: np.ndarray, indptr: np.ndarray,
             shape: tuple[int, int]) -> sp.csc_array:
    """A ``shape`` CSC array whose ``data`` and ``indices`` are the given arrays (not copies).

    Parameters
    ----------
    data : (nnz,) array
    indices : (nnz,) int32 or int64 array
    indptr : (shape[1] + 1,) int array, converted to the dtype of ``indices`` (scipy needs one
        index dtype; converting the short pointer array costs nothing)
    shape : (n_rows, n_cols)
    """
    if data.ndim != 1 or indices.shape != data.shape or indptr.ndim != 1 \
            or indptr.size != shape[1] + 1 or (indptr.size and int(indptr[-1]) != data.size):
        raise ValueError("data, indices and indptr do not describe a CSC array of this shape")
    out = sp.csc_array(tuple(int(n) for n in shape), dtype=data.dtype)
    out.indptr = np.asarray(indptr, dtype=indices.dtype)
    out.indices = indices
    out.data = data
    return out
