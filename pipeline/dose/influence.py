"""Dose-influence matrix of one field: Gy per MU at given points for every spot.

Pencil-beam model (the approximation of matRad and most analytical planning systems): each
point takes the water-equivalent depth of its own ray (its radiological depth along the
parallel beam, :func:`ipao.dose.raytrace.wepl_at_points`) and its beam's-eye-view (BEV) lateral
offset ``(y, z)`` from the spot's central axis; the dose per MU of spot ``k`` at point ``i`` is

    D_ik = N_MU(E_k) * IDD_k(w_i) * exp(-r_ik^2 / (2 s^2)) / (2 pi s^2),
    s^2 = sigma_air(E_k)^2 + sigma_MCS(w_i, E_k)^2,

with ``N_MU`` protons per MU (beam model), ``IDD`` the laterally integrated depth dose per
proton (Gy·cm², :mod:`ipao.dose.bragg`), ``r`` the lateral distance, cm. Dose is dose to water.

Cut-off: for each spot, entries below ``rel_cutoff`` times that spot's largest entry are
dropped. Only points within the lateral radius ``s_max sqrt(2 ln(1/rel_cutoff))`` of the spot
axis are examined (``s_max`` the widest sigma of that energy over depth): beyond it the
Gaussian factor alone is below ``rel_cutoff`` of the on-axis value at the same depth, so this
search radius drops nothing the rule would keep as long as the spot's maximum entry is at least
the on-axis value at that depth (true for points sampling the beam axis densely). Points
deeper than the tabulated range (8 straggling sigmas past the CSDA range) get no dose.
``rel_cutoff = 0`` keeps every entry.

Implementation: the points are binned on a 2-D BEV grid; a numba kernel (parallel over spots)
visits the bins overlapping each spot's search square, in three passes (spot maximum, count,
fill), and sorts each column's row indices.

This is the engine ``pencil-v1``; ``engine="pencil-v2"`` (:mod:`ipao.dose.engine`) adds the
geometric Fermi–Eyges spread, the voxel mean and sub-beams (:mod:`ipao.dose.influence_v2`).
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np
import scipy.sparse as sp

from ..model.geometry import Grid, beam_lateral_axes
from .beam_model import BeamModel
from .engine import EngineOptions, engine_options
from .raytrace import wepl_at_points
from .tables import TABLE_STEP_CM, pencil_beam_table

#: Default relative cut-off. With it the kept entries hold >= 99.9 % of every spot's integral
#: dose (measured 99.93-99.94 % for 120-170 MeV spots in water); 1e-3 keeps only ~99.8 %
#: because the lateral tail is cut relative to the spot's global maximum, not the local
#: on-axis dose, and costs ~17 % fewer entries.
DEFAULT_REL_CUTOFF = 3e-4
#: Search radius standing for 'everywhere' when rel_cutoff = 0, cm.
_NO_CUTOFF_RADIUS_CM = 1e6


@nb.njit(cache=True, inline="always")
def _value(dy, dz, wepl, step, idd, sig2, nlen):
    x = wepl / step
    if x < 0.0 or x >= nlen - 1:
        return 0.0
    i = int(x)
    f = x - i
    dd = idd[i] + f * (idd[i + 1] - idd[i])
    if dd <= 0.0:
        return 0.0
    s2 = sig2[i] + f * (sig2[i + 1] - sig2[i])
    return dd * math.exp(-(dy * dy + dz * dz) / (2.0 * s2)) / (2.0 * math.pi * s2)


@nb.njit(cache=True, parallel=True)
def _spot_pass(
    pu,
    pw,
    wepl,
    order,
    cell_start,
    ncu,
    ncw,
    u0,
    w0,
    cell,
    sy,
    sz,
    se,
    radius,
    step,
    idd,
    sig2,
    nlen,
    nmu,
    rel_cutoff,
    mode,
    spot_max,
    counts,
    indptr,
    indices,
    data,
):
    """One pass over every spot's lateral neighbourhood (the three passes share the search).

    mode 0: fill ``spot_max``; mode 1: fill ``counts`` of entries >= rel_cutoff * spot_max;
    mode 2: write those entries into ``indices``/``data`` at ``indptr``, each column sorted.
    """
    nspot = sy.shape[0]
    for k in nb.prange(nspot):
        e = se[k]
        rad = radius[e]
        rad2 = rad * rad
        iu0 = max(int(math.floor((sy[k] - rad - u0) / cell)), 0)
        iu1 = min(int(math.floor((sy[k] + rad - u0) / cell)), ncu - 1)
        iw0 = max(int(math.floor((sz[k] - rad - w0) / cell)), 0)
        iw1 = min(int(math.floor((sz[k] + rad - w0) / cell)), ncw - 1)
        thr = rel_cutoff * spot_max[k]
        vmax = 0.0
        cnt = 0
        a = indptr[k]
        b = indptr[k + 1]
        pos = a
        for iu in range(iu0, iu1 + 1):
            for iw in range(iw0, iw1 + 1):
                c = iu * ncw + iw
                for m in range(cell_start[c], cell_start[c + 1]):
                    p = order[m]
                    dy = pu[p] - sy[k]
                    dz = pw[p] - sz[k]
                    if dy * dy + dz * dz > rad2:
                        continue
                    v = nmu[e] * _value(dy, dz, wepl[p], step, idd[e], sig2[e], nlen[e])
                    if mode == 0:
                        if v > vmax:
                            vmax = v
                    elif v > 0.0 and v >= thr:
                        if mode == 1:
                            cnt += 1
                        elif pos < b:
                            indices[pos] = p
                            data[pos] = v
                            pos += 1
        if mode == 0:
            spot_max[k] = vmax
        elif mode == 1:
            counts[k] = cnt
        elif b - a > 1:  # sort this column by row index
            perm = np.argsort(indices[a:b])
            rows = indices[a:b][perm].copy()
            vals = data[a:b][perm].copy()
            indices[a:b] = rows
            data[a:b] = vals


def field_dose_influence(
    rsp: np.ndarray | None,
    grid: Grid | None,
    gantry_deg: float,
    isocentre_cm,
    spot_y_cm,
    spot_z_cm,
    spot_energy_mev,
    points_cm,
    beam_model: BeamModel,
    rel_cutoff: float = DEFAULT_REL_CUTOFF,
    *,
    wepl_cm: np.ndarray | None = None,
    return_wepl: bool = False,
    engine: str | EngineOptions | None = None,
    rsp_scale: float = 1.0,
):
    """Dose per MU of every spot of one field at the given points.

    Parameters
    ----------
    rsp : ndarray, shape ``grid.shape``, or None
        Relative stopping power of the phase the dose is computed on. May be None when
        ``wepl_cm`` is given.
    grid : Grid or None
        Geometry of ``rsp`` (None allowed with ``wepl_cm``).
    gantry_deg : float
        Gantry angle of the field, degrees.
    isocentre_cm : array_like, shape (3,)
        Isocentre, cm (patient coordinates).
    spot_y_cm, spot_z_cm : array_like, shape (n_spots,)
        BEV positions of the spots' central axes relative to the isocentre, cm (y along
        ``u``, z along ``w`` of :func:`ipao.geometry.beam_lateral_axes`).
    spot_energy_mev : array_like, shape (n_spots,)
        Spot energies, MeV, within the beam model's table.
    points_cm : ndarray, shape (n_points, 3)
        Where dose is wanted (patient coordinates of this phase), cm.
    beam_model : BeamModel
        Machine data (spot size in air, energy spread, protons per MU).
    rel_cutoff : float
        Entries below ``rel_cutoff`` times the spot's maximum entry are dropped (module
        docstring); 0 keeps all. Default ``DEFAULT_REL_CUTOFF`` = 3e-4.
    wepl_cm : ndarray, shape (n_points,), optional
        Precomputed water-equivalent depths of the points for this field and phase, cm; when
        None they are ray-traced through ``rsp``.
    return_wepl : bool
        Also return the WEPL used.
    engine : str or EngineOptions, optional
        ``"pencil-v1"`` (this module's model) or ``"pencil-v2"`` (default,
        :data:`ipao.dose.engine.DEFAULT_ENGINE`); v2 needs ``rsp`` and ``grid``, so precomputed
        ``wepl_cm`` goes with ``engine="pencil-v1"``.
    rsp_scale : float
        A range error (:mod:`ipao.dose.uncertainty`): the stopping power is ``rsp * rsp_scale``
        along every ray, each material's scattering power (pencil-v2) that of ``rsp``. 1 (the
        default) leaves the computation exactly as without it.

    Returns
    -------
    scipy.sparse.csc_array, float32, shape (n_points, n_spots)
        Dose per MU, Gy/MU; row indices sorted within each column.
    ndarray, shape (n_points,)
        WEPL, cm (only if ``return_wepl``).
    """
    pts = np.asarray(points_cm, dtype=float).reshape(-1, 3)
    n_pts = len(pts)
    sy = np.asarray(spot_y_cm, dtype=np.float64).ravel()
    sz = np.asarray(spot_z_cm, dtype=np.float64).ravel()
    energies = np.asarray(spot_energy_mev, dtype=np.float64).ravel()
    n_spots = len(sy)
    if not (len(sz) == n_spots and len(energies) == n_spots):
        raise ValueError("spot_y_cm, spot_z_cm and spot_energy_mev must have equal lengths")
    if not rel_cutoff >= 0.0 or rel_cutoff >= 1.0:
        raise ValueError(f"rel_cutoff must be in [0, 1), got {rel_cutoff}")
    opts = engine_options(engine)
    rsp_scale = float(rsp_scale)
    if not (np.isfinite(rsp_scale) and 0.5 < rsp_scale < 2.0):
        raise ValueError(f"rsp_scale must be in (0.5, 2), got {rsp_scale}")
    if rsp_scale != 1.0 and wepl_cm is not None:
        raise ValueError("rsp_scale needs rsp, not a precomputed wepl_cm")
    if not opts.is_v1:
        if wepl_cm is not None or rsp is None or grid is None:
            raise ValueError(f"engine {opts.name} needs rsp and grid, not wepl_cm")
        from .influence_v2 import field_dose_influence_v2

        beam_model.check_energy(energies)
        return field_dose_influence_v2(rsp, grid, gantry_deg, isocentre_cm, sy, sz, energies,
                                       pts, beam_model, rel_cutoff, opts, return_wepl,
                                       rsp_scale=rsp_scale)
    if wepl_cm is None:
        if rsp is None or grid is None:
            raise ValueError("rsp and grid are needed when wepl_cm is not given")
        if rsp_scale != 1.0:
            rsp = np.asarray(rsp) * np.asarray(rsp_scale, dtype=np.asarray(rsp).dtype)
        wepl = wepl_at_points(rsp, grid, gantry_deg, pts)
    else:
        wepl = np.asarray(wepl_cm, dtype=np.float64).ravel()
        if len(wepl) != n_pts:
            raise ValueError(f"wepl_cm has {len(wepl)} entries for {n_pts} points")
    beam_model.check_energy(energies)
    if n_pts == 0 or n_spots == 0:
        mat = sp.csc_array((n_pts, n_spots), dtype=np.float32)
        return (mat, wepl) if return_wepl else mat

    # per-energy tables, stacked
    uniq, spot_e = np.unique(energies, return_inverse=True)
    tables = [pencil_beam_table(e, beam_model) for e in uniq]
    lmax = max(len(t.idd_gy_cm2) for t in tables)
    idd = np.zeros((len(uniq), lmax))
    sig2 = np.ones((len(uniq), lmax))
    nlen = np.zeros(len(uniq), dtype=np.int64)
    for j, t in enumerate(tables):
        n = len(t.idd_gy_cm2)
        idd[j, :n] = t.idd_gy_cm2
        sig2[j, :n] = t.sigma_air_cm**2 + t.sigma_mcs_cm**2
        nlen[j] = n
    nmu = np.asarray(beam_model.protons_per_mu_at(uniq), dtype=np.float64).reshape(-1)
    smax = np.sqrt(np.array([sig2[j, : nlen[j]].max() for j in range(len(uniq))]))
    if rel_cutoff > 0.0:
        radius = smax * math.sqrt(2.0 * math.log(1.0 / rel_cutoff)) + 1e-6
    else:
        radius = np.full(len(uniq), _NO_CUTOFF_RADIUS_CM)

    # BEV lateral coordinates of the points
    u, w = beam_lateral_axes(gantry_deg)
    rel = pts - np.asarray(isocentre_cm, dtype=float).reshape(1, 3)
    pu = rel @ u
    pw = rel @ w

    # 2-D binning of the points in BEV
    finite_rad = radius[radius < _NO_CUTOFF_RADIUS_CM]
    cell = float(max(0.25, 0.5 * finite_rad.min())) if finite_rad.size else 1.0
    u0 = float(pu.min())
    w0 = float(pw.min())
    ncu = int((pu.max() - u0) // cell) + 1
    ncw = int((pw.max() - w0) // cell) + 1
    cid = ((pu - u0) // cell).astype(np.int64) * ncw + ((pw - w0) // cell).astype(np.int64)
    order = np.argsort(cid, kind="stable").astype(np.int64)
    cell_start = np.searchsorted(cid[order], np.arange(ncu * ncw + 1)).astype(np.int64)

    args = (
        pu,
        pw,
        wepl,
        order,
        cell_start,
        ncu,
        ncw,
        u0,
        w0,
        cell,
        sy,
        sz,
        spot_e.astype(np.int64),
        radius,
        TABLE_STEP_CM,
        idd,
        sig2,
        nlen,
        nmu,
        float(rel_cutoff),
    )
    spot_max = np.zeros(n_spots)
    counts = np.zeros(n_spots, dtype=np.int64)
    indptr = np.zeros(n_spots + 1, dtype=np.int64)
    no_rows, no_data = np.empty(0, dtype=np.int64), np.empty(0)
    _spot_pass(*args, 0, spot_max, counts, indptr, no_rows, no_data)
    _spot_pass(*args, 1, spot_max, counts, indptr, no_rows, no_data)
    np.cumsum(counts, out=indptr[1:])
    nnz = int(indptr[-1])
    idx_dtype = np.int32 if max(nnz, n_pts) < 2**31 - 1 else np.int64
    indices = np.empty(nnz, dtype=np.int64)
    data = np.empty(nnz, dtype=np.float64)
    _spot_pass(*args, 2, spot_max, counts, indptr, indices, data)
    mat = sp.csc_array(
        (data.astype(np.float32), indices.astype(idx_dtype), indptr.astype(idx_dtype)),
        shape=(n_pts, n_spots),
    )
    mat.has_sorted_indices = True
    return (mat, wepl) if return_wepl else mat
