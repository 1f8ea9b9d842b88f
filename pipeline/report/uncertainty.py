"""The study under setup and range errors (issue 36; docs/method.md §9): one table, one figure.

Every error scenario is one ``ipao evaluate --uncertainty NAME`` run into the same folder, its
files named ``scenarios_<family tag>-<scenario>.csv`` (the nominal: ``scenarios_<family tag>.csv``),
on the same first N breathing scenarios of the evaluation seed: common random numbers across
error scenarios. A *family* is one set of runs that share their controller: the study's methods
(``study``), IPAO from the robust 4DRO plan (``study-from-4dro-robust``), the error-aware IPAO
(``model-range``). The table has one row per phantom x error scenario x method, and per method
a ``worst`` row (the lowest D98 p5 and the largest IQR over the error scenarios).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from ..core.atomic import save_figure_atomic
from ..core.errors import IpaoError
from .beyond import _iqr, _read


@dataclass(frozen=True)
class Family:
    """Runs of one controller set: their tag and the label of each method in the table."""

    tag: str
    labels: dict  # method in the CSV -> label in the table


#: The families of ``make beyond``'s uncertainty runs.
FAMILIES = (
    Family("study", {"4dro": "4dro", "ipo": "ipo", "ipro": "ipro", "ipao": "ipao",
                     "4dro-robust": "4dro-robust"}),
    Family("study-from-4dro-robust", {"ipao": "ipao-from-4dro-robust"}),
    Family("model-range", {"ipao": "ipao-model-range"}),
)

COLUMNS = ["phantom", "uncertainty", "method", "scenarios", "n_errors", "d98_p5", "d98_iqr", "d98_mean",
           "d2_mean", "heart_d2_mean", "lung_d2_mean", "esophagus_d2_mean",
           "ipao_minus_ipro_d98_p5", "ipao_iqr_rel_ipro", "p5_advantage_left",
           "solve_ms_p50", "solve_ms_p99", "solve_ms_max", "over_window"]
#: The energy-switch time a layer solve must fit (docs/method.md §5), ms.
WINDOW_MS = 1230.0


def _tag(family: Family, scenario: str) -> str:
    return family.tag if scenario == "nominal" else f"{family.tag}-{scenario}"


def uncertainty_table(folder: str | Path, phantom: str, scenarios: list[str],
                      prescription_gy: float, families: tuple[Family, ...] = FAMILIES,
                      require_all: bool = False) -> pd.DataFrame:
    """The table (% of the prescription; solve times ms) of one phantom's runs in ``folder``.

    ``scenarios``: ``nominal`` and the error scenarios' names, in the order of the rows. A
    family with no runs in ``folder`` is left out, and one run on fewer error scenarios has rows
    for those only (unless ``require_all``); a ``worst`` row's ``n_errors`` says over how many
    error scenarios it is taken. On each IPAO row:
    its D98 p5 minus IPRO's in the same error scenario (points), its IQR over IPRO's, and
    ``p5_advantage_left``: that p5 difference over the nominal scenario's (1 = all of IPAO's
    advantage survives the error, 0 = none, < 0 = IPRO is better; NaN without a nominal
    advantage); the layer solve times against the window.
    """
    folder = Path(folder)
    pct = 100.0 / prescription_gy
    rows = []
    ipro_p5, ipro_iqr, nominal_adv = {}, {}, {}
    for fam in families:
        if not (folder / f"scenarios_{fam.tag}.csv").exists() and not require_all and not any(
                (folder / f"scenarios_{_tag(fam, s)}.csv").exists() for s in scenarios):
            continue
        for scen in scenarios:
            path = folder / f"scenarios_{_tag(fam, scen)}.csv"
            if not require_all and not path.exists():
                continue
            df = _read(path)
            df = df[df["scenario"] >= 0]
            for method, label in fam.labels.items():
                d = df[df["method"] == method]
                if d.empty:
                    continue
                d98 = pct * d["ctv_d98"].to_numpy(dtype=float)
                row = {"phantom": phantom, "uncertainty": scen, "method": label,
                       "scenarios": int(d["scenario"].nunique()),
                       "d98_p5": float(np.percentile(d98, 5)), "d98_iqr": _iqr(d98),
                       "d98_mean": float(d98.mean()), "d2_mean": float(pct * d["ctv_d2"].mean()),
                       "heart_d2_mean": float(pct * d["heart_d2"].mean()),
                       "lung_d2_mean": float(pct * d["lung_d2"].mean()),
                       "esophagus_d2_mean": float(pct * d["esophagus_d2"].mean())}
                if label == "ipro":
                    ipro_p5[scen], ipro_iqr[scen] = row["d98_p5"], row["d98_iqr"]
                if method == "ipao":
                    tim = _read(folder / f"timings_{_tag(fam, scen)}.csv")
                    ms = tim.loc[tim["scenario"] >= 0, "solve_ms"].to_numpy(dtype=float)
                    row.update(solve_ms_p50=float(np.percentile(ms, 50)),
                               solve_ms_p99=float(np.percentile(ms, 99)),
                               solve_ms_max=float(ms.max()),
                               over_window=float(np.mean(ms > WINDOW_MS)))
                rows.append(row)
    if not rows:
        raise IpaoError(f"{folder}: no uncertainty runs (run `ipao evaluate --uncertainty` or "
                        "`make beyond`)")
    for row in rows:
        if row["method"].startswith("ipao") and row["uncertainty"] in ipro_p5:
            s = row["uncertainty"]
            row["ipao_minus_ipro_d98_p5"] = row["d98_p5"] - ipro_p5[s]
            row["ipao_iqr_rel_ipro"] = (row["d98_iqr"] / ipro_iqr[s] if ipro_iqr[s] > 0
                                        else float("nan"))
            if s == "nominal":
                nominal_adv[row["method"]] = row["ipao_minus_ipro_d98_p5"]
    for row in rows:
        nom = nominal_adv.get(row["method"])
        if "ipao_minus_ipro_d98_p5" in row and nom is not None and nom > 0:
            row["p5_advantage_left"] = row["ipao_minus_ipro_d98_p5"] / nom
    table = pd.DataFrame(rows).reindex(columns=COLUMNS)
    return pd.concat([table, _worst_rows(table)], ignore_index=True)


def _worst_rows(table: pd.DataFrame) -> pd.DataFrame:
    """Per phantom and method, over the error scenarios (the nominal left out): the lowest D98
    p5, the largest IQR and the largest mean D2s, each from whichever scenario is worst."""
    errs = table[table["uncertainty"] != "nominal"]
    out = []
    for (ph, method), d in errs.groupby(["phantom", "method"], sort=False):
        row = {"phantom": ph, "uncertainty": "worst", "method": method,
               "scenarios": int(d["scenarios"].min()), "n_errors": int(len(d)),
               "d98_p5": d["d98_p5"].min(),
               "d98_iqr": d["d98_iqr"].max(), "d98_mean": d["d98_mean"].min(),
               "d2_mean": d["d2_mean"].max(), "heart_d2_mean": d["heart_d2_mean"].max(),
               "lung_d2_mean": d["lung_d2_mean"].max(),
               "esophagus_d2_mean": d["esophagus_d2_mean"].max()}
        if d["ipao_minus_ipro_d98_p5"].notna().any():
            row["ipao_minus_ipro_d98_p5"] = d["ipao_minus_ipro_d98_p5"].min()
            row["ipao_iqr_rel_ipro"] = d["ipao_iqr_rel_ipro"].max()
            row["p5_advantage_left"] = d["p5_advantage_left"].min()
        if d["solve_ms_max"].notna().any():
            row.update(solve_ms_p50=d["solve_ms_p50"].max(), solve_ms_p99=d["solve_ms_p99"].max(),
                       solve_ms_max=d["solve_ms_max"].max(), over_window=d["over_window"].max())
        out.append(row)
    return pd.DataFrame(out, columns=table.columns)


def uncertainty_figure(table: pd.DataFrame, path: str | Path) -> Path:
    """Per phantom: CTV D98 p5 (top) and D98 IQR (bottom) of every method in every error
    scenario (x), the nominal first and the worst last."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    phantoms = list(dict.fromkeys(table["phantom"]))
    fig, axes = plt.subplots(2, len(phantoms), figsize=(5.5 * len(phantoms), 6.5), squeeze=False,
                             sharex="col")
    colours = {"4dro": "#7f7f7f", "ipo": "#1f77b4", "ipro": "#2ca02c", "ipao": "#d62728",
               "4dro-robust": "#8c564b", "ipao-from-4dro-robust": "#ff7f0e",
               "ipao-model-range": "#9467bd"}
    for j, ph in enumerate(phantoms):
        t = table[table["phantom"] == ph]
        scen = list(dict.fromkeys(t["uncertainty"]))
        x = np.arange(len(scen))
        methods = list(dict.fromkeys(t["method"]))
        for i, m in enumerate(methods):
            d = t[t["method"] == m].set_index("uncertainty").reindex(scen)
            off = (i - (len(methods) - 1) / 2) * 0.8 / max(len(methods), 1)
            axes[0, j].plot(x + off, d["d98_p5"], "o", color=colours.get(m), label=m, ms=4)
            axes[1, j].bar(x + off, d["d98_iqr"], width=0.8 / max(len(methods), 1),
                           color=colours.get(m))
        axes[0, j].set_title(ph)
        axes[0, j].set_ylabel("CTV D98 p5 (% of prescription)")
        axes[1, j].set_ylabel("CTV D98 IQR (points)")
        axes[1, j].set_xticks(x, scen, rotation=60, ha="right", fontsize=7)
        for ax in axes[:, j]:
            ax.axvline(len(scen) - 1.5, color="k", lw=0.5, ls=":")
            ax.grid(axis="y", lw=0.3)
    axes[0, 0].legend(fontsize=7, ncol=2)
    fig.suptitle("Setup and range errors: every plan delivered on the perturbed dose, "
                 "IPAO planning on its model", fontsize=10)
    fig.tight_layout()
    save_figure_atomic(fig, path)
    plt.close(fig)
    return Path(path)
