"""ipao's analytical engine against a Monte Carlo engine, spot by spot and for a plan.

The two halves of ``ipao validate-dose`` (:mod:`ipao.validate_dose`, docs/method.md §4.3):
:func:`compare_spots` and :func:`compare_plan` compute ipao's dose with the engine's per-field
influence function on the full grid (whatever :func:`ipao.dose.field_dose_influence` computes
now, not the stored matrices, which are only checked against it) and the Monte Carlo dose of
the same spots through :class:`ipao.dose.mcsquare.McsquareEngine`, and return table rows
(the columns of docs/results-format.md). Doses are Gy per MU for spots, Gy for plans.
"""

from __future__ import annotations

import numpy as np

from ..dose import wepl_at_points
from ..dose.mcsquare_io import McField
from .dose_comparison import (
    BeamFrame,
    central_axis_dose,
    depth_ratio,
    gamma_index,
    gaussian_sigma,
    integrated_depth_dose,
    lateral_profiles,
    r80,
)
from .metrics import dose_at_volume, mean_dose

GAMMA_CRITERIA = ((3.0, 3.0), (2.0, 2.0))     # (% of the MC maximum, mm)
ENTRANCE_WEPL_CM = (1.0, 3.0)
HIGH_DOSE_FRACTION = 0.5
_PLAN_CHUNK = 256                              # spots per call of the influence function


def _axis_wepl(rsp, frame: BeamFrame) -> np.ndarray:
    """Water-equivalent depth along the spot axis at the slab depths (ipao's ray tracing);
    beyond the grid the last value inside is kept."""
    grid = frame.grid
    pts = frame.axis_points(frame.slab_depths())
    idx = grid.to_index_coords(pts)
    inside = np.all((idx > -0.5) & (idx < np.asarray(grid.shape) - 0.5), axis=1)
    out = np.full(len(pts), np.nan)
    if inside.any():
        out[inside] = wepl_at_points(rsp, grid, frame.gantry_deg, pts[inside])
    first = int(np.argmax(inside)) if inside.any() else 0
    out[:first] = 0.0
    for k in range(1, len(out)):
        if not np.isfinite(out[k]):
            out[k] = out[k - 1]
    return out


def _sigma_at_peak(dose, frame: BeamFrame, slab: int) -> float:
    u, pu, w, pw = lateral_profiles(dose, frame, slab)
    s = [gaussian_sigma(u, pu), gaussian_sigma(w, pw)]
    return float(np.nanmean(s)) if np.any(np.isfinite(s)) else float("nan")


def spot_metrics(ipao: np.ndarray, mc: np.ndarray, frame: BeamFrame, rsp: np.ndarray,
                 ctv: np.ndarray | None) -> tuple[dict, dict]:
    """Per-spot figures of ipao's dose against MC's (both Gy/MU on the grid), and the curves
    for the figure (``depth_cm``, ``idd_*``, ``lateral_*`` at MC's peak slab); the CTV integral
    is nan without ``ctv`` (the water box)."""
    h = float(frame.grid.voxel_size_cm)
    depth = frame.slab_depths()
    wepl = _axis_wepl(rsp, frame)
    idd = {k: integrated_depth_dose(d, frame) for k, d in (("ipao", ipao), ("mc", mc))}
    cax = {k: central_axis_dose(d, frame) for k, d in (("ipao", ipao), ("mc", mc))}
    row: dict = {}
    for what, curves in (("idd", idd), ("cax", cax)):
        ri, rm = r80(depth, curves["ipao"]), r80(depth, curves["mc"])
        row[f"r80_{what}_ipao_cm"] = ri.r80_cm
        row[f"r80_{what}_mc_cm"] = rm.r80_cm
        row[f"r80_{what}_diff_mm"] = 10.0 * (ri.r80_cm - rm.r80_cm)
        row[f"r80_{what}_we_diff_mm"] = 10.0 * (np.interp(ri.r80_cm, depth, wepl)
                                                - np.interp(rm.r80_cm, depth, wepl)) \
            if np.isfinite(ri.r80_cm) and np.isfinite(rm.r80_cm) else float("nan")
        tag = "" if what == "idd" else "_cax"
        row[f"double_peak{tag}_ipao"], row[f"double_peak{tag}_mc"] = ri.double_peak, rm.double_peak
        if what == "idd":
            row["r80_idd_mc_wepl_cm"] = float(np.interp(rm.r80_cm, depth, wepl)) \
                if np.isfinite(rm.r80_cm) else float("nan")
    ki, km = int(np.argmax(idd["ipao"])), int(np.argmax(idd["mc"]))
    si, sm = _sigma_at_peak(ipao, frame, ki), _sigma_at_peak(mc, frame, km)
    row.update(sigma_peak_ipao_mm=10.0 * si, sigma_peak_mc_mm=10.0 * sm, sigma_ratio=si / sm,
               peak_ratio=float(idd["ipao"].max() / idd["mc"].max()))
    ent = (wepl >= ENTRANCE_WEPL_CM[0]) & (wepl <= ENTRANCE_WEPL_CM[1])
    row["entrance_ratio"] = float(idd["ipao"][ent].sum() / idd["mc"][ent].sum()) \
        if ent.any() and idd["mc"][ent].sum() > 0 else float("nan")
    row["integral_ratio"] = float(idd["ipao"].sum() / idd["mc"].sum())
    for pct, mm in GAMMA_CRITERIA:
        g = gamma_index(mc, ipao, h, pct, mm / 10.0)
        row[f"gamma_{pct:g}_{mm:g}"] = float(100.0 * np.mean(g <= 1.0)) if g.size else np.nan
    v = h**3
    ci, cm = (float(ipao[ctv].sum() * v), float(mc[ctv].sum() * v)) if ctv is not None \
        else (np.nan, np.nan)
    row.update(ctv_integral_ipao=ci, ctv_integral_mc=cm,
               ctv_integral_ratio=ci / cm if cm > 0 else float("nan"))
    u, pu_i, _, _ = lateral_profiles(ipao, frame, km)
    u_m, pu_m, _, _ = lateral_profiles(mc, frame, km)
    curves = {"depth_cm": depth, "idd_ipao": idd["ipao"], "idd_mc": idd["mc"],
              "lateral_ipao_cm": u, "lateral_ipao": pu_i, "lateral_mc_cm": u_m,
              "lateral_mc": pu_m}
    return row, curves


def field_beam(beam_model, shifters, f: int):
    """Field ``f``'s machine for ipao's engine (with its range shifter, when it has one) and
    its range shifter for MCsquare's field, ``(wet_cm, distance_cm)``; ``shifters`` None or
    the field's WET 0: the open beam."""
    from ..dose.range_shifter import RangeShifter

    wet, dist = shifters[f] if shifters else (0.0, 30.0)
    if wet > 0:
        return beam_model.with_range_shifter(RangeShifter(float(wet), float(dist))), (wet, dist)
    return beam_model, (0.0, float(dist))


def compare_spots(data, grid, angles, iso, sample, cts, rsps, ctv, beam_model, rel_cutoff,
                  influence, mc, settings, bar, run_seed, shifters=None, observe=None
                  ) -> tuple[list[dict], list[dict], dict]:
    """The sampled spots in the phantom and the water box: rows (one per spot and medium),
    example curves (the first spot of each class, and one in water) and the check of ipao's
    engine against the stored reference-phase columns. ``shifters``: each field's range
    shifter ``(wet_cm, distance_cm)`` (:func:`ipao.dose.mcsquare_io.range_shifters_of`), on
    both engines. ``observe(medium, stop, ipao, mc, frame)``, when given, sees every spot's two
    doses (Gy/MU on the grid) and its :class:`BeamFrame` (the halo's commissioning,
    :mod:`ipao.halo_commissioning`)."""
    centres = grid.centres()
    ref_mat = data.dose_influence[int(data.reference_phase)]
    rows, examples, seen = [], [], set()
    worst = 0.0
    for f in dict.fromkeys(int(data.spots.field[s.spot]) for s in sample):
        mine = [s for s in sample if int(data.spots.field[s.spot]) == f]
        k = np.array([s.spot for s in mine])
        sp_ = data.spots
        bm_f, (rs_wet, rs_dist) = field_beam(beam_model, shifters, f)
        for medium in ("phantom", "water"):
            mat = influence(rsps[medium], grid, float(angles[f]), iso, sp_.y_cm[k], sp_.z_cm[k],
                            sp_.energy_mev[k], centres, bm_f, rel_cutoff=rel_cutoff).tocsc()
            for j, stop in enumerate(mine):
                col = mat[:, [j]].toarray().ravel()
                if medium == "phantom":
                    stored = ref_mat[:, [stop.spot]].toarray().ravel()
                    if stored.max() > 0:
                        worst = max(worst, float(np.abs(col[data.voxel_index] - stored).max()
                                                 / stored.max()))
                ipao = col.reshape(grid.shape).astype(np.float64)
                run = mc.run(cts[medium], [McField(float(angles[f]), tuple(iso),
                                                   np.array([sp_.energy_mev[stop.spot]]),
                                                   np.array([sp_.y_cm[stop.spot]]),
                                                   np.array([sp_.z_cm[stop.spot]]), np.ones(1),
                                                   rs_wet, rs_dist)],
                             settings.primaries, run_seed(settings.seed, f"spot-{medium}", stop.spot),
                             label=f"spot {stop.spot} {medium}")
                bar.update(1)
                frame = BeamFrame.of(grid, float(angles[f]), iso, float(sp_.y_cm[stop.spot]),
                                     float(sp_.z_cm[stop.spot]))
                if observe is not None:
                    observe(medium, stop, ipao, run.dose.astype(np.float64), frame)
                metrics, curves = spot_metrics(ipao, run.dose.astype(np.float64), frame,
                                               rsps[medium], ctv if medium == "phantom" else None)
                rows.append({"phantom": data.name, "medium": medium, "spot": stop.spot,
                             "field_deg": float(angles[f]), "class": stop.klass,
                             "energy_mev": float(sp_.energy_mev[stop.spot]),
                             "y_cm": float(sp_.y_cm[stop.spot]), "z_cm": float(sp_.z_cm[stop.spot]),
                             "lung_path_cm": stop.lung_path_cm, "stop_wepl_cm": stop.wepl_cm,
                             "range_shifter_wet_cm": float(rs_wet),
                             **metrics, "mc_primaries": run.primaries,
                             "mc_uncertainty_percent": run.uncertainty_percent,
                             "mc_seconds": run.seconds, "mc_seed": run.seed})
                tag = (medium, stop.klass if medium == "phantom" else "water")
                if tag not in seen:
                    seen.add(tag)
                    examples.append({"label": f"{stop.klass if medium == 'phantom' else 'water'}: "
                                     f"spot {stop.spot}, {sp_.energy_mev[stop.spot]:.0f} MeV, "
                                     f"{angles[f]:g} deg", "medium": medium, **curves})
    check = {"spots": len(sample), "max_rel_diff": worst} if sample else {}
    return rows, examples, check


def plan_metrics(ipao: np.ndarray, mc: np.ndarray, ctv: np.ndarray, voxel_cm: float,
                 target: bool = True) -> dict:
    """CTV D98 / D50 / D2 / mean of both doses and their ratios (ipao over MC; nan without
    ``target``: a plan in the water box does not reach the CTV it was made for), the high-dose
    ratio and gamma (all voxels above 10 % of MC's maximum, and those in the CTV)."""
    row: dict = {}
    vol = np.full(int(ctv.sum()), voxel_cm**3)
    di, dm = ipao[ctv], mc[ctv]
    for name, pct in (("d98", 98.0), ("d50", 50.0), ("d2", 2.0)):
        a, b = float(dose_at_volume(di, vol, pct)), float(dose_at_volume(dm, vol, pct))
        if not target:
            a = b = np.nan
        row.update({f"{name}_ipao_gy": a, f"{name}_mc_gy": b, f"{name}_ratio": a / b if b > 0 else np.nan})
    a, b = (mean_dose(di, vol), mean_dose(dm, vol)) if target else (np.nan, np.nan)
    row.update(mean_ipao_gy=a, mean_mc_gy=b, mean_ratio=a / b if b > 0 else np.nan)
    high = mc >= HIGH_DOSE_FRACTION * mc.max()
    row["high_dose_ratio"] = float(ipao[high].sum() / mc[high].sum())
    sel = mc >= 0.10 * mc.max()
    in_ctv = ctv[sel]
    for pct, mm in GAMMA_CRITERIA:
        g = gamma_index(mc, ipao, voxel_cm, pct, mm / 10.0)
        key = f"gamma_{pct:g}_{mm:g}"
        row[key] = float(100.0 * np.mean(g <= 1.0))
        row[key + "_ctv"] = float(100.0 * np.mean(g[in_ctv] <= 1.0)) if in_ctv.any() else np.nan
    return row


def compare_plan(data, grid, angles, iso, plan, cts, rsps, ctv, beam_model, rel_cutoff,
                 influence, mc, settings, bar, run_seed, shifters=None
                 ) -> tuple[list[dict], list[dict], dict]:
    """A stored plan per field and in sum, in the phantom (and the water box): rows, the
    MC/ipao ratio by depth inside the CTV (phantom, sum) and the check of ipao's engine against
    the stored reference-phase matrix times the weights. ``shifters`` as for
    :func:`compare_spots`."""
    w = np.asarray(plan.weights, float)
    sp_ = data.spots
    centres = grid.centres()
    h = float(grid.voxel_size_cm)
    rows, depth_rows, extra = [], [], {}
    media = ("phantom", "water") if settings.plan_in_water else ("phantom",)
    for medium in media:
        tot_i = np.zeros(grid.n_voxels)
        tot_m = np.zeros(grid.shape)
        for f, angle in enumerate(angles):
            k = np.flatnonzero((sp_.field == f) & (w > 0))
            dose_i = np.zeros(grid.n_voxels)
            bm_f, (rs_wet, rs_dist) = field_beam(beam_model, shifters, f)
            for a in range(0, k.size, _PLAN_CHUNK):
                kk = k[a:a + _PLAN_CHUNK]
                mat = influence(rsps[medium], grid, float(angle), iso, sp_.y_cm[kk], sp_.z_cm[kk],
                                sp_.energy_mev[kk], centres, bm_f, rel_cutoff=rel_cutoff)
                dose_i += mat @ w[kk]
            run = mc.run(cts[medium], [McField(float(angle), tuple(iso), sp_.energy_mev[k],
                                               sp_.y_cm[k], sp_.z_cm[k], w[k], rs_wet,
                                               rs_dist)],
                         settings.plan_primaries, run_seed(settings.seed, f"plan-{medium}", f),
                         label=f"plan field {angle:g} {medium}")
            bar.update(1)
            di = dose_i.reshape(grid.shape)
            dm = run.dose.astype(np.float64)
            rows.append({"phantom": data.name, "plan": settings.plan, "medium": medium,
                         "field": f"{angle:g}", "spots": int(k.size), "mu": float(w[k].sum()),
                         "range_shifter_wet_cm": float(rs_wet),
                         **plan_metrics(di, dm, ctv, h, medium == "phantom"),
                         "mc_primaries": run.primaries,
                         "mc_uncertainty_percent": run.uncertainty_percent,
                         "mc_seconds": run.seconds, "mc_seed": run.seed})
            tot_i += dose_i
            tot_m += dm
        ti = tot_i.reshape(grid.shape)
        rows.append({"phantom": data.name, "plan": settings.plan, "medium": medium,
                     "field": "sum", "spots": int(np.count_nonzero(w > 0)), "mu": float(w.sum()),
                     **plan_metrics(ti, tot_m, ctv, h, medium == "phantom"), "mc_primaries": -1,
                     "mc_uncertainty_percent": np.nan, "mc_seconds": np.nan, "mc_seed": -1})
        if medium == "phantom":
            depth_rows = [{"phantom": data.name, "plan": settings.plan, **r}
                          for r in depth_ratio(tot_m, ti, ctv, h)]
            stored = data.dose_influence[int(data.reference_phase)] @ w
            extra["check"] = {"max_rel_diff": float(np.abs(tot_i[data.voxel_index] - stored).max()
                                                    / stored.max())}
    return rows, depth_rows, extra
