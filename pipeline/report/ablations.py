"""The IPAO ablation study: one row per controller variant and phantom, and its figure.

Each variant (data/ablations.toml) is run by ``ipao evaluate --ablation NAME`` into
``<results>/ablations/<phantom>/``, on the first N scenarios of the study's evaluation seed, so
every row sees the same breathing. Variants that need other spot data or other plans (motion
scaled, spot filtering off) are whole study runs in folders of their own
(``<results>/ablations/P101-m1.5/``). IPRO, the best non-adaptive plan, is the reference: from the
folder's own study run if it has one, else from ``<results>/<phantom>/scenarios_study.csv``,
always on the very same scenarios.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pandas as pd

from ..core.atomic import save_figure_atomic
from ..core.errors import IpaoError

COLUMNS = ["phantom", "variant", "scenarios", "nominal_d98", "nominal_d2", "d98_p5", "d98_iqr",
           "d2_mean", "d98_iqr_rel_ipro", "d98_p5_minus_ipro", "d2_mean_minus_ipro",
           "predicted_correct", "phase_off_1", "phase_off_2", "phase_off_3plus", "wrong_half",
           "weight_change", "solve_ms_p50", "solve_ms_p99"]


def _read(path: Path) -> pd.DataFrame:
    try:
        return pd.read_csv(path, comment="#")
    except (OSError, pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError) as exc:
        raise IpaoError(f"{path}: unreadable results table ({str(exc).splitlines()[0][:80]})") from None


def _iqr(v: np.ndarray) -> float:
    return float(np.percentile(v, 75) - np.percentile(v, 25))


def _known_variants() -> dict:
    try:
        from ..core.config import load_ablations
        return load_ablations()
    except IpaoError:
        return {}


def _variant_order(files: dict) -> list[str]:
    """The order of data/ablations.toml where known, then the rest alphabetically."""
    known = list(_known_variants())
    return [n for n in known if n in files] + sorted(n for n in files if n not in known)


def ablation_table(results_dir: str | Path, prescription_gy: float) -> pd.DataFrame:
    """Rows of the ablation study, % of prescription (weight change and accuracies: fractions).

    Columns: see :data:`COLUMNS`. ``d98_iqr_rel_ipro`` is the variant's CTV D98 IQR over IPRO's
    on the same scenarios; ``*_minus_ipro`` are differences in points of % prescription.
    """
    results_dir = Path(results_dir)
    root = results_dir / "ablations"
    if not root.is_dir():
        raise IpaoError(f"{root}: no ablation results (run `make ablations`)")
    pct = 100.0 / prescription_gy
    rows = []
    for phantom_dir in sorted(p for p in root.iterdir() if p.is_dir()):
        # IPRO of the same spot data: the folder's own study run (a regenerated or re-optimized
        # variant of the phantom, e.g. P101-m1.5), else the study's run of that phantom
        ipro = None
        for study_file in (phantom_dir / "scenarios_study.csv",
                           results_dir / phantom_dir.name / "scenarios_study.csv"):
            if study_file.exists():
                s = _read(study_file)
                if (s["method"] == "ipro").any():
                    ipro = s[s["method"] == "ipro"].set_index("scenario")
                    break
        own = {f.stem.split("_", 1)[1]: f for f in phantom_dir.glob("scenarios_*.csv")}
        # the study's own IPAO runs (study and oracle predictors) are rows of the ablation
        # table too, restricted to the ablation runs' scenarios: the same seed gives the same
        # scenarios, so they need not be run twice
        borrowed = {}
        for name in ("study", "oracle"):
            main = results_dir / phantom_dir.name / f"scenarios_{name}.csv"
            if name not in own and main.exists():
                borrowed[name] = main
        # the ablation runs use scenarios 0 .. n-1, for one n or several (the predictor
        # ablations run on all of the study's, the others on the first 200): a borrowed row is
        # given for every such n, named "<name> (<n>)" below the largest
        counts = set()
        for f in own.values():
            d = _read(f)
            counts.add(int(d.loc[d["method"] == "ipao", "scenario"].max()) + 1)
        counts = sorted(counts, reverse=True) or [None]
        entries = []  # (row name, variant, file, scenario limit)
        for name in _variant_order({**borrowed, **own}):
            if name in own:
                entries.append((name, name, own[name], None))
            else:
                entries.extend((name if k == 0 else f"{name} ({n})", name, borrowed[name], n)
                               for k, n in enumerate(counts))
        for name, variant, f, limit in entries:
            df = _read(f)
            df = df[df["method"] == "ipao"]
            if limit is not None:
                df = df[df["scenario"] < limit]
            nom = df[df["scenario"] < 0]
            smp = df[df["scenario"] >= 0]
            if smp.empty:
                continue
            d98, d2 = pct * smp["ctv_d98"].to_numpy(), pct * smp["ctv_d2"].to_numpy()
            row = {"phantom": phantom_dir.name, "variant": name, "scenarios": len(smp),
                   "nominal_d98": pct * float(nom["ctv_d98"].iloc[0]) if len(nom) else np.nan,
                   "nominal_d2": pct * float(nom["ctv_d2"].iloc[0]) if len(nom) else np.nan,
                   "d98_p5": float(np.percentile(d98, 5)), "d98_iqr": _iqr(d98),
                   "d2_mean": float(d2.mean())}
            if ipro is not None and set(smp["scenario"]) <= set(ipro.index):
                ref = ipro.loc[smp["scenario"].to_numpy()]
                r98, r2 = pct * ref["ctv_d98"].to_numpy(), pct * ref["ctv_d2"].to_numpy()
                row.update(d98_iqr_rel_ipro=row["d98_iqr"] / _iqr(r98),
                           d98_p5_minus_ipro=row["d98_p5"] - float(np.percentile(r98, 5)),
                           d2_mean_minus_ipro=row["d2_mean"] - float(r2.mean()))
            lay_file = f.with_name(f"layers_{variant}.csv")
            n_rows = smp["scenario"].to_numpy()
            if lay_file.exists():
                lay = _read(lay_file)
                lay = lay[lay["scenario"].isin(n_rows)]
                for k in ("predicted_correct", "phase_off_1", "phase_off_2", "phase_off_3plus",
                          "wrong_half", "weight_change"):
                    if k in lay:
                        row[k] = float(lay[k].mean())
            tim_file = f.with_name(f"timings_{variant}.csv")
            if tim_file.exists():
                tim = _read(tim_file)
                t = tim.loc[tim["scenario"].isin(n_rows), "solve_ms"].to_numpy()
                if t.size:
                    row.update(solve_ms_p50=float(np.percentile(t, 50)),
                               solve_ms_p99=float(np.percentile(t, 99)))
            rows.append(row)
    if not rows:
        raise IpaoError(f"{root}: no scenarios_*.csv with IPAO rows")
    return pd.DataFrame(rows).reindex(columns=COLUMNS)


_COUNT_SUFFIX = re.compile(r" \((\d+)\)$")


def row_axes(variant: str, known: dict) -> tuple[str, ...]:
    """The axes of the ablation study a row varies, in :data:`ipao.report.methods.AXIS_ORDER`:
    ``("study",)`` for the study's controller (``study``, ``study (200)``), the axes of the keys
    its data/ablations.toml table changes (:func:`ipao.core.config.variant_axes`), ``("other",)``
    for a variant that file does not define."""
    from ..core.config import variant_axes
    from .methods import AXIS_ORDER

    name = _COUNT_SUFFIX.sub("", variant)
    if name == "study":
        return ("study",)
    if name not in known:
        return ("other",)
    axes = variant_axes(known[name]) or ("study",)
    return tuple(sorted(axes, key=AXIS_ORDER.index))


def figure_groups(table: pd.DataFrame) -> list[tuple[str, pd.DataFrame]]:
    """The panels of the ablation figure: one per phantom with its controller variants, then one
    per phantom whose spot data or plans were varied (folders ``<phantom>-<change>``), holding
    those runs and, as their reference, the phantom's study row on the same scenario count.

    Returns ``(title, rows)`` pairs; ``rows`` has a ``label`` column naming each series, an
    ``axes`` column (:func:`row_axes`; ``("data",)`` for a data run), a ``full`` column (the
    scenario count of the phantom's study run, to tell rows on fewer scenarios apart), and is
    ordered by axis: the study's rows first, then one axis after another in
    :data:`ipao.report.methods.AXIS_ORDER`, the rows that vary two axes last; the order of
    data/ablations.toml within an axis.
    """
    from .methods import AXIS_ORDER

    known = _known_variants()
    names = list(dict.fromkeys(table["phantom"]))
    base = [n for n in names if not any(n.startswith(f"{o}-") for o in names if o != n)]

    def full_count(ph: str) -> int:
        study = table[(table["phantom"] == ph) & (table["variant"] == "study")]
        return int(study["scenarios"].max() if len(study) else table["scenarios"].max())

    groups = []
    for ph in base:
        rows = table[table["phantom"] == ph].copy()
        rows["label"] = rows["variant"]
        rows["axes"] = [row_axes(v, known) for v in rows["variant"]]
        rows["full"] = full_count(ph)
        key = [(len(a) > 1, AXIS_ORDER.index(a[0]), i) for i, a in enumerate(rows["axes"])]
        rows = rows.iloc[sorted(range(len(rows)), key=key.__getitem__)]
        groups.append((ph, rows))
    for ph in base:
        data = table[table["phantom"].str.startswith(f"{ph}-")].copy()
        if data.empty:
            continue
        data["label"] = data["phantom"] + np.where(data["variant"] == "study", "",
                                                   " " + data["variant"])
        data["axes"] = [("data",) if v == "study" else ("data", *row_axes(v, known))
                        for v in data["variant"]]
        counts = set(data["scenarios"])
        ref = table[(table["phantom"] == ph) & table["variant"].str.startswith("study")]
        ref = ref[ref["scenarios"].isin(counts)].copy()
        ref["label"] = ph + " " + ref["variant"]
        ref["axes"] = [("study",)] * len(ref)
        rows = pd.concat([ref, data])
        rows["full"] = full_count(ph)
        groups.append((f"{ph}: spot data and plans varied", rows))
    return groups


METRICS = (("d98_iqr_rel_ipro", "CTV D98 IQR / IPRO's (same scenarios)", 1.0),
           ("d98_p5_minus_ipro", "CTV D98 p5 − IPRO's (points of % prescription)", 0.0))
#: Bars of rows on fewer scenarios than the study's: hatched in white over the axis colour.
FEW_HATCH = "///"


def ablation_axes(table: pd.DataFrame):
    """The ablation figure, unsaved: ``(figure, [(title, axes of each metric), ...])``.

    One row of panels per group of :func:`figure_groups`, one column per metric. A series is
    one bar per axis it varies (one ``barh`` container each, labelled with the series, its
    rectangle's ``gid`` the axis), stacked in the bar's height, in the axis's colour
    (:data:`ipao.report.methods.AXIS_COLORS`), so colour means the axis throughout the figure; a
    legend names the axes. The study's rows have IPAO's colour and a bold label; a row on fewer
    scenarios than the phantom's study run is hatched (:data:`FEW_HATCH`), the count in brackets.
    """
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Patch

    from .methods import AXIS_COLORS, AXIS_LABELS, AXIS_ORDER

    groups = figure_groups(table)
    sizes = [len(rows) for _, rows in groups]
    fig, axes = plt.subplots(len(groups), 2, figsize=(10.5, 0.3 * sum(sizes) + 0.75 * len(groups) + 2.2),
                             gridspec_kw={"height_ratios": [s + 1.2 for s in sizes], "hspace": 0.04,
                                          "wspace": 0.03},
                             sharex="col", squeeze=False, layout="constrained")
    panels = []
    used, fewer = set(), set()
    height = 0.74
    for (title, rows), row_axes_ in zip(groups, axes, strict=True):
        y = np.arange(len(rows))
        for ax, (col, _, ref) in zip(row_axes_, METRICS, strict=True):
            for yi, (_, r) in zip(y, rows.iterrows(), strict=True):
                v = float(r[col]) if pd.notna(r[col]) else np.nan
                few = int(r["scenarios"]) < int(r["full"])
                if few:
                    fewer.add(int(r["full"]))
                k = len(r["axes"])
                for i, axis in enumerate(r["axes"]):
                    used.add(axis)
                    ax.barh(yi - height / 2 + (i + 0.5) * height / k, 0.0 if np.isnan(v) else v,
                            height=height / k, color=AXIS_COLORS[axis], edgecolor="0.2",
                            linewidth=0.5, hatch=FEW_HATCH if few else None, hatchcolor="white",
                            label=r["label"], gid=axis)
                if not np.isnan(v):
                    ax.annotate(f"{v:.2f}", (v, yi), xytext=(3 if v >= 0 else -3, 0),
                                textcoords="offset points", va="center", fontsize=8.5,
                                ha="left" if v >= 0 else "right")
            ax.axvline(ref, color="0.3", lw=0.8, ls="--")
            ax.grid(axis="x", color="0.9")
            ax.set_axisbelow(True)
            ax.margins(x=0.12)
            ax.set_ylim(len(rows) - 0.5, -0.5)
            ticks = [lab if lab.endswith(f"({int(n)})") else f"{lab} ({int(n)})"
                     for lab, n in zip(rows["label"], rows["scenarios"], strict=True)]
            ax.set_yticks(y, ticks if ax is row_axes_[0] else [""] * len(rows), fontsize=9.5)
            if ax is row_axes_[0]:
                for tick, a in zip(ax.get_yticklabels(), rows["axes"], strict=True):
                    if a == ("study",):
                        tick.set_fontweight("bold")
            else:
                ax.tick_params(axis="y", length=0)
            ax.set_title(title if ax is row_axes_[0] else "", loc="left", fontsize=11,
                         fontweight="bold")
        panels.append((title, list(row_axes_)))
    for ax, (_, xlabel, _) in zip(axes[-1], METRICS, strict=True):
        ax.set_xlabel(xlabel, fontsize=10)
        ax.tick_params(axis="x", labelsize=9.5)
    handles = [Patch(facecolor=AXIS_COLORS[a], edgecolor="0.2", linewidth=0.5, label=AXIS_LABELS[a])
               for a in AXIS_ORDER if a in used]
    if fewer:
        n = f"the study's {fewer.pop()}" if len(fewer) == 1 else "the study's"
        handles.append(Patch(facecolor="0.55", edgecolor="0.2", linewidth=0.5, hatch=FEW_HATCH,
                             hatchcolor="white", label=f"hatched: fewer scenarios than {n}"))
    if any(len(a) > 1 for _, rows in groups for a in rows["axes"]):
        handles.append(Patch(facecolor="white", edgecolor="white",
                             label="two colours in one bar: two axes varied together"))
    # the title is the legend's: a suptitle beside an outside legend overlaps it
    fig.legend(handles=handles, loc="outside upper center", ncol=2, fontsize=9, frameon=False,
               title="IPAO ablations, each against IPRO on its own scenarios (count in brackets)\n"
                     "colour: the axis of the study a row varies; bold: the study's configuration",
               title_fontsize=11)
    return fig, panels


def ablation_figure(table: pd.DataFrame, path: Path) -> Path:
    """D98 IQR relative to IPRO's, and D98 p5 minus IPRO's: a panel per phantom with its
    controller variants, and one per phantom whose data or plans were varied."""
    import matplotlib.pyplot as plt

    fig, _ = ablation_axes(table)
    save_figure_atomic(fig, path)
    plt.close(fig)
    return path
