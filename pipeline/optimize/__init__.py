"""Plan optimizers: 4DRO, IPO, IPRO, the per-layer IPAO subproblem, solvers, exact references.

May import: :mod:`ipao.core`, :mod:`ipao.model`, :mod:`ipao.dose`.

Modules (import them directly; this package imports nothing on its own):

* :mod:`ipao.optimize.objectives` — objective terms, value and gradient in dose space;
* :mod:`ipao.optimize.common` — budgets, the uniform start, scenario timing;
* :mod:`ipao.optimize.time_structure` — the time-structure loop of IPO and IPRO;
* :mod:`ipao.optimize.ipao` — the IPAO controller (per-layer re-optimization during delivery);

* :mod:`ipao.optimize.local_objective` — an objective restricted to a problem's rows (fused
  value, gradient and Hessian diagonal for small problems);
* :mod:`ipao.optimize.problem` — the chain rule through the dose-influence matrices for whole
  plans (:class:`FixedPhaseProblem`, :class:`ScenarioSet`, aggregators);
* :mod:`ipao.optimize.layer_problem` — the IPAO re-optimization problem over the spots of a
  horizon with the rest of the dose constant (:class:`LayerProblem`), its chain rule;
* :mod:`ipao.optimize.solvers` — L-BFGS-B with a relative stopping test, projected Newton;
* :mod:`ipao.optimize.box_qp` — the exact box QP of the Newton steps (primal-dual and primal
  active-set methods);
* :mod:`ipao.optimize.active_newton` — projected Newton for horizons of many layers (the box QP
  on the spots that can still move), anytime under a deadline;
* :mod:`ipao.optimize.rest_dose` — the dose the IPAO controller holds constant beyond the horizon;
* :mod:`ipao.optimize.fourdro`, :mod:`ipao.optimize.ipo`, :mod:`ipao.optimize.ipro` — the methods;
* :mod:`ipao.optimize.layer` — :func:`solve_layer`, the IPAO per-layer subproblem;
* :mod:`ipao.optimize.reference` — cvxpy + Clarabel exact models (small instances);
* :mod:`ipao.optimize.run` — :func:`optimize_file` (used by ``ipao optimize``) and
  :func:`plan_objectives` (the numbers that compare the methods).
"""
