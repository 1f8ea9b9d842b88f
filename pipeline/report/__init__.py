"""Report: tables and figures from evaluated results.

Owns the summary tables (:mod:`.tables`: percentiles, IQR, bootstrap intervals) and the study's
figures (:mod:`.figures`, docs/method.md §10); how both name, order and colour the methods is
:mod:`.methods`.

May import: :mod:`ipao.core`, :mod:`ipao.model`, :mod:`ipao.dose`, :mod:`ipao.optimize`,
:mod:`ipao.evaluate`.
"""
