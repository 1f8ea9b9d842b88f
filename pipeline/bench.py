"""``ipao bench``: how fast the study runs, measured against baselines taken in the same run.

1. Per-layer IPAO problems recorded from real IPAO replays (default P114, the largest phantom),
   solved by every layer solver on the same problems: wall time p50 / p99 / max, objective gap
   relative to Clarabel's optimum, speed-up relative to Clarabel. Clarabel and OSQP (the QP
   solver real-time MPC usually uses: direct API, warm-started from the plan, the
   piecewise-quadratic objective written as a QP over the same voxels) run in a separate
   process on the bounded layer problems (the layer's rows only), so their memory does not add
   to the benchmark's.
2. Non-adaptive replay time per scenario against the floor of one pass over the plan's nonzeros
   (one phase-mixed product over all spots, measured here), and IPAO replay time per scenario.
3. Scaling: layer-solve time against the layer's nonzeros and replay time against the nonzeros
   visited, each with its physical floor (one pass over those nonzeros, 8 bytes each, at the
   memory bandwidth measured here) and the ratio to it.
4. Peak memory of the process and of the solver subprocess, the machine (CPU model, cores),
   the commit and the date; no absolute paths.

Timings are reported as ratios against baselines measured in the same run; nothing here is a
pass/fail test.
"""

from __future__ import annotations

import json
import os
import platform
import resource
import time
from pathlib import Path

import numba
import numpy as np
import scipy.sparse as sp

from .core.errors import IpaoError


def machine() -> dict:
    cpu = platform.processor() or "unknown"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {"cpu": cpu, "cores": os.cpu_count(), "python": platform.python_version(),
            "numpy": np.__version__, "platform": platform.platform()}


def peak_memory_mb(children: bool = False) -> float:
    """Peak resident memory of this process (or of its largest finished child), MB."""
    who = resource.RUSAGE_CHILDREN if children else resource.RUSAGE_SELF
    return resource.getrusage(who).ru_maxrss / 1024.0


def _stats_ms(t: np.ndarray) -> dict:
    t = 1000.0 * np.asarray(t)
    return {"p50_ms": float(np.percentile(t, 50)), "p99_ms": float(np.percentile(t, 99)),
            "max_ms": float(t.max()), "mean_ms": float(t.mean()), "n": int(t.size)}


@numba.njit(cache=True, nogil=True)
def _stream(data, indices):
    """One pass over a matrix's stored arrays (what a product reads); returns a checksum so the
    loop is not optimised away."""
    acc = 0.0
    k = 0
    for i in range(data.size):
        acc += data[i]
        k += indices[i]
    return acc + k


def memory_bandwidth_gbs(stack, reps: int = 3) -> float:
    """Read bandwidth (GB/s) of one pass over the stack's data and indices (8 bytes/nonzero)."""
    n = min(stack.nnz, 50_000_000)
    data, idx = stack.data[:n], stack.indices[:n]
    _stream(data[:10], idx[:10])
    best = np.inf
    for _ in range(reps):
        t = time.perf_counter()
        _stream(data, idx)
        best = min(best, time.perf_counter() - t)
    return 8.0 * n / best / 1e9


def bounded_problem(objset, constant, stack, spots, phases, x0, lower) -> dict:
    """A layer problem on its own rows as plain arrays (picklable, small): the layer's columns
    ``A`` on the rows they touch, the constant dose there and the objective's terms restricted
    to those rows with the rest as constant offsets."""
    from .optimize.layer_problem import LayerProblem
    prob = LayerProblem(objset, constant, stack, spots, phases)
    loc = prob.local_objset
    A = prob.A
    return {"indptr": A.indptr, "indices": A.indices, "data": A.data, "shape": A.shape,
            "c": prob.c, "x0": np.asarray(x0, np.float64), "lower": float(lower),
            "terms": [(type(t).__name__, t.name, t.rows, t.coef, t.level, t.robust)
                      for t in loc.terms], "offsets": loc.offsets}


def _local_of(p: dict):
    from .optimize.objectives import MaxDose, MinDose, ObjectiveSet
    kinds = {"MinDose": MinDose, "MaxDose": MaxDose}
    terms = [kinds[k](name, rows, coef, level, robust)
             for k, name, rows, coef, level, robust in p["terms"]]
    A = sp.csr_array((p["data"], p["indices"], p["indptr"]), shape=p["shape"])
    return ObjectiveSet(terms, p["shape"][0], p["offsets"]), A


def solve_osqp(p: dict, eps: float = 1e-7) -> tuple[np.ndarray, float, int, float, float]:
    """OSQP on a bounded layer problem: ``min sum_e coef_e s_e^2`` over ``z = [x, s]`` with
    ``x >= l``, ``s >= 0`` and ``s_e >= sign_t (c_r + A_r x - D_t)`` for every term entry e
    (row r, term t): the piecewise-quadratic objective as a QP over the same voxels. Direct
    API, warm-started from the plan's weights and their slacks.

    Returns x, the objective f(x) (same objective code as the other solvers), OSQP iterations,
    set-up and solve wall time (s).
    """
    import osqp

    local, A = _local_of(p)
    c, x0, lower = p["c"], p["x0"], p["lower"]
    m = A.shape[1]
    blocks, lo, coef, s0 = [], [], [], []
    d0 = c + A @ x0
    for t in local.terms:
        blocks.append(-t.sign * A[t.rows])
        lo.append(t.sign * (c[t.rows] - t.level))
        coef.append(t.coef)
        s0.append(np.maximum(t.sign * (d0[t.rows] - t.level), 0.0))
    ns = int(sum(b.shape[0] for b in blocks))
    coef = np.concatenate(coef) if coef else np.zeros(0)
    P = sp.block_diag([sp.csc_matrix((m, m)), sp.diags(2.0 * coef)], format="csc")
    C = sp.vstack([sp.hstack([sp.identity(m), sp.csc_matrix((m, ns))]),
                   sp.hstack([sp.vstack(blocks) if blocks else sp.csc_matrix((0, m)),
                              sp.identity(ns)]),
                   sp.hstack([sp.csc_matrix((ns, m)), sp.identity(ns)])], format="csc")
    P, C = sp.csc_matrix(P), sp.csc_matrix(C)
    for M in (P, C):  # OSQP's C interface takes 32-bit indices
        M.indices = M.indices.astype(np.int32)
        M.indptr = M.indptr.astype(np.int32)
    lo_all = np.concatenate([np.full(m, lower), *lo, np.zeros(ns)])
    hi_all = np.full(lo_all.size, np.inf)
    t0 = time.perf_counter()
    solver = osqp.OSQP()
    solver.setup(P=P, q=np.zeros(m + ns), A=C, l=lo_all, u=hi_all, eps_abs=eps, eps_rel=eps,
                 max_iter=200000, polishing=True, verbose=False)
    solver.warm_start(x=np.concatenate([x0, *s0]))
    t1 = time.perf_counter()
    res = solver.solve()
    t2 = time.perf_counter()
    x = np.maximum(np.asarray(res.x[:m], dtype=np.float64), lower)
    return x, local.value(c + A @ x), int(res.info.iter), t1 - t0, t2 - t1


def solve_bounded(problems: list[dict], with_osqp: bool = True) -> dict:
    """Clarabel (and OSQP) on bounded layer problems; run in a child process by
    :func:`run_bench`. Returns per-solver times (s), objectives, and the process's peak RSS."""
    from .optimize.reference import solve_local_exact
    out = {"clarabel_s": [], "clarabel_f": [], "osqp_setup_s": [], "osqp_solve_s": [],
           "osqp_f": [], "osqp_iter": []}
    for p in problems:
        local, A = _local_of(p)
        t = time.perf_counter()
        _, f = solve_local_exact(local, p["c"], A, p["lower"])
        out["clarabel_s"].append(time.perf_counter() - t)
        out["clarabel_f"].append(f)
        if with_osqp:
            _, f, it, ts, tv = solve_osqp(p)
            out["osqp_setup_s"].append(ts)
            out["osqp_solve_s"].append(tv)
            out["osqp_f"].append(f)
            out["osqp_iter"].append(it)
    out["peak_memory_mb"] = _vm_hwm_mb()
    return out


def _vm_hwm_mb() -> float:
    """This process's own peak RSS (VmHWM, MB). Unlike ``ru_maxrss`` it starts afresh at exec,
    so a spawned child does not report its parent's peak."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return float(line.split()[1]) / 1024.0
    except OSError:
        pass
    return peak_memory_mb()


def _in_subprocess(fn, *args):
    """``fn(*args)`` in a fresh (spawned) process: it does not inherit this process's memory.
    A child that dies (for example killed when memory runs out) raises ``BrokenProcessPool``
    instead of leaving the benchmark waiting."""
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor
    with ProcessPoolExecutor(1, mp_context=mp.get_context("spawn")) as pool:
        return pool.submit(fn, *args).result()


def _portable(path) -> str:
    """A path without the machine's absolute prefix: relative to the working directory when
    inside it, else the file name."""
    p = Path(path)
    try:
        return str(p.resolve().relative_to(Path.cwd().resolve()))
    except ValueError:
        return p.name


def run_bench(spot_file: str | Path, n_scenarios: int = 2, max_clarabel: int = 40,
              config_file: str | Path | None = None, progress: bool = True,
              field_scenarios: int = 1, max_field_clarabel: int = 6) -> dict:
    """Run the benchmark on one spot-data file with a stored 4DRO plan; returns the report dict."""
    from .core.blas import pin_blas_threads
    from .core.config import default_experiment_path, load_experiment_config
    from .core.progress import progress_bar as tqdm
    from .core.store import list_plans
    from .evaluate.replay import replay
    from .evaluate.runner import RunSpec, load_context
    from .model.prediction import Predictor
    from .optimize.ipao import IpaoSettings, run_ipao
    from .optimize.layer import solve_layer

    if "4dro" not in list_plans(spot_file):
        raise IpaoError(f"{spot_file}: no 4DRO plan (run `ipao optimize {spot_file} --method 4dro`)")
    cfg = load_experiment_config(config_file)
    t0 = time.perf_counter()
    # the same loading as an evaluate worker: matrices, plans, scenario length, sampler
    ctx = load_context(RunSpec(str(spot_file), str(config_file or default_experiment_path()), ("4dro",),
                               "study", n_scenarios, cfg.seeds.evaluation))
    load_s = time.perf_counter() - t0
    data, stack, objset = ctx.data, ctx.stack, ctx.objset
    plans = ctx.plans
    scenarios = [ctx.scenario(i) for i in range(n_scenarios)]
    predictor = Predictor("study", data.mean_period_s)
    out: dict = {"spot_file": _portable(spot_file), "phantom": data.name, "machine": machine(),
                 "n_spots": data.n_spots, "n_voxels": data.n_voxels, "nnz_total": stack.nnz,
                 "load_s": load_s}
    pin_blas_threads()
    w = plans["4dro"]
    # warm the numba kernels before timing anything
    stack.dose(0, w)
    # floor: one pass over the plan's nonzeros (all spots, one phase each)
    reps = 5
    ta = time.perf_counter()
    for r in range(reps):
        stack.dose(np.full(data.n_spots, r % stack.n_phases), w)
    floor = (time.perf_counter() - ta) / reps
    tb = time.perf_counter()
    for sc in scenarios:
        replay(stack, data.spots, w, sc, cfg.timing, ctx.plan_spots["4dro"])
    per_replay = (time.perf_counter() - tb) / len(scenarios)
    out["one_pass_floor_s"] = floor
    out["replay_per_scenario_s"] = per_replay
    out["replay_over_floor"] = per_replay / floor
    # IPAO replays, recording every layer problem
    settings = IpaoSettings(solver="newton", max_iter=cfg.budgets.ipao_layer_iterations,
                            lower=cfg.min_spot_weight_mu, predictor=predictor,
                            record_problems=True)
    tc = time.perf_counter()
    for sc in tqdm(scenarios, desc="IPAO replays", disable=not progress):
        run_ipao(stack, data.spots, objset, w, sc, cfg.timing, settings,
                 ctx.plan_spots["4dro"])
    out["ipao_replay_per_scenario_s"] = (time.perf_counter() - tc) / len(scenarios)
    problems = settings.problems
    out["n_layer_problems"] = len(problems)
    out["layer_sizes"] = {"min": int(min(p[1].size for p in problems)),
                          "max": int(max(p[1].size for p in problems)),
                          "mean": float(np.mean([p[1].size for p in problems]))}
    rng = np.random.default_rng(0)
    sub = np.sort(rng.choice(len(problems), min(max_clarabel, len(problems)), replace=False))
    results: dict[str, dict] = {}
    objectives: dict[str, np.ndarray] = {}
    lower = cfg.min_spot_weight_mu
    for method in ("newton", "lbfgs"):
        times, objs = [], []
        for const, spots, phases, x0 in tqdm(problems, desc=f"layer solver {method}",
                                             disable=not progress):
            ts = time.perf_counter()
            res = solve_layer(objset, const, stack, spots, phases, x0, lower, method=method,
                              max_iter=None, rtol=1e-12)
            times.append(time.perf_counter() - ts)
            objs.append(res.objective)
        results[method] = {**_stats_ms(np.array(times)), "problems": "all"}
        objectives[method] = np.asarray(objs)
        if method == "newton":
            newton_times = np.array(times)
    # Clarabel and OSQP on the bounded problems of the subset, in a separate process
    child, with_osqp = _reference_solves(objset, stack, problems, sub, lower,
                                         "bounded layer", progress)
    out["solver_subprocess_peak_memory_mb"] = child["peak_memory_mb"]
    ref = np.asarray(child["clarabel_f"])
    results["clarabel"] = {**_stats_ms(np.array(child["clarabel_s"])), "problems": "subset"}
    if with_osqp:
        total = np.array(child["osqp_setup_s"]) + np.array(child["osqp_solve_s"])
        results["osqp"] = {**_stats_ms(total), "problems": "subset",
                           "solve_only_p50_ms": float(1000 * np.median(child["osqp_solve_s"])),
                           "iterations_median": float(np.median(child["osqp_iter"])),
                           "settings": "eps_abs = eps_rel = 1e-7, polish, warm start"}
    gaps = {m: (objectives[m][sub] - ref) / np.abs(ref) for m in ("newton", "lbfgs")}
    gaps["clarabel"] = np.zeros(ref.size)
    if with_osqp:
        gaps["osqp"] = (np.asarray(child["osqp_f"]) - ref) / np.abs(ref)
    clar_mean = results["clarabel"]["mean_ms"]
    for method, gap in gaps.items():
        results[method]["gap_vs_clarabel_max"] = float(np.max(gap))
        results[method]["gap_vs_clarabel_median"] = float(np.median(gap))
        t_same = results[method]["mean_ms"]
        results[method]["speedup_vs_clarabel"] = clar_mean / t_same if t_same > 0 else float("nan")
    # the study budget (20 iterations) for the default solver, on all problems
    times = []
    for const, spots, phases, x0 in problems:
        ts = time.perf_counter()
        solve_layer(objset, const, stack, spots, phases, x0, lower,
                    method="newton", max_iter=cfg.budgets.ipao_layer_iterations)
        times.append(time.perf_counter() - ts)
    results["newton (study budget)"] = _stats_ms(np.array(times))
    out["layer_solvers"] = results
    if field_scenarios > 0:
        out["field_horizon"] = _field_horizon_bench(ctx, scenarios[:field_scenarios], predictor, w,
                                                    max_field_clarabel, progress)
    # ---- scaling against the physical floor ---------------------------------------------
    bw = memory_bandwidth_gbs(stack)
    out["memory_bandwidth_gbs"] = bw
    nnz_layer = np.array([int(np.sum(stack.indptr[stack.columns(sp_, ph) + 1]
                                     - stack.indptr[stack.columns(sp_, ph)]))
                          for _, sp_, ph, _ in problems])
    m_layer = np.array([p[1].size for p in problems])
    edges = np.unique(np.quantile(nnz_layer, np.linspace(0, 1, 6)))
    rows = []
    for lo_, hi_ in zip(edges[:-1], edges[1:], strict=True):
        sel = (nnz_layer >= lo_) & (nnz_layer <= hi_)
        if not sel.any():
            continue
        floor_ms = 1000 * 8.0 * np.median(nnz_layer[sel]) / (bw * 1e9)
        t_ms = 1000 * float(np.median(newton_times[sel]))
        rows.append({"nnz_median": float(np.median(nnz_layer[sel])),
                     "spots_median": float(np.median(m_layer[sel])), "n": int(sel.sum()),
                     "solve_p50_ms": t_ms, "floor_ms": floor_ms, "ratio_to_floor": t_ms / floor_ms})
    rep_rows = []
    order_nnz = np.diff(stack.indptr[:data.n_spots + 1])  # phase-0 column sizes
    for frac in (0.25, 0.5, 0.75, 1.0):
        k = max(1, int(round(frac * data.n_spots)))
        wk = np.where(np.arange(data.n_spots) < k, w, 0.0)  # the first k spots delivered
        ta = time.perf_counter()
        for sc in scenarios:
            replay(stack, data.spots, wk, sc, cfg.timing)
        t_ms = 1000 * (time.perf_counter() - ta) / len(scenarios)
        nnz = int(order_nnz[:k].sum())
        floor_ms = 1000 * 8.0 * nnz / (bw * 1e9)
        rep_rows.append({"spots": k, "nnz": nnz, "replay_ms": t_ms, "floor_ms": floor_ms,
                         "ratio_to_floor": t_ms / floor_ms})
    out["scaling"] = {"floor": "one pass over the nonzeros (float32 value + int32 row index "
                               "= 8 bytes) at the measured read bandwidth",
                      "layer_solve_vs_nnz": rows, "replay_vs_nnz": rep_rows}
    out["peak_memory_mb"] = peak_memory_mb()
    return out


def _reference_solves(objset, stack, problems, sub, lower: float, what: str,
                      progress: bool) -> tuple[dict, bool]:
    """Clarabel (and OSQP when installed) on the recorded problems ``sub``, as bounded problems
    in a separate process (:func:`solve_bounded`); returns its report and whether OSQP ran."""
    bounded = [bounded_problem(objset, problems[i][0], stack, *problems[i][1:], lower)
               for i in sub]
    try:
        import osqp  # noqa: F401
        with_osqp = True
    except ImportError:
        with_osqp = False
    if progress:
        print(f"Clarabel{' and OSQP' if with_osqp else ''} on {len(sub)} {what} "
              "problems in a subprocess ...", flush=True)
    return _in_subprocess(solve_bounded, bounded, with_osqp), with_osqp


def _field_horizon_bench(ctx, scenarios, predictor, w, max_clarabel: int, progress: bool) -> dict:
    """Section 1b: the field horizon (every remaining layer of the field re-optimized at each
    point, issue 23). Its problems are recorded from IPAO replays with that horizon, then solved
    by the dense projected Newton method and by active-newton (the same iterates, the box QP on
    the spots that can move), with the study budget and to tolerance; Clarabel and OSQP on a
    subset in a subprocess. The replay per scenario is set against the one-layer controller's on
    the same scenarios."""
    from tqdm import tqdm

    from .optimize.ipao import IpaoSettings, run_ipao
    from .optimize.layer import solve_layer

    cfg, data, stack, objset = ctx.cfg, ctx.data, ctx.stack, ctx.objset
    lower = cfg.min_spot_weight_mu
    settings = IpaoSettings(solver="newton", max_iter=cfg.budgets.ipao_layer_iterations,
                            lower=lower, predictor=predictor, horizon="field",
                            record_problems=True)
    one = IpaoSettings(solver="newton", max_iter=cfg.budgets.ipao_layer_iterations, lower=lower,
                       predictor=predictor)
    t_field = t_one = 0.0
    for sc in tqdm(scenarios, desc="IPAO field-horizon replays", disable=not progress):
        ta = time.perf_counter()
        run_ipao(stack, data.spots, objset, w, sc, cfg.timing, settings, ctx.plan_spots["4dro"])
        tb = time.perf_counter()
        run_ipao(stack, data.spots, objset, w, sc, cfg.timing, one, ctx.plan_spots["4dro"])
        t_field += tb - ta
        t_one += time.perf_counter() - tb
    problems = settings.problems
    rep: dict = {"n_problems": len(problems),
                 "spots": {"min": int(min(p[1].size for p in problems)),
                           "max": int(max(p[1].size for p in problems))},
                 "replay_per_scenario_s": t_field / len(scenarios),
                 "replay_over_one_layer": t_field / t_one if t_one > 0 else float("nan")}
    solvers: dict[str, dict] = {}
    objectives: dict[str, np.ndarray] = {}
    for label, method, budget in (("newton (study budget)", "newton", cfg.budgets.ipao_layer_iterations),
                                  ("active-newton (study budget)", "active-newton",
                                   cfg.budgets.ipao_layer_iterations),
                                  ("newton", "newton", None), ("active-newton", "active-newton", None)):
        times, objs = [], []
        for const, spots, phases, x0 in tqdm(problems, desc=f"field horizon {label}",
                                             disable=not progress):
            ts = time.perf_counter()
            res = solve_layer(objset, const, stack, spots, phases, x0, lower, method=method,
                              max_iter=budget, rtol=1e-9 if budget else 1e-12)
            times.append(time.perf_counter() - ts)
            objs.append(res.objective)
        solvers[label] = {**_stats_ms(np.array(times)), "problems": "all",
                          "over_window": int(np.sum(np.array(times) > 1.23))}
        objectives[label] = np.asarray(objs)
    for label in ("newton (study budget)", "active-newton (study budget)", "active-newton"):
        ref = objectives["newton"]
        solvers[label]["gap_vs_dense_max"] = float(np.max((objectives[label] - ref) / np.abs(ref)))
    for label in ("newton (study budget)", "newton"):
        solvers[label.replace("newton", "active-newton", 1)]["speedup_vs_dense"] = (
            solvers[label]["mean_ms"] / solvers[label.replace("newton", "active-newton", 1)]["mean_ms"])
    rng = np.random.default_rng(1)
    sub = np.sort(rng.choice(len(problems), min(max_clarabel, len(problems)), replace=False))
    if sub.size:
        child, with_osqp = _reference_solves(objset, stack, problems, sub, lower,
                                             "field-horizon", progress)
        ref = np.asarray(child["clarabel_f"])
        solvers["clarabel"] = {**_stats_ms(np.array(child["clarabel_s"])), "problems": "subset"}
        gap = (objectives["active-newton"][sub] - ref) / np.abs(ref)
        solvers["active-newton"]["gap_vs_clarabel_max"] = float(np.max(gap))
        if with_osqp:
            total = np.array(child["osqp_setup_s"]) + np.array(child["osqp_solve_s"])
            solvers["osqp"] = {**_stats_ms(total), "problems": "subset",
                               "gap_vs_clarabel_max": float(np.max(
                                   (np.asarray(child["osqp_f"]) - ref) / np.abs(ref)))}
    rep["solvers"] = solvers
    return rep


def format_bench(rep: dict) -> str:
    m = rep["machine"]
    lines = [f"ipao bench on {rep['phantom']} ({rep['n_spots']} spots, {rep['nnz_total']:,d} nonzeros) — "
             f"{m['cpu']}, {m['cores']} cores",
             f"  replay per scenario {rep['replay_per_scenario_s'] * 1000:.1f} ms = "
             f"{rep['replay_over_floor']:.2f} x one-pass floor ({rep['one_pass_floor_s'] * 1000:.1f} ms)",
             f"  IPAO replay per scenario {rep['ipao_replay_per_scenario_s']:.2f} s "
             f"({rep['n_layer_problems']} layer problems recorded, "
             f"{rep['layer_sizes']['min']}-{rep['layer_sizes']['max']} spots)",
             "",
             f"  {'solver':<22s} {'p50 ms':>8s} {'p99 ms':>8s} {'max ms':>8s} {'gap max':>10s} {'speed-up':>9s}"]
    for name, r in rep["layer_solvers"].items():
        gap = r.get("gap_vs_clarabel_max", float("nan"))
        sp = r.get("speedup_vs_clarabel", float("nan"))
        lines.append(f"  {name:<22s} {r['p50_ms']:8.1f} {r['p99_ms']:8.1f} {r['max_ms']:8.1f} "
                     f"{gap:10.2e} {sp:9.1f}")
    sc = rep.get("scaling")
    if sc:
        lines.append(f"\n  scaling (floor: one pass over the nonzeros at "
                     f"{rep['memory_bandwidth_gbs']:.1f} GB/s)")
        for r in sc["layer_solve_vs_nnz"]:
            lines.append(f"    layer {r['nnz_median']:>10,.0f} nnz ({r['spots_median']:.0f} spots): "
                         f"{r['solve_p50_ms']:7.2f} ms = {r['ratio_to_floor']:6.1f} x floor "
                         f"({r['floor_ms']:.2f} ms)")
        for r in sc["replay_vs_nnz"]:
            lines.append(f"    replay {r['nnz']:>11,d} nnz ({r['spots']} spots): "
                         f"{r['replay_ms']:7.1f} ms = {r['ratio_to_floor']:6.2f} x floor "
                         f"({r['floor_ms']:.1f} ms)")
    fh = rep.get("field_horizon")
    if fh:
        lines.append(f"\n  field horizon: {fh['n_problems']} problems ({fh['spots']['min']}-"
                     f"{fh['spots']['max']} spots); replay {fh['replay_per_scenario_s']:.1f} s per "
                     f"scenario = {fh['replay_over_one_layer']:.1f} x the one-layer controller's")
        for name, r in fh["solvers"].items():
            lines.append(f"    {name:<30s} p50 {r['p50_ms']:8.1f}  p99 {r['p99_ms']:8.1f}  max "
                         f"{r['max_ms']:8.1f} ms" + (f"  {r['over_window']} over 1230 ms"
                                                     if "over_window" in r else ""))
    lines.append(f"\n  peak memory {rep['peak_memory_mb']:.0f} MB (solver subprocess "
                 f"{rep.get('solver_subprocess_peak_memory_mb', float('nan')):.0f} MB)")
    return "\n".join(lines)


def write_bench(rep: dict, path: str | Path) -> None:
    from .core.atomic import atomic_output
    from .core.provenance import git_commit

    rep = {**rep, "commit": git_commit(),
           "date": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
    with atomic_output(path) as fh:
        json.dump(rep, fh, indent=1)
