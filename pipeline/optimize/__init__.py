"""Plan optimizers: 4DRO, IPO, IPRO, the per-layer IPAO subproblem, solvers, exact references.

Modules (import them directly; this package imports nothing on its own):

* :mod:`ipao.optimize.problem` — the chain rule through the dose-influence matrices
  (:class:`FixedTiming`, :class:`ScenarioSet`, :class:`LayerProblem`, aggregators);
* :mod:`ipao.optimize.solvers` — L-BFGS-B with a relative stopping test, projected Newton with an
  exact box QP;
* :mod:`ipao.optimize.fourdro`, :mod:`ipao.optimize.ipo`, :mod:`ipao.optimize.ipro` — the methods;
* :mod:`ipao.optimize.layer` — :func:`solve_layer`, the IPAO per-layer subproblem;
* :mod:`ipao.optimize.reference` — cvxpy + Clarabel exact models (small instances);
* :mod:`ipao.optimize.run` — :func:`optimize_file` (used by ``ipao optimize``) and
  :func:`plan_objectives` (the numbers that compare the methods).
"""
