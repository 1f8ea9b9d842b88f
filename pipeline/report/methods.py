"""How the report names, orders and colours the methods; shared by the tables and the figures.

A row's label is its method, with the predictor appended for IPAO runs with a non-study
predictor (:func:`method_label`); :data:`METHOD_ORDER` is the order of rows and legends,
:data:`LABELS` the long names, :data:`COLORS` one colour per label.

The ablation figure colours each row by the axis of the study it varies (the axes are named
with the keys of ``ipao.core.config.IpaoVariant``; ``data`` is a whole study run on other spot
data or plans): :data:`AXIS_ORDER`, :data:`AXIS_LABELS`, :data:`AXIS_COLORS`. The study's own
controller has IPAO's colour, the predictor the oracle's and the horizon IPAO-field's, so the
ablation figure and the method figures agree.
"""

from __future__ import annotations

METHOD_ORDER = ["4dro", "ipo", "ipro", "ipao", "ipao-field", "ipao-oracle", "ipao-adaptive-period",
                "imported", "ipao-from-imported"]
#: Rows a results file may hold besides the study's four methods: a planning system's plan
#: (``ipao import --plan``, evaluated with ``-m imported``).
STORED_PLAN_METHODS = ["imported"]
LABELS = {"4dro": "4DRO", "ipo": "IPO", "ipro": "IPRO", "ipao": "IPAO",
          "ipao-field": "IPAO-field (rest of the field as horizon)",
          "ipao-oracle": "IPAO (oracle)", "ipao-adaptive-period": "IPAO (adaptive period)",
          "imported": "imported plan (planning system)",
          "ipao-from-imported": "IPAO from the imported plan"}
COLORS = {"4dro": "#4c72b0", "ipo": "#dd8452", "ipro": "#55a868", "ipao": "#c44e52",
          "ipao-field": "#da8bc3", "ipao-oracle": "#8172b3", "ipao-adaptive-period": "#937860",
          "imported": "#8c8c8c", "ipao-from-imported": "#e377c2"}

AXIS_ORDER = ["study", "predictor", "horizon", "start plan", "rest-dose model", "timing",
              "layer problem", "dose model", "data", "other"]
AXIS_LABELS = {"study": "the study's IPAO (4DRO start, study predictor, next layer)",
               "predictor": "predictor", "horizon": "horizon", "start plan": "start plan",
               "rest-dose model": "rest-dose model (dose beyond the horizon, future cycles)",
               "timing": "timing (re-timing, first layer)",
               "layer problem": "layer problem (robust layer, trust region, iterations)",
               "dose model": "dose model (the objective over setup / range error doses)",
               "data": "data (spot data or plans changed)", "other": "not in data/ablations.toml"}
AXIS_COLORS = {"study": COLORS["ipao"], "predictor": COLORS["ipao-oracle"],
               "horizon": COLORS["ipao-field"], "start plan": "#55a868",
               "rest-dose model": "#dd8452", "timing": "#64b5cd", "layer problem": "#ccb974",
               "dose model": "#9467bd",
               "data": "#4c72b0", "other": "#8c8c8c"}


def method_label(method: str, predictor: str) -> str:
    """Row label: IPAO runs with a non-study predictor get the predictor appended; IPAO
    started from another stored plan (run tag ``study-from-<plan>``) is ``ipao-from-<plan>``."""
    if method == "ipao" and predictor.startswith("study-from-"):
        return "ipao-from-" + predictor[len("study-from-"):]
    if method == "ipao" and predictor and predictor != "study":
        return f"ipao-{predictor}"
    return method
