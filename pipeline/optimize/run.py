"""Orchestration of the plan optimizers, as ``ipao optimize`` runs them.

:func:`optimize_file` reads a spot-data file, runs 4DRO first when another method needs its
weights (or reuses a stored 4DRO plan made with the same configuration and budget), then IPO and
IPRO from the 4DRO weights on the 4DRO plan's spot set (spot filtering, docs/method.md §7.1.1),
and stores every plan in the spot file's sidecar (:func:`ipao.core.store.write_plan`) with its
spot set, history and provenance. :func:`plan_objectives` gives the numbers that compare the methods:
the objective in the nominal scenario, in the worst phase (the 4DRO objective) and the worst
case over IPRO's scenarios.
"""

from __future__ import annotations

import time
from collections.abc import Iterable
from pathlib import Path

import numpy as np

from ..core.config import ExperimentConfig, config_hash
from ..core.errors import IpaoError, StoreError
from ..core.provenance import provenance
from ..core.store import (
    Plan,
    SpotData,
    check_plans_dir,
    plan_file,
    read_plan,
    read_robust_stack,
    read_spot_data,
    write_plan,
)
from ..dose.generate import d2_gy
from ..dose.products import PhaseStack
from .common import (
    Budget,
    ipro_timing,
    nominal_timing,
    restrict_to_spots,
    scatter_weights,
    uniform_start,
)
from .fourdro import FourDROResult, at_bound_fraction, fourdro, fourdro_problem
from .ipo import ipo
from .ipro import ipro, ipro_problem
from .objectives import ObjectiveSet
from .problem import FixedPhaseProblem, RobustRows

METHODS = ("4dro", "ipo", "ipro")


def parse_methods(text: str | Iterable[str]) -> list[str]:
    """``"all"``, one method or a comma-separated list -> methods in run order.

    Raises :class:`IpaoError` (one line) for an unknown name.
    """
    items = [t.strip().lower() for t in (text.split(",") if isinstance(text, str) else text)]
    items = [t for t in items if t]
    if not items:
        raise IpaoError(f"no method given (known: {'|'.join(METHODS)}|all)")
    out: set[str] = set()
    for t in items:
        if t == "all":
            out.update(METHODS)
        elif t in METHODS:
            out.add(t)
        else:
            raise IpaoError(f"unknown method '{t}' (known: {'|'.join(METHODS)}|all)")
    return [m for m in METHODS if m in out]


def check_plan_outputs(path: str | Path, methods: Iterable[str], fourdro_name: str = "4dro",
                       inputs: Iterable[str | Path | None] = ()) -> list[Path]:
    """The plan files that optimizing ``methods`` of spot file ``path`` writes, checked before any
    work: the spot file is only read (it may be read-only); the plans go to its sidecar
    directory, which must be a writable directory (or creatable) and whose plan files must be
    replaceable (:func:`ipao.core.atomic.check_output_path`). Raises :class:`IpaoError`."""
    from ..core.atomic import check_output_path
    path = Path(path)
    check_plans_dir(path)
    files = [plan_file(path, fourdro_name if m == "4dro" else m) for m in methods]
    for f in files:
        check_output_path(f, inputs=[path, *inputs], what="plan file")
    return files


def check_weights(x: np.ndarray, cfg: ExperimentConfig, method: str,
                  spots: np.ndarray | None = None) -> np.ndarray:
    """Finite weights with the bound l enforced on the plan's spots (``spots``, default all);
    spots outside the plan stay exactly 0."""
    x = np.asarray(x, dtype=np.float64)
    if not np.all(np.isfinite(x)):
        raise RuntimeError(f"{method}: non-finite weights")  # a bug, not a user error
    # rounding in a solver may leave a weight an ulp below the bound
    if spots is None:
        return np.maximum(x, cfg.min_spot_weight_mu)
    out = np.zeros_like(x)
    out[spots] = np.maximum(x[spots], cfg.min_spot_weight_mu)
    return out


# --------------------------------------------------------------------------------------------
# comparison of plans
# --------------------------------------------------------------------------------------------


def plan_objectives(data: SpotData, cfg: ExperimentConfig, plans: dict[str, np.ndarray],
                    stack: PhaseStack | None = None, objset: ObjectiveSet | None = None,
                    robust_rows: RobustRows | None = None) -> dict[str, dict]:
    """Objective numbers of each plan, for comparing methods.

    Per method:

    * ``nominal``: total objective of the 4D dose in the nominal scenario, with the plan's own
      timing (``nominal_terms``: per term);
    * ``worst_phase``: the 4DRO objective, max over phases of the robust terms of the static
      phase dose plus the non-robust terms of the reference phase (``worst_phase_terms``: per
      term, robust ones in the worst phase; ``worst_phase_index``);
    * ``ipro_worst``: the worst case over IPRO's scenarios (nominal + sampled) of the robust
      terms plus the non-robust terms of the nominal scenario, the plan's own timing.

    The study's expectations: IPO has the lowest ``nominal``, 4DRO the lowest ``worst_phase``,
    IPRO the lowest ``ipro_worst``.
    """
    stack = PhaseStack(data.dose_influence) if stack is None else stack
    objset = ObjectiveSet.from_spot_data(cfg, data) if objset is None else objset
    rr = RobustRows(stack, objset) if robust_rows is None else robust_rows
    nom_t, ipro_t = nominal_timing(data, cfg), ipro_timing(data, cfg)
    fd = fourdro_problem(stack, objset, data.reference_phase, robust_rows=rr)
    out = {}
    for method, x in plans.items():
        x = np.asarray(x, dtype=np.float64)
        nom = FixedPhaseProblem(stack, objset, nom_t.phases(x)[0])
        nominal = nom.terms(x)
        dose = nom.dose(x)
        # OAR realism check (issue 14): heart and esophagus D2 in the nominal scenario
        d2 = {roi: 100.0 * d2_gy(dose[data.rois[roi]], data.voxel_volume[data.rois[roi]])
              / cfg.prescription_gy for roi in ("heart", "esophagus") if roi in data.rois}
        j, wterms = fd.worst_terms(x)
        ip = ipro_problem(stack, objset, ipro_t.phases(x), cfg.robust.power_mean_exponent, rr)
        out[method] = {"nominal": float(nominal.sum()), "nominal_terms": nominal,
                       "worst_phase": fd.worst_case(x), "worst_phase_terms": wterms,
                       "worst_phase_index": j, "ipro_worst": ip.worst_case(x),
                       "ipro_power_mean": ip.value(x), "nominal_d2_percent": d2}
    return out


# --------------------------------------------------------------------------------------------
# running and storing
# --------------------------------------------------------------------------------------------


def _bar(progress: bool, total: int, desc: str):
    if not progress:
        return None
    from ..core.progress import progress_bar
    return progress_bar(total=total, desc=desc, unit="it", leave=False)


def _base_attrs(method: str, cfg: ExperimentConfig, budget: Budget, wall_s: float,
                iterations: int, solver: str, objective: float) -> dict:
    attrs = provenance(method=method, config_hash=config_hash(cfg), wall_s=float(wall_s),
                       iterations=int(iterations), solver=solver, objective=float(objective),
                       min_spot_weight_mu=float(cfg.min_spot_weight_mu),
                       seed_ipro=int(cfg.seeds.ipro), seed_evaluation=int(cfg.seeds.evaluation))
    attrs.update(budget.as_attrs())
    return attrs


def _stored_fourdro(path: Path, cfg: ExperimentConfig, budget: Budget, n_spots: int):
    try:
        plan = read_plan(path, "4dro", n_spots)
    except StoreError:
        return None
    a = plan.attrs
    if a.get("config_hash") != config_hash(cfg) or a.get("budget") != budget.kind:
        return None
    if np.any(plan.weights[plan.spot_index] < cfg.min_spot_weight_mu):
        return None
    if cfg.filtering.enabled != (plan.spots is not None):
        return None
    return plan


def optimize_file(path: str | Path, methods: str | Iterable[str] = "all",
                  budget: str = "default", experiment_cfg: ExperimentConfig | None = None,
                  progress: bool = True, reuse_fourdro: bool = True,
                  fourdro_name: str = "4dro") -> dict:
    """Optimize the plans ``methods`` of spot-data file ``path`` and store them beside it
    (``<stem>.plans/<method>.h5``; the spot file itself is only read).

    Parameters
    ----------
    path : HDF5 spot-data file (``ipao generate`` or another planning system)
    methods : ``"all"`` or names among 4dro, ipo, ipro (a list or comma-separated)
    budget : ``"study"``, ``"converge"`` or ``"default"`` (= ``budgets.default`` of the config)
    experiment_cfg : ExperimentConfig (default ``data/experiment.toml``)
    progress : show tqdm progress bars
    reuse_fourdro : when IPO/IPRO run without 4DRO, reuse a stored 4DRO plan made with the same
        configuration hash and budget (else 4DRO is run and stored too)

    Returns
    -------
    dict with ``methods`` (per method: objective, wall_s, iterations, solver, reused),
    ``comparison`` (:func:`plan_objectives`), ``term_names``, ``budget``, ``config_hash``.
    """
    from ..core.config import load_experiment_config
    cfg = load_experiment_config() if experiment_cfg is None else experiment_cfg
    wanted = parse_methods(methods)
    if fourdro_name != "4dro" and list(wanted) != ["4dro"]:
        # IPO and IPRO always start from the plan named 4dro
        raise IpaoError("storing 4DRO under another name works with --method 4dro only")
    if not fourdro_name.replace("-", "").replace("_", "").isalnum():
        raise IpaoError(f"plan name '{fourdro_name}': letters, digits, '-' and '_' only")
    bud = Budget.from_config(budget, cfg)
    path = Path(path)
    check_plan_outputs(path, wanted, fourdro_name)  # refused now, not after minutes of work
    data = read_spot_data(path)
    stack = PhaseStack(data.dose_influence)
    # share the stack's memory instead of holding the matrices twice
    data.dose_influence = [stack.phase_matrix(p) for p in range(stack.n_phases)]
    objset = ObjectiveSet.from_spot_data(cfg, data)
    rr = RobustRows(stack, objset)
    lower = cfg.min_spot_weight_mu
    n_grid = data.n_spots
    summary: dict = {"methods": {}, "budget": bud.kind, "config_hash": config_hash(cfg),
                     "term_names": objset.names}
    plans: dict[str, np.ndarray] = {}

    need_fourdro = "4dro" in wanted or any(m in wanted for m in ("ipo", "ipro"))
    x_fd = None
    plan_spots = None  # the 4DRO plan's spot set (None: every grid spot)
    if need_fourdro:
        stored = (_stored_fourdro(path, cfg, bud, data.n_spots)
                  if reuse_fourdro and "4dro" not in wanted else None)
        if stored is not None:
            x_fd = stored.weights
            plan_spots = stored.spots
            summary["methods"]["4dro"] = {"objective": float(stored.attrs.get("objective", np.nan)),
                                          "wall_s": 0.0, "iterations": 0, "reused": True,
                                          "solver": str(stored.attrs.get("solver", "")),
                                          "at_bound": at_bound_fraction(x_fd, lower,
                                                                        stored.spots)}
        else:
            x_fd, plan_spots, summary["methods"]["4dro"] = _run_fourdro(
                path, fourdro_name, stack, objset, data, cfg, bud, rr, progress)
        plans["4dro"] = x_fd
    summary["spots"] = {"grid": n_grid, "plan": n_grid if plan_spots is None
                        else int(plan_spots.size), "filtering": bool(cfg.filtering.enabled)}

    # IPO, IPRO and the comparison work on the plan's spot set only (docs/method.md §6): the are not variables, not delivered and take no delivery time
    # removed spots are not variables, not delivered and take no delivery time. The restricted
    # stack shares the file's buffers (copying the kept columns cost P114 3.3 GB at the peak),
    # so the restricted SpotData carries no matrices of its own: every product goes through it.
    if plan_spots is not None:
        data = restrict_to_spots(data, plan_spots, matrices=[])
        del rr
        stack = stack.restricted(plan_spots)
        rr = RobustRows(stack, objset)

    def on_plan(w):
        return w if plan_spots is None else w[plan_spots]

    for method in ("ipo", "ipro"):
        if method not in wanted:
            continue
        total = None if bud.converge else bud.updates * bud.iterations_per_update
        bar = _bar(progress, total, f"{data.name} {method.upper()}")
        cb = (lambda x, f, bar=bar: bar.update(1)) if bar else None
        t0 = time.perf_counter()
        if method == "ipo":
            res = ipo(data, cfg, stack, objset, on_plan(x_fd), bud, on_iter=cb)
            extra = {}
        else:
            res, worst = ipro(data, cfg, stack, objset, on_plan(x_fd), bud, on_iter=cb,
                              robust_rows=rr)
            extra = {"worst_case_objective": float(worst),
                     "n_scenarios": 1 + cfg.robust.ipro_sampled_scenarios,
                     "power_mean_exponent": float(cfg.robust.power_mean_exponent)}
        if bar:
            bar.close()
        x = res.x if plan_spots is None else scatter_weights(res.x, plan_spots, n_grid)
        x = check_weights(x, cfg, method, plan_spots)
        solver = "L-BFGS-B (scipy), time-structure updates"
        attrs = _base_attrs(method, cfg, bud, time.perf_counter() - t0, res.iterations, solver,
                            res.objective)
        attrs.update(extra)
        attrs["updates"] = int(res.updates)
        attrs["warm_start"] = "4dro"
        at_bound = at_bound_fraction(x, lower, plan_spots)
        attrs.update(_spot_attrs(cfg, n_grid, plan_spots, at_bound))
        write_plan(path, Plan(method, x, attrs, {
            "objective_history": res.history, "update_start": res.update_start,
            "update_objective": res.update_objective, "phase_changes": res.phase_changes},
            plan_spots))
        summary["methods"][method] = {"objective": res.objective, "wall_s": res.wall_s,
                                      "iterations": res.iterations, "reused": False,
                                      "solver": solver, "at_bound": at_bound, **extra}
        plans[method] = x

    shown = {m: on_plan(plans[m]) for m in METHODS
             if m in plans and (m in wanted or m == "4dro")}
    summary["comparison"] = plan_objectives(data, cfg, shown, stack, objset, rr)
    return summary


def _spot_attrs(cfg: ExperimentConfig, n_grid: int, spots: np.ndarray | None,
                at_bound: float) -> dict:
    return {"n_grid_spots": int(n_grid), "n_plan_spots": int(n_grid if spots is None
                                                             else spots.size),
            "filtering_enabled": bool(cfg.filtering.enabled),
            "filter_threshold_mu": float(cfg.filtering.threshold_mu),
            "filter_checkpoints": np.asarray(cfg.filtering.checkpoints, dtype=np.int64),
            "at_bound_fraction": float(at_bound)}


def _run_fourdro(path: Path, name: str, stack: PhaseStack, objset: ObjectiveSet, data: SpotData,
                 cfg: ExperimentConfig, bud: Budget, rr: RobustRows, progress: bool,
                 extra_attrs: dict | None = None):
    """Run 4DRO over every scenario of ``stack`` (the 10 phases; for ``4dro-robust`` also the
    error scenarios' phases after them) and store the plan as ``name``; returns ``(weights,
    plan spots, summary entry)``. The uniform start is taken on the reference phase, one of the
    10 nominal phases every such stack begins with."""
    lower = cfg.min_spot_weight_mu
    total = bud.fourdro_iterations if not bud.converge else None
    bar = _bar(progress, total, f"{data.name} {name.upper()}")
    res: FourDROResult = fourdro(stack, objset, data.reference_phase, lower,
                                 uniform_start(stack, data, cfg), bud,
                                 on_iter=(lambda x, f: bar.update(1)) if bar else None,
                                 robust_rows=rr, filtering=cfg.filtering)
    if bar:
        bar.close()
    plan_spots = res.spots
    x_fd = check_weights(res.x, cfg, name, plan_spots)
    solver = "L-BFGS-B (scipy) on log-sum-exp smoothed minimax, temperature continuation"
    attrs = _base_attrs(name, cfg, bud, res.wall_s, res.iterations, solver, res.objective)
    attrs["formulation"] = ("min max_s R(P^s x) + N(P^ref x), max -> log-sum-exp with "
                            "mu = eps * max_s R_s, eps continuation")
    attrs["start"] = "uniform weight, mean CTV dose of the reference phase = prescription"
    attrs["reference_phase"] = int(data.reference_phase)
    attrs["final_certificate"] = float(res.stage_certificate[-1]) \
        if res.stage_certificate.size else float("nan")
    at_bound = at_bound_fraction(x_fd, lower, plan_spots)
    attrs.update(_spot_attrs(cfg, data.n_spots, plan_spots, at_bound))
    attrs.update(extra_attrs or {})
    arrays = {"objective_history": res.history, "smooth_history": res.smooth_history,
              "robust_per_phase": res.robust_per_phase, "stage_eps": res.stage_eps,
              "stage_iterations": res.stage_iterations,
              "stage_certificate": res.stage_certificate}
    if plan_spots is not None:
        attrs["filter_below_threshold_first"] = float(res.below_threshold_first)
        arrays["filter_removed"] = res.filter_removed
    write_plan(path, Plan(name, x_fd, attrs, arrays, plan_spots))
    entry = {"objective": res.objective, "wall_s": res.wall_s, "iterations": res.iterations,
             "reused": False, "solver": solver, "at_bound": at_bound}
    if plan_spots is not None:
        entry["below_threshold_first"] = res.below_threshold_first
        entry["filter_removed"] = res.filter_removed.tolist()
    return x_fd, plan_spots, entry


#: The error scenarios and breathing phases ``4dro-robust`` is robust to by default: the usual
#: lung set on the end-inhale and end-exhale phases, beside the 10 nominal phases (all 10 phases
#: of 8 error scenarios would hold 9 spot files in memory: 17 GB for P101, more than a
#: 24 GB workstation can optimize on; docs/method.md §7.6).
ROBUST_ERRORS = "lung"
ROBUST_PHASES = (0, 5)


def optimize_fourdro_robust(path: str | Path, budget: str = "default",
                            experiment_cfg: ExperimentConfig | None = None, progress: bool = True,
                            errors: str = ROBUST_ERRORS,
                            phases: tuple[int, ...] = ROBUST_PHASES) -> dict:
    """The clinical start (issue 36 item 3): 4DRO robust to the breathing phases and to setup
    and range errors together, the worst case over the 10 nominal phases and the phases
    ``phases`` of every error scenario of ``errors`` (their perturbed dose stored by ``ipao
    generate --uncertainty``), with 4DRO's spot filtering; stored as plan ``4dro-robust``.

    Returns a summary like :func:`optimize_file`'s (``methods["4dro-robust"]``).
    """
    from ..core.config import load_experiment_config
    from ..core.errors import ConfigError
    from ..core.schema import N_PHASES
    from ..dose.uncertainty import scenario_list

    cfg = load_experiment_config() if experiment_cfg is None else experiment_cfg
    try:
        scen = scenario_list(errors)
    except ConfigError as exc:
        raise IpaoError(str(exc)) from None
    phases = tuple(sorted(set(int(p) for p in phases)))
    if not phases or phases[0] < 0 or phases[-1] >= N_PHASES:
        raise IpaoError(f"--robust-phases: phases 0-{N_PHASES - 1}, got {list(phases)}")
    bud = Budget.from_config(budget, cfg)
    path = Path(path)
    check_plan_outputs(path, ["4dro"], "4dro-robust")
    data = read_spot_data(path, matrices=False)
    # one buffer for the nominal phases and the error scenarios' phases: the stack shares it
    # (read_robust_stack refuses a scenario not stored before it reads any matrix)
    stack = PhaseStack(read_robust_stack(path, [e.name for e in scen], phases))
    objset = ObjectiveSet.from_spot_data(cfg, data)
    rr = RobustRows(stack, objset)
    extra = {"robust_errors": ",".join(e.name for e in scen),
             "robust_phases": ",".join(str(p) for p in phases),
             "robust_scenarios": int(stack.n_phases),
             "robust_formulation": "worst case of the robust terms over the 10 nominal phases and "
                                   "each error scenario's phases robust_phases"}
    # the stack's first 10 phases are the nominal ones: the uniform start on the reference
    # phase is 4DRO's
    x, spots, entry = _run_fourdro(path, "4dro-robust", stack, objset, data, cfg, bud, rr,
                                   progress, extra)
    return {"methods": {"4dro-robust": entry}, "budget": bud.kind, "config_hash": config_hash(cfg),
            "term_names": objset.names,
            "spots": {"grid": data.n_spots, "plan": data.n_spots if spots is None else int(spots.size),
                      "filtering": bool(cfg.filtering.enabled)}, **extra}
