"""The time-structure loop of IPO and IPRO (docs/method.md §7.4).

Spot phases depend on the weights through the delivery times. The loop repeats N times: compute
start times and phases from the current weights, then run a fixed-timing solve
(``iterations_per_update`` iterations) from the current weights. It takes a function building
the fixed-timing problem from the current phases of every scenario, so IPO (one scenario) and
IPRO (40) share it.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from .common import Budget, ScenarioPhases
from .layer_problem import LayerProblem
from .solvers import lbfgsb, projected_newton


@dataclass
class LoopResult:
    x: np.ndarray
    objective: float             # objective under the final weights' own timing
    iterations: int
    wall_s: float
    history: np.ndarray          # objective after every iteration (timing of that update)
    update_start: np.ndarray     # index into history where each update begins
    update_objective: np.ndarray  # objective right after each re-timing (before solving)
    phase_changes: np.ndarray    # spots whose phase changed at each update (any scenario)
    updates: int


def solve_fixed(problem, x0: np.ndarray, lower: float, max_iter: int, rtol: float | None,
                method: str = "lbfgs", on_iter=None):
    """One fixed-timing solve: L-BFGS-B (the study's), or the exact projected Newton method on
    the dense reduced Hessian (``"newton"``, small problems only: it forms an n x n matrix)."""
    if method == "newton":
        lp = LayerProblem(problem.objset, np.zeros(problem.stack.n_vox) if problem.constant is None
                          else problem.constant, problem.stack, problem.spots, problem.phases)
        return projected_newton(lp, x0, lower, max_iter=max_iter,
                                rtol=1e-14 if rtol is None else rtol, on_iter=on_iter)
    return lbfgsb(problem.value_grad, x0, lower, max_iter=max_iter, rtol=rtol, on_iter=on_iter)


def time_structure_loop(timing: ScenarioPhases, build: Callable[[list[np.ndarray]], object],
                        x0: np.ndarray, lower: float, budget: Budget,
                        on_iter: Callable[[np.ndarray, float], None] | None = None,
                        objective_of: Callable[[object, np.ndarray], float] | None = None,
                        solver: str = "lbfgs") -> LoopResult:
    """Time-structure updates around fixed-timing solves (IPO and IPRO).

    ``build(phases_per_scenario)`` returns a problem with ``value`` and ``value_grad`` (the
    objective recorded in the history); ``objective_of(problem, x)`` is the objective recorded
    at each re-timing and at the end (default ``problem.value``).
    ``study``: exactly ``budget.updates`` updates of ``budget.iterations_per_update`` iterations;
    ``converge``: each solve to ``budget.rtol``, updates until no spot changes phase (at most
    ``budget.updates``). ``solver``: see :func:`solve_fixed`.
    """
    t0 = time.perf_counter()
    objective_of = objective_of or (lambda p, x: p.value(x))
    x = np.maximum(np.asarray(x0, dtype=np.float64), lower)
    history: list[float] = []
    starts, upd_obj, changes = [], [], []
    prev = None
    iterations = 0
    u = 0
    for u in range(budget.updates):  # noqa: B007
        phases = timing.phases(x)
        n_changed = (int(sum(np.count_nonzero(a != b) for a, b in zip(phases, prev, strict=True)))
                     if prev is not None else -1)
        if budget.converge and n_changed == 0:
            break
        prev = phases
        changes.append(n_changed)
        problem = build(phases)
        upd_obj.append(objective_of(problem, x))
        starts.append(len(history))

        def record(xi, f):
            history.append(f)  # the solver's objective at the accepted iterate
            if on_iter is not None:
                on_iter(xi, f)

        res = solve_fixed(problem, x, lower, budget.iterations_per_update, budget.rtol,
                          solver, on_iter=record)
        x = res.x
        iterations += res.iterations
    final = objective_of(build(timing.phases(x)), x)
    return LoopResult(x, final, iterations, time.perf_counter() - t0, np.array(history),
                      np.array(starts, dtype=np.int64), np.array(upd_obj),
                      np.array(changes, dtype=np.int64), len(changes))


