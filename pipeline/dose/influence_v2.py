"""Dose-influence matrix of one field with the engine ``pencil-v2`` (:mod:`ipao.dose.engine`).

The model of :mod:`ipao.dose.influence` (``pencil-v1``) with, as the options ask:

* **geometric Fermi–Eyges spread** (``geometric_mcs``): the lateral variance is v1's water
  ``sigma_MCS(w)^2`` plus the excess of the geometric, material-dependent Fermi–Eyges variance
  over it (:mod:`ipao.dose.fermi_eyges`), computed per energy layer on the field's lattice and
  interpolated to the points (0 in water);
* **voxel mean** (``voxel_mean``): the entry of a voxel is its mean dose: the depth dose
  averaged over a box of the voxel's water-equivalent depth extent ``b = h RSP`` (RSP at the
  voxel centre; ``(C(w + b/2) - C(w - b/2)) / b`` with ``C`` the cumulative depth dose, which
  conserves the integral over depth exactly), and ``h^2/12`` added to the lateral variance (a
  box of width ``h`` along each lateral axis, matched in variance);
* **sub-beams** (``sub_beams = n > 1``): spot ``k`` is a sum of ``n x n`` sub-pencils at BEV
  offsets ``s (x_i, x_j)`` with weights ``w_i w_j`` (probabilists' Gauss–Hermite nodes and
  weights, :func:`ipao.dose.engine.sub_beam_grid`), ``s^2 = f sigma_air^2``, each of width
  ``(1 - f) sigma_air^2`` in air. Sub-pencil ``j`` takes the WEPL and the lateral-spread excess
  of *its own axis* at the point's geometric depth along the beam, so the range near a lateral
  interface follows the material each sub-pencil crosses. The weights sum to 1 and the offsets'
  second moment is ``s^2``, so a spot's integral and its variance in air are those of the
  single beam; in water the sum differs from the single Gaussian only by the Gauss–Hermite
  error.

Cut-off and search radius as in v1, with the widest variance over depth including the excess
and the voxel term, plus the largest sub-beam offset. Spots are computed energy layer by energy
layer (one lattice-sized float32 array for the excess, the sub-beam axis profiles of that
layer's spots).
"""

from __future__ import annotations

import dataclasses
import math

import numba as nb
import numpy as np
import scipy.sparse as sp
from scipy.ndimage import map_coordinates

from ..model.geometry import Grid, beam_lateral_axes
from .beam_model import BeamModel
from .engine import EngineOptions, sub_beam_grid
from .fermi_eyges import _lin, mcs_excess_on_lattice
from .raytrace import beam_lattice, lattice_wepl
from .scatter import scatter_from_rsp
from .sub_pencils import FINE_EPS, FINE_GRID_RADIUS, fine_grid
from .tables import TABLE_STEP_CM, pencil_beam_table

_NO_CUTOFF_RADIUS_CM = 1e6


@nb.njit(cache=True, inline="always")
def _cum_at(x_cm, step, cum, nlen):
    x = x_cm / step
    if x <= 0.0:
        return 0.0
    if x >= nlen - 1:
        return cum[nlen - 1]
    i = int(x)
    f = x - i
    return cum[i] + f * (cum[i + 1] - cum[i])


@nb.njit(cache=True, inline="always")
def _depth_dose(w, b, step, idd, cum, nlen):
    if b <= 0.0:
        x = w / step
        if x < 0.0 or x >= nlen - 1:
            return 0.0
        i = int(x)
        f = x - i
        return idd[i] + f * (idd[i + 1] - idd[i])
    lo = w - 0.5 * b
    hi = w + 0.5 * b
    if hi <= 0.0 or lo >= step * (nlen - 1):
        return 0.0
    return (_cum_at(hi, step, cum, nlen) - _cum_at(lo, step, cum, nlen)) / b


@nb.njit(cache=True, parallel=True)
def _layer_pass(pu, pw, wepl, tq, dpt, box, order, cell_start, ncu, ncw, u0, w0, cell,
                sy, sz, offy, offz, wt, sub_s2, vox, use_prof, prof_w, prof_d,
                radius, step, idd, cum, smcs2, nlen, nmu, rel_cutoff, nidd, ncum, sn2, mscale,
                mode,
                spot_max, counts, indptr, indices, data):
    """One pass over one energy layer's spots (modes as :func:`ipao.dose.influence._spot_pass`,
    whose search and fill this repeats: v1's kernel is left as it is so that ``pencil-v1``
    stays bit for bit the engine of the published results)."""
    nspot = sy.shape[0]
    nsub = wt.shape[0]
    rad2 = radius * radius
    nt = prof_w.shape[2]
    for k in nb.prange(nspot):
        iu0 = max(int(math.floor((sy[k] - radius - u0) / cell)), 0)
        iu1 = min(int(math.floor((sy[k] + radius - u0) / cell)), ncu - 1)
        iw0 = max(int(math.floor((sz[k] - radius - w0) / cell)), 0)
        iw1 = min(int(math.floor((sz[k] + radius - w0) / cell)), ncw - 1)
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
                    v = 0.0
                    if use_prof:
                        x = tq[p]
                        mi = int(math.floor(x))
                        if mi < 0:
                            mi = 0
                        if mi > nt - 2:
                            mi = nt - 2
                        fr = min(max(x - mi, 0.0), 1.0)
                    for j in range(nsub):
                        if use_prof:
                            wj = prof_w[k, j, mi] + fr * (prof_w[k, j, mi + 1] - prof_w[k, j, mi])
                            dj = prof_d[k, j, mi] + fr * (prof_d[k, j, mi + 1] - prof_d[k, j, mi])
                        else:
                            wj = wepl[p]
                            dj = dpt[p]
                        dd = _depth_dose(wj, box[p], step, idd, cum, nlen)
                        if dd <= 0.0:
                            continue
                        sm = _lin(smcs2, step, nlen, wj) + dj
                        if sm < 0.0:
                            sm = 0.0
                        if mscale != 1.0:
                            sm *= mscale
                        s2 = sub_s2 + sm + vox
                        ry = dy - offy[j]
                        rz = dz - offz[j]
                        r2 = ry * ry + rz * rz
                        if sn2 > 0.0:
                            # nuclear halo: Bortfeld's nuclear part on a Gaussian wider by sn2
                            dn = _depth_dose(wj, box[p], step, nidd, ncum, nlen)
                            sh = s2 + sn2
                            v += wt[j] * ((dd - dn) * math.exp(-r2 / (2.0 * s2)) / (
                                2.0 * math.pi * s2) + dn * math.exp(-r2 / (2.0 * sh)) / (
                                2.0 * math.pi * sh))
                        else:
                            v += wt[j] * dd * math.exp(-r2 / (2.0 * s2)) / (2.0 * math.pi * s2)
                    v *= nmu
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
        elif b - a > 1:
            perm = np.argsort(indices[a:b])
            rows = indices[a:b][perm].copy()
            vals = data[a:b][perm].copy()
            indices[a:b] = rows
            data[a:b] = vals


@nb.njit(cache=True, parallel=True)
def _fine_count(pu, pw, order, cell_start, ncu, ncw, u0, w0, cell, sy, sz, radius, counts):
    """Candidates (points within ``radius`` of the spot's axis) per spot of a layer."""
    rad2 = radius * radius
    for k in nb.prange(sy.shape[0]):
        iu0 = max(int(math.floor((sy[k] - radius - u0) / cell)), 0)
        iu1 = min(int(math.floor((sy[k] + radius - u0) / cell)), ncu - 1)
        iw0 = max(int(math.floor((sz[k] - radius - w0) / cell)), 0)
        iw1 = min(int(math.floor((sz[k] + radius - w0) / cell)), ncw - 1)
        cnt = 0
        for iu in range(iu0, iu1 + 1):
            for iw in range(iw0, iw1 + 1):
                c = iu * ncw + iw
                for m in range(cell_start[c], cell_start[c + 1]):
                    p = order[m]
                    dy = pu[p] - sy[k]
                    dz = pw[p] - sz[k]
                    if dy * dy + dz * dz <= rad2:
                        cnt += 1
        counts[k] = cnt


@nb.njit(cache=True, parallel=True)
def _fine_eval(pu, pw, wepl, tq, dpt, box, order, cell_start, ncu, ncw, u0, w0, cell,
               sy, sz, offy, offz, wt, sub_s2, vox, prof_w, prof_d, cut2, wmin,
               radius, step, idd, cum, smcs2, nlen, nmu, norm, nidd, ncum, sn2, sair2, mscale,
               cand_ptr, cand_idx, cand_val, spot_max):
    """Fine sub-pencils: every candidate of every spot of a layer evaluated once (into the
    candidate buffer at ``cand_ptr``), with each spot's maximum. Profiles ``prof_w``,
    ``prof_d`` (spot, depth index, sub-pencil) are the WEPL and the lateral-spread excess along
    each sub-pencil's axis; ``cut2`` bounds, between depth nodes ``t`` and ``t + 1``, the squared
    radius beyond which a sub-pencil is below ``eps`` of its centre (its kept part times
    ``norm = 1 / (1 - eps)``); ``wmin`` the smallest WEPL of the spot's axes there (a point is
    beyond every sub-pencil's range when ``wmin - box / 2`` is past the table). With a halo
    (``sn2 > 0``) the core is the sub-pencils' depth dose less Bortfeld's nuclear part, and the
    nuclear part is the single beam's (the point's own WEPL and excess, the spot's axis, width
    ``sigma_air^2 + sigma_MCS^2 + vox + sn2``)."""
    nsub = wt.shape[0]
    rad2 = radius * radius
    nt = prof_w.shape[1]
    wend = step * (nlen - 1)
    for k in nb.prange(sy.shape[0]):
        iu0 = max(int(math.floor((sy[k] - radius - u0) / cell)), 0)
        iu1 = min(int(math.floor((sy[k] + radius - u0) / cell)), ncu - 1)
        iw0 = max(int(math.floor((sz[k] - radius - w0) / cell)), 0)
        iw1 = min(int(math.floor((sz[k] + radius - w0) / cell)), ncw - 1)
        vmax = 0.0
        pos = cand_ptr[k]
        for iu in range(iu0, iu1 + 1):
            for iw in range(iw0, iw1 + 1):
                c = iu * ncw + iw
                for m in range(cell_start[c], cell_start[c + 1]):
                    p = order[m]
                    dy = pu[p] - sy[k]
                    dz = pw[p] - sz[k]
                    if dy * dy + dz * dz > rad2:
                        continue
                    x = tq[p]
                    mi = int(math.floor(x))
                    if mi < 0:
                        mi = 0
                    if mi > nt - 2:
                        mi = nt - 2
                    fr = min(max(x - mi, 0.0), 1.0)
                    bp = box[p]
                    v = 0.0
                    if wmin[k, mi] - 0.5 * bp < wend:
                        for j in range(nsub):
                            ry = dy - offy[j]
                            rz = dz - offz[j]
                            r2 = ry * ry + rz * rz
                            if r2 > cut2[k, mi, j]:
                                continue
                            wj = prof_w[k, mi, j] + fr * (prof_w[k, mi + 1, j] - prof_w[k, mi, j])
                            dd = _depth_dose(wj, bp, step, idd, cum, nlen)
                            if dd <= 0.0:
                                continue
                            if sn2 > 0.0:
                                dd -= _depth_dose(wj, bp, step, nidd, ncum, nlen)
                            dj = prof_d[k, mi, j] + fr * (prof_d[k, mi + 1, j] - prof_d[k, mi, j])
                            sm = _lin(smcs2, step, nlen, wj) + dj
                            if sm < 0.0:
                                sm = 0.0
                            if mscale != 1.0:
                                sm *= mscale
                            s2 = sub_s2 + sm + vox
                            v += wt[j] * dd * math.exp(-r2 / (2.0 * s2)) / s2
                        v *= norm / (2.0 * math.pi)
                    if sn2 > 0.0:
                        dn = _depth_dose(wepl[p], bp, step, nidd, ncum, nlen)
                        if dn > 0.0:
                            sm = _lin(smcs2, step, nlen, wepl[p]) + dpt[p]
                            if sm < 0.0:
                                sm = 0.0
                            if mscale != 1.0:
                                sm *= mscale
                            sh = sair2 + sm + vox + sn2
                            v += dn * math.exp(-(dy * dy + dz * dz) / (2.0 * sh)) / (
                                2.0 * math.pi * sh)
                    v *= nmu
                    cand_idx[pos] = p
                    cand_val[pos] = v
                    pos += 1
                    if v > vmax:
                        vmax = v
        spot_max[k] = vmax


@nb.njit(cache=True, parallel=True)
def _fine_keep(cand_ptr, cand_idx, cand_val, spot_max, rel_cutoff, mode, counts, indptr,
               indices, data):
    """Threshold of the candidates at ``rel_cutoff`` of each spot's maximum: ``mode`` 0 counts,
    1 fills ``indices``/``data`` at ``indptr`` (rows sorted)."""
    for k in nb.prange(spot_max.shape[0]):
        thr = rel_cutoff * spot_max[k]
        if mode == 0:
            cnt = 0
            for m in range(cand_ptr[k], cand_ptr[k + 1]):
                v = cand_val[m]
                if v > 0.0 and v >= thr:
                    cnt += 1
            counts[k] = cnt
        else:
            a = indptr[k]
            b = indptr[k + 1]
            pos = a
            for m in range(cand_ptr[k], cand_ptr[k + 1]):
                v = cand_val[m]
                if v > 0.0 and v >= thr:
                    indices[pos] = cand_idx[m]
                    data[pos] = v
                    pos += 1
            if b - a > 1:
                perm = np.argsort(indices[a:b])
                rows = indices[a:b][perm].copy()
                vals = data[a:b][perm].copy()
                indices[a:b] = rows
                data[a:b] = vals


def _halo_reach_cm(t, s2_floor: float, s2max: float, sn2: float, rel_cutoff: float) -> float:
    """Radius (cm) beyond which the nuclear halo of table ``t`` is below ``rel_cutoff`` of any
    spot's maximum, bounded from above: the halo's largest areal density (its narrowest width,
    ``s2_floor + sigma_MCS^2 + sn2``) against the smallest maximum a spot can have (the
    entrance depth dose on the core's widest width ``s2max``, which includes the lung's excess:
    a spot whose peak lies beyond the grid has only its plateau there), at the widest halo
    ``s2max + sn2``."""
    smcs2 = np.asarray(t.sigma_mcs_cm, float) ** 2
    halo_peak = float(np.max(t.nuclear_idd_gy_cm2 / (s2_floor + smcs2 + sn2)))
    core_peak = float(t.idd_gy_cm2[0]) / s2max
    ratio = halo_peak / (core_peak * rel_cutoff)
    if ratio <= 1.0:
        return 0.0
    return math.sqrt((s2max + sn2) * 2.0 * math.log(ratio))


_FINE_CHUNK = 48   # spots per batch of the sub-pencil axis profiles (bounds their memory)


def _fine_layer(lat, ex, t, nmu, ysel, zsel, iso, u, w, fine, pts_args, qt, box, vox, kfac,
                rel_cutoff, opts):
    """One energy layer with fine sub-pencils (:mod:`ipao.dose.sub_pencils`): the axis profiles,
    the per-sub-pencil cut radii, one evaluation of every candidate, then the threshold.
    Returns the layer's ``(indptr, indices, data)``."""
    pu, pw, wepl, tq, order, cell_start, ncu, ncw, u0, w0, cell = pts_args
    fy, fz, fw, fvar = fine
    sair = float(t.sigma_air_cm)
    sair2 = sair * sair
    offy, offz = sair * fy, sair * fz
    sub_s2 = fvar * sair2
    ns, nsub = len(ysel), len(fw)
    nt = lat.cum.shape[2]
    nlen = len(t.idd_gy_cm2)
    step = TABLE_STEP_CM
    smcs2 = np.ascontiguousarray(t.sigma_mcs_cm**2)
    wtab = step * np.arange(nlen)
    mscale = float(opts.mcs_scale)
    cfac2 = 2.0 * math.log(1.0 / FINE_EPS)
    prof_w = np.empty((ns, nt, nsub), np.float32)
    prof_d = np.zeros((ns, nt, nsub), np.float32)
    cut2 = np.empty((ns, nt, nsub), np.float32)
    tt = np.arange(nt, dtype=float)
    for a in range(0, ns, _FINE_CHUNK):
        sl = slice(a, min(a + _FINE_CHUNK, ns))
        ca = (iso @ u + ysel[sl, None] + offy[None, :] - lat.anchor[0]) / lat.step_cm - lat.lo[0]
        cb = (iso @ w + zsel[sl, None] + offz[None, :] - lat.anchor[1]) / lat.step_cm - lat.lo[1]
        shape = (len(ca), nt, nsub)
        coords = np.stack([np.broadcast_to(ca[:, None, :], shape).ravel(),
                           np.broadcast_to(cb[:, None, :], shape).ravel(),
                           np.broadcast_to(tt[None, :, None], shape).ravel()])
        pw_ = map_coordinates(lat.cum, coords, order=1, mode="nearest",
                              prefilter=False).reshape(shape)
        prof_w[sl] = pw_
        if ex is not None:
            prof_d[sl] = map_coordinates(ex, coords, order=1, mode="nearest",
                                         prefilter=False).reshape(shape)
        del coords
        # squared cut radius at each node, then the larger of the two nodes of each interval
        # (sigma_MCS^2 grows with w, w and the excess are linear in between: a bound)
        s2n = sub_s2 + mscale * np.maximum(np.interp(prof_w[sl], wtab, smcs2) + prof_d[sl],
                                           0.0) + vox
        c2 = cfac2 * s2n * (1.0 + 1e-5)
        c2[:, :-1] = np.maximum(c2[:, :-1], c2[:, 1:])
        cut2[sl] = c2
    pmin = prof_w.min(axis=2)
    wmin = np.minimum(pmin, np.concatenate([pmin[:, 1:], pmin[:, -1:]], axis=1))
    dmax = float(max(prof_d.max(), 0.0)) if ex is not None else 0.0
    sn2 = (opts.nuclear_halo * float(t.csda_range_cm)) ** 2
    if sn2 > 0.0 and ex is not None:
        dpt = map_coordinates(ex, qt, order=1, mode="nearest", prefilter=False).astype(np.float32)
    else:
        dpt = np.zeros(len(pu), np.float32)
    dmax = max(dmax, float(max(dpt.max(), 0.0)))
    if kfac is not None:
        s2max = sub_s2 + mscale * (float(smcs2.max()) + dmax) + vox
        radius = (float(np.sqrt(offy**2 + offz**2).max())
                  + math.sqrt(s2max) * max(kfac, math.sqrt(cfac2)))
        if sn2 > 0.0:
            s2full = sair2 + mscale * (float(smcs2.max()) + dmax) + vox
            radius = max(radius, math.sqrt(s2full) * kfac,
                         _halo_reach_cm(t, sair2 + vox, s2full, sn2, rel_cutoff))
        radius += 1e-6
    else:
        radius = _NO_CUTOFF_RADIUS_CM
    counts = np.zeros(ns, np.int64)
    _fine_count(pu, pw, order, cell_start, ncu, ncw, u0, w0, cell, ysel, zsel, radius, counts)
    cand_ptr = np.zeros(ns + 1, np.int64)
    np.cumsum(counts, out=cand_ptr[1:])
    cand_idx = np.empty(int(cand_ptr[-1]), np.int64)
    cand_val = np.empty(int(cand_ptr[-1]), np.float64)
    spot_max = np.zeros(ns)
    _fine_eval(pu, pw, wepl, tq, dpt, box, order, cell_start, ncu, ncw, u0, w0, cell,
               ysel, zsel, offy, offz, fw, sub_s2, vox, prof_w, prof_d, cut2, wmin,
               radius, step, t.idd_gy_cm2, t.idd_cumulative, smcs2, nlen, float(nmu),
               1.0 / (1.0 - FINE_EPS), t.nuclear_idd_gy_cm2, t.nuclear_cumulative, float(sn2),
               sair2, mscale, cand_ptr, cand_idx, cand_val, spot_max)
    del prof_w, prof_d, cut2
    indptr = np.zeros(ns + 1, np.int64)
    no_i, no_d = np.empty(0, np.int64), np.empty(0)
    _fine_keep(cand_ptr, cand_idx, cand_val, spot_max, float(rel_cutoff), 0, counts, indptr,
               no_i, no_d)
    np.cumsum(counts, out=indptr[1:])
    indices = np.empty(int(indptr[-1]), np.int64)
    data = np.empty(int(indptr[-1]), np.float64)
    _fine_keep(cand_ptr, cand_idx, cand_val, spot_max, float(rel_cutoff), 1, counts, indptr,
               indices, data)
    return indptr, indices, data


def _lattice_for_fine(rsp, grid, gantry_deg, isocentre_cm, sy, sz, energies, pts, beam_model,
                      keep):
    """The ray lattice of the points, widened laterally to every sub-pencil axis: the lattice
    spans the points only, and an axis outside it would take the edge column's WEPL (its
    profiles are sampled with ``mode="nearest"``). Two points at the isocentre depth, at the
    corners of the spots' extent plus the widest offset, widen it; they are dropped again."""
    iso = np.asarray(isocentre_cm, dtype=float).reshape(3)
    u, w = beam_lateral_axes(gantry_deg)
    sair = max(float(pencil_beam_table(e, beam_model).sigma_air_cm) for e in np.unique(energies))
    reach = FINE_GRID_RADIUS * sair + 2.0 * float(grid.voxel_size_cm)
    corners = np.stack([iso + u * (float(np.min(sy)) - reach) + w * (float(np.min(sz)) - reach),
                        iso + u * (float(np.max(sy)) + reach) + w * (float(np.max(sz)) + reach)])
    lat = beam_lattice(rsp, grid, gantry_deg, np.concatenate([pts, corners]), keep=keep)
    return dataclasses.replace(lat, q=np.ascontiguousarray(lat.q[: len(pts)]))


def field_dose_influence_v2(rsp: np.ndarray, grid: Grid, gantry_deg: float, isocentre_cm,
                            sy: np.ndarray, sz: np.ndarray, energies: np.ndarray,
                            pts: np.ndarray, beam_model: BeamModel, rel_cutoff: float,
                            opts: EngineOptions, return_wepl: bool = False,
                            rsp_scale: float = 1.0):
    """:func:`ipao.dose.influence.field_dose_influence` with ``pencil-v2`` options (arguments
    already checked there). ``rsp_scale``: the rays see ``rsp * rsp_scale`` (a range error), the
    scattering power is each material's, from the unscaled ``rsp``."""
    n_pts, n_spots = len(pts), len(sy)
    empty = sp.csc_array((n_pts, n_spots), dtype=np.float32)
    if n_pts == 0:
        return (empty, np.zeros(0)) if return_wepl else empty
    keep = (None, scatter_from_rsp(np.asarray(rsp, np.float32))) if opts.geometric_mcs else (None,)
    if rsp_scale != 1.0:
        rsp = np.asarray(rsp) * np.asarray(rsp_scale, dtype=np.asarray(rsp).dtype)
    if opts.fine_spacing > 0 and n_spots > 0:
        lat = _lattice_for_fine(rsp, grid, gantry_deg, isocentre_cm, sy, sz, energies, pts,
                                beam_model, keep)
    else:
        lat = beam_lattice(rsp, grid, gantry_deg, pts, keep=keep)
    wepl = lattice_wepl(lat)
    if n_spots == 0:
        return (empty, wepl) if return_wepl else empty
    h = float(grid.voxel_size_cm)
    qt = np.ascontiguousarray(lat.q.T)
    if opts.voxel_mean:
        rsp_pt = map_coordinates(lat.samples[0], qt, order=1, mode="nearest", prefilter=False)
        box = h * rsp_pt.astype(np.float64)
        vox = h * h / 12.0
    else:
        box = np.zeros(n_pts)
        vox = 0.0
    tq = np.ascontiguousarray(lat.q[:, 2], dtype=np.float64)

    u, w = beam_lateral_axes(gantry_deg)
    iso = np.asarray(isocentre_cm, dtype=float).reshape(3)
    rel = pts - iso.reshape(1, 3)
    pu = rel @ u
    pw = rel @ w

    uniq, spot_e = np.unique(energies, return_inverse=True)
    tables = [pencil_beam_table(e, beam_model) for e in uniq]
    if opts.depth_dose == "mcsquare":
        from .commissioned_idd import commissioned_tables
        tables = commissioned_tables(tables, beam_model, opts.name)
    nmu_all = np.asarray(beam_model.protons_per_mu_at(uniq), dtype=np.float64).reshape(-1)
    gy, gz, gwt = sub_beam_grid(opts.sub_beams)
    frac = opts.sub_beam_fraction if opts.sub_beams > 1 else 0.0
    use_prof = opts.sub_beams > 1
    kfac = math.sqrt(2.0 * math.log(1.0 / rel_cutoff)) if rel_cutoff > 0.0 else None

    # BEV binning of the points, cell from the narrowest layer's v1-like radius
    if kfac is not None:
        r_min = min(float(t.sigma_total_cm.max()) for t in tables) * kfac
        cell = float(max(0.25, 0.5 * r_min))
    else:
        cell = 1.0
    u0, w0 = float(pu.min()), float(pw.min())
    ncu = int((pu.max() - u0) // cell) + 1
    ncw = int((pw.max() - w0) // cell) + 1
    cid = ((pu - u0) // cell).astype(np.int64) * ncw + ((pw - w0) // cell).astype(np.int64)
    order = np.argsort(cid, kind="stable").astype(np.int64)
    cell_start = np.searchsorted(cid[order], np.arange(ncu * ncw + 1)).astype(np.int64)

    no_prof = np.zeros((1, 1, 2), dtype=np.float32)
    zero_pt = np.zeros(n_pts, dtype=np.float32)
    pieces, spot_order = [], []
    fine = fine_grid(opts.fine_spacing) if opts.fine_spacing > 0 else None
    for ie, t in enumerate(tables):
        sel = np.flatnonzero(spot_e == ie)
        ysel, zsel = sy[sel], sz[sel]
        if fine is not None:
            ex = mcs_excess_on_lattice(lat, t) if opts.geometric_mcs else None
            pts_args = (pu, pw, wepl, tq, order, cell_start, ncu, ncw, u0, w0, cell)
            pieces.append(_fine_layer(lat, ex, t, nmu_all[ie], ysel, zsel, iso, u, w, fine,
                                      pts_args, qt, box, vox, kfac, rel_cutoff, opts))
            spot_order.append(sel)
            del ex
            continue
        sair2 = float(t.sigma_air_cm) ** 2
        s_off = math.sqrt(frac * sair2)
        sub_s2 = (1.0 - frac) * sair2
        offy, offz = s_off * gy, s_off * gz
        ex = mcs_excess_on_lattice(lat, t) if opts.geometric_mcs else None
        if use_prof:
            # lattice (a, b) of every sub-pencil axis; profiles along the whole depth index
            ca = (iso @ u + ysel[:, None] + offy[None, :] - lat.anchor[0]) / lat.step_cm - lat.lo[0]
            cb = (iso @ w + zsel[:, None] + offz[None, :] - lat.anchor[1]) / lat.step_cm - lat.lo[1]
            nt = lat.cum.shape[2]
            shape = (len(sel), len(gwt), nt)
            coords = np.stack([np.broadcast_to(ca[:, :, None], shape).ravel(),
                               np.broadcast_to(cb[:, :, None], shape).ravel(),
                               np.broadcast_to(np.arange(nt, dtype=float), shape).ravel()])
            prof_w = map_coordinates(lat.cum, coords, order=1, mode="nearest",
                                     prefilter=False).reshape(shape).astype(np.float32)
            prof_d = (map_coordinates(ex, coords, order=1, mode="nearest", prefilter=False)
                      .reshape(shape).astype(np.float32) if ex is not None
                      else np.zeros(shape, np.float32))
            del coords
            dpt = zero_pt
            dmax = float(max(prof_d.max(), 0.0))
        else:
            prof_w = prof_d = no_prof
            dpt = (map_coordinates(ex, qt, order=1, mode="nearest", prefilter=False)
                   .astype(np.float32) if ex is not None else zero_pt)
            dmax = float(max(dpt.max(), 0.0))
        del ex
        smcs2 = np.ascontiguousarray(t.sigma_mcs_cm**2)
        s2max = sub_s2 + float(smcs2.max()) + dmax + vox
        if opts.mcs_scale != 1.0:
            s2max = sub_s2 + opts.mcs_scale * (float(smcs2.max()) + dmax) + vox
        sn2 = (opts.nuclear_halo * float(t.csda_range_cm)) ** 2
        if kfac is not None:
            reach = math.sqrt(s2max) * kfac
            if sn2 > 0.0:
                reach = max(reach, _halo_reach_cm(t, sub_s2 + vox, s2max, sn2, rel_cutoff))
            radius = reach + float(np.sqrt(offy**2 + offz**2).max()) + 1e-6
        else:
            radius = _NO_CUTOFF_RADIUS_CM
        args = (pu, pw, wepl, tq, dpt, box, order, cell_start, ncu, ncw, u0, w0, cell,
                ysel, zsel, offy, offz, gwt, sub_s2, vox, use_prof, prof_w, prof_d,
                radius, TABLE_STEP_CM, t.idd_gy_cm2, t.idd_cumulative, smcs2,
                len(t.idd_gy_cm2), float(nmu_all[ie]), float(rel_cutoff),
                t.nuclear_idd_gy_cm2, t.nuclear_cumulative, float(sn2), float(opts.mcs_scale))
        ng = len(sel)
        spot_max = np.zeros(ng)
        counts = np.zeros(ng, dtype=np.int64)
        indptr = np.zeros(ng + 1, dtype=np.int64)
        no_rows, no_data = np.empty(0, dtype=np.int64), np.empty(0)
        _layer_pass(*args, 0, spot_max, counts, indptr, no_rows, no_data)
        _layer_pass(*args, 1, spot_max, counts, indptr, no_rows, no_data)
        np.cumsum(counts, out=indptr[1:])
        indices = np.empty(int(indptr[-1]), dtype=np.int64)
        data = np.empty(int(indptr[-1]), dtype=np.float64)
        _layer_pass(*args, 2, spot_max, counts, indptr, indices, data)
        pieces.append((indptr, indices, data))
        spot_order.append(sel)

    # columns back into the spots' order
    spot_order = np.concatenate(spot_order)
    counts_all = np.zeros(n_spots, dtype=np.int64)
    col_counts = np.concatenate([np.diff(ip) for ip, _, _ in pieces])
    counts_all[spot_order] = col_counts
    indptr_all = np.zeros(n_spots + 1, dtype=np.int64)
    np.cumsum(counts_all, out=indptr_all[1:])
    nnz = int(indptr_all[-1])
    idx_all = np.empty(nnz, dtype=np.int64)
    dat_all = np.empty(nnz, dtype=np.float32)
    k = 0
    for ip, ind, dat in pieces:
        for j in range(len(ip) - 1):
            col = spot_order[k]
            a, b = indptr_all[col], indptr_all[col + 1]
            idx_all[a:b] = ind[ip[j]: ip[j + 1]]
            dat_all[a:b] = dat[ip[j]: ip[j + 1]]
            k += 1
    idx_dtype = np.int32 if max(nnz, n_pts) < 2**31 - 1 else np.int64
    mat = sp.csc_array((dat_all, idx_all.astype(idx_dtype), indptr_all.astype(idx_dtype)),
                       shape=(n_pts, n_spots))
    mat.has_sorted_indices = True
    return (mat, wepl) if return_wepl else mat
