"""``ipao report``: the study's tables and figures from ``ipao evaluate`` results.

docs/method.md §9 and §10. Metrics are reported in % of the prescription. Percentiles are
numpy's default (linear interpolation between order statistics); IQR = p75 - p25; the IQR
relative to IPRO's is per phantom and metric. Confidence intervals are percentile bootstraps
over scenarios (seeded, so the same results give the same intervals).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from ..core.atomic import write_frame_atomic
from ..core.config import MAX_SCENARIOS
from ..core.errors import IpaoError
from ..evaluate.metrics import metric_columns
from .methods import METHOD_ORDER, STORED_PLAN_METHODS, method_label

PERCENTILES = (5, 25, 50, 75, 95)
BOOTSTRAP_SEED = 20240503
BOOTSTRAP_N = 2000
MAX_RESULT_VALUE = 1.0e6  # Gy or s: no dose or delivery time comes near; keeps % finite


def load_results(results_dir: str | Path) -> pd.DataFrame:
    """All ``scenarios_<predictor>.csv`` under ``results_dir`` (one folder per phantom)."""
    results_dir = Path(results_dir)
    if not results_dir.is_dir():
        raise IpaoError(f"{results_dir}: results directory not found")
    files = sorted(results_dir.glob("*/scenarios_*.csv"))
    if not files:
        raise IpaoError(f"{results_dir}: no scenarios_*.csv found (run `ipao evaluate` first)")
    frames = []
    for f in files:
        df = read_table(f, {"phantom", "scenario", "method", "predictor", *metric_columns(),
                            "delivery_time_s"})
        # doses (Gy) and times (s) are >= 0; far above MAX_RESULT_VALUE a percentage overflows
        _check_numbers(df, f, [*metric_columns(), "delivery_time_s"], lo=0.0, hi=MAX_RESULT_VALUE)
        _check_scenarios(df, f)
        bad = sorted(set(df["method"].astype(str)) - set(METHOD_ORDER[:4]) - set(STORED_PLAN_METHODS))
        if bad:
            raise IpaoError(f"{f}: unknown method(s) {', '.join(repr(b)[:20] for b in bad[:3])} "
                            f"in column 'method'")
        df = df.assign(phantom=df["phantom"].astype(str), method=df["method"].astype(str),
                       predictor=df["predictor"].astype(str), _file=str(f))
        pred = f.stem.split("_", 1)[1]
        if pred != "study":  # ablation files contribute only their IPAO rows
            df = df[df["method"] == "ipao"]
        df = df.assign(label=[method_label(m, p) for m, p in zip(df["method"], df["predictor"], strict=True)])
        frames.append(df)
    out = pd.concat(frames, ignore_index=True)
    dup = out.duplicated(["phantom", "label", "scenario"], keep=False)
    if dup.any():
        row = out[dup].iloc[0]
        where = sorted(set(out.loc[dup, "_file"]))
        raise IpaoError(f"{where[0]}: {int(dup.sum())} duplicated rows (e.g. phantom {row['phantom']}, "
                        f"{row['label']}, scenario {row['scenario']}"
                        f"{', also in ' + where[1] if len(where) > 1 else ''}); they would count twice "
                        "in the statistics: re-run `ipao evaluate` or remove the extra file")
    return out.drop(columns="_file")


def read_table(path: Path, need: set[str]) -> pd.DataFrame:
    """Read a results CSV (``#`` comments), requiring the columns ``need`` and at least one row."""
    try:
        df = pd.read_csv(path, comment="#", keep_default_na=False)
    except (pd.errors.ParserError, UnicodeDecodeError, pd.errors.EmptyDataError, ValueError) as exc:
        raise IpaoError(f"{path}: unreadable results table ({str(exc).splitlines()[0][:80]})") from None
    if not need <= set(df.columns):
        raise IpaoError(f"{path}: missing columns {', '.join(sorted(need - set(df.columns)))}")
    if df.empty:
        raise IpaoError(f"{path}: results table has no rows")
    return df


def _check_numbers(df: pd.DataFrame, path: Path, columns: list[str], lo: float = -np.inf,
                   hi: float = np.inf) -> None:
    """Columns that must hold finite numbers in ``[lo, hi]``: converted in place, else a
    one-line error naming the column and the first bad row."""
    for c in columns:
        values = pd.to_numeric(df[c], errors="coerce")
        v = values.to_numpy(dtype=float)
        bad = ~np.isfinite(v)
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise IpaoError(f"{path}: column '{c}' has {int(bad.sum())} cells that are not finite "
                            f"numbers (first: row {i + 1}, {str(df[c].iloc[i])[:20]!r})")
        out = (v < lo) | (v > hi)
        if out.any():
            i = int(np.flatnonzero(out)[0])
            raise IpaoError(f"{path}: column '{c}' has {int(out.sum())} values outside [{lo:g}, {hi:g}] "
                            f"(first: row {i + 1}, {v[i]:.4g})")
        df[c] = values.astype(float)


def _check_scenarios(df: pd.DataFrame, path: Path) -> None:
    """The scenario column: integers in [-1, MAX_SCENARIOS) (-1 is the nominal scenario)."""
    _check_numbers(df, path, ["scenario"])
    s = df["scenario"].to_numpy()
    bad = (s != np.round(s)) | (s < -1) | (s >= MAX_SCENARIOS)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise IpaoError(f"{path}: column 'scenario' must hold integers >= -1 and < {MAX_SCENARIOS} "
                        f"(row {i + 1} has {s[i]!r})")
    df["scenario"] = s.astype(np.int64)


def _bootstrap_ci(values: np.ndarray, stat, rng: np.random.Generator) -> tuple[float, float]:
    idx = rng.integers(0, values.size, (BOOTSTRAP_N, values.size))
    stats = stat(values[idx])
    return float(np.percentile(stats, 2.5)), float(np.percentile(stats, 97.5))


def summary_table(df: pd.DataFrame, prescription_gy: float) -> pd.DataFrame:
    """Per phantom x method x metric statistics, % of prescription (nominal scenario apart)."""
    rows = []
    rng = np.random.default_rng(BOOTSTRAP_SEED)
    for (phantom, label), grp in df.groupby(["phantom", "label"], sort=False):
        sampled = grp[grp["scenario"] >= 0]
        nominal = grp[grp["scenario"] < 0]
        for metric in metric_columns():
            v = 100.0 * sampled[metric].to_numpy(dtype=float) / prescription_gy
            if v.size == 0:
                continue
            p = np.percentile(v, PERCENTILES)
            ci5 = _bootstrap_ci(v, lambda a: np.percentile(a, 5, axis=1), rng)
            ciq = _bootstrap_ci(v, lambda a: np.subtract(*np.percentile(a, [75, 25], axis=1)), rng)
            nom = 100.0 * float(nominal[metric].iloc[0]) / prescription_gy if len(nominal) else np.nan
            rows.append({"phantom": phantom, "method": label, "metric": metric,
                         "n_scenarios": v.size, "mean": v.mean(),
                         **{f"p{q}": x for q, x in zip(PERCENTILES, p, strict=True)},
                         "iqr": p[3] - p[1], "nominal": nom,
                         "p5_ci_low": ci5[0], "p5_ci_high": ci5[1],
                         "iqr_ci_low": ciq[0], "iqr_ci_high": ciq[1]})
    out = pd.DataFrame(rows)
    if out.empty:
        raise IpaoError("no sampled scenarios in the results")
    ipro = out[out["method"] == "ipro"].set_index(["phantom", "metric"])["iqr"]
    key = list(zip(out["phantom"], out["metric"], strict=True))
    out["iqr_rel_ipro"] = [out["iqr"].iloc[i] / ipro.get(k, np.nan) if ipro.get(k, 0) else np.nan
                           for i, k in enumerate(key)]
    order = {m: i for i, m in enumerate(METHOD_ORDER)}
    out["_o"] = out["method"].map(lambda m: order.get(m, 99))
    return out.sort_values(["phantom", "_o"], kind="stable").drop(columns="_o").reset_index(drop=True)


def compact_summary(table: pd.DataFrame) -> pd.DataFrame:
    """phantom x method: CTV D98 p5, D98 IQR, D2 mean, D2 IQR (% of prescription)."""
    t = table.set_index(["phantom", "method", "metric"])
    rows = []
    for (phantom, method), _ in table.groupby(["phantom", "method"], sort=False):
        rows.append({"phantom": phantom, "method": method,
                     "ctv_d98_p5": t.loc[(phantom, method, "ctv_d98"), "p5"],
                     "ctv_d98_iqr": t.loc[(phantom, method, "ctv_d98"), "iqr"],
                     "ctv_d2_mean": t.loc[(phantom, method, "ctv_d2"), "mean"],
                     "ctv_d2_iqr": t.loc[(phantom, method, "ctv_d2"), "iqr"]})
    return pd.DataFrame(rows)


def markdown(frame: pd.DataFrame, digits: int = 2) -> str:
    cols = list(frame.columns)
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for _, r in frame.iterrows():
        cells = [f"{v:.{digits}f}" if isinstance(v, float) else str(v) for v in r]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def delivery_table(df: pd.DataFrame) -> pd.DataFrame:
    s = df[df["scenario"] >= 0]
    g = s.groupby(["phantom", "label"], sort=False)["delivery_time_s"]
    out = g.agg(["mean", "std", "min", "max"]).reset_index().rename(columns={"label": "method"})
    nom = df[df["scenario"] < 0].set_index(["phantom", "label"])["delivery_time_s"]
    out["nominal"] = [nom.get((p, m), np.nan) for p, m in zip(out["phantom"], out["method"], strict=True)]
    return out


def ipao_layer_table(results_dir: Path) -> pd.DataFrame:
    """Prediction accuracy and per-layer solve-time statistics of IPAO runs."""
    rows = []
    for f in sorted(results_dir.glob("*/layers_*.csv")):
        pred = f.stem.split("_", 1)[1]
        lay = read_table(f, {"scenario", "predicted_correct", "iterations"})
        _check_scenarios(lay, f)
        _check_numbers(lay, f, ["predicted_correct",
                                *(["signal_correct"] if "signal_correct" in lay else [])], lo=0.0, hi=1.0)
        _check_numbers(lay, f, ["iterations"], lo=0.0, hi=1e9)
        tim_file = f.with_name(f"timings_{pred}.csv")
        tim = None
        if tim_file.exists():
            tim = read_table(tim_file, {"solve_ms"})
            _check_numbers(tim, tim_file, ["solve_ms"], lo=0.0)
        sampled = lay[lay["scenario"] >= 0]
        nominal = lay[lay["scenario"] < 0]
        row = {"phantom": f.parent.name, "predictor": pred, "layers_per_scenario":
               sampled.groupby("scenario").size().mean(),
               "predicted_correct_mean": sampled["predicted_correct"].mean(),
               "predicted_correct_p5": np.percentile(sampled["predicted_correct"], 5),
               "predicted_correct_nominal": nominal["predicted_correct"].mean() if len(nominal) else np.nan,
               "signal_correct_mean": sampled["signal_correct"].mean()
               if "signal_correct" in sampled else np.nan,
               "signal_correct_nominal": nominal["signal_correct"].mean()
               if "signal_correct" in nominal and len(nominal) else np.nan,
               "iterations_mean": sampled["iterations"].mean()}
        if tim is not None and len(tim):
            t = tim["solve_ms"].to_numpy()
            row.update({"solve_ms_p50": np.percentile(t, 50), "solve_ms_p99": np.percentile(t, 99),
                        "solve_ms_max": t.max()})
        rows.append(row)
    return pd.DataFrame(rows)


def _misprediction_table(df: pd.DataFrame, spot_dir: str | Path | None) -> pd.DataFrame:
    """Dose displaced by one mispredicted spot, per phantom whose spot data is at hand."""
    from ..core.config import output_data_dir
    from ..core.store import read_spot_data
    from .diagnostics import misprediction_dose

    frames = []
    for phantom in dict.fromkeys(df["phantom"]):
        path = Path(spot_dir if spot_dir is not None else output_data_dir()) / f"{phantom}.h5"
        if path.exists():
            frames.append(misprediction_dose(read_spot_data(path)).assign(phantom=phantom))
    if not frames:
        return pd.DataFrame()
    out = pd.concat(frames, ignore_index=True)
    return out[["phantom", *[c for c in out.columns if c != "phantom"]]]


#: IPAO controller variants whose nominal replay joins the nominal diagnostic (a row per horizon,
#: re-timing and predictor; issue 24), read from ``ablations/<phantom>/scenarios_<variant>.csv``.
NOMINAL_CONTROLLERS = ("horizon-two-layers", "horizon-field", "horizon-plan", "retime", "oracle",
                       "oracle-horizon-two-layers", "oracle-horizon-field", "oracle-horizon-plan",
                       "oracle-retime")


def nominal_ipao_vs_ipo(df: pd.DataFrame, prescription_gy: float,
                        results_dir: str | Path | None = None) -> pd.DataFrame:
    """The method's own diagnostic (docs/method.md §9): IPAO against IPO in the nominal scenario.

    Sequential per-layer optimization (IPAO, study predictor) should lose almost nothing against
    co-optimizing all layers (IPO) when the breathing is the nominal one. Per phantom and IPAO
    controller (``study``, and every variant of :data:`NOMINAL_CONTROLLERS` with a run under
    ``results_dir/ablations``): CTV D98 and D2 of both, % of prescription; ``*_diff`` = IPAO -
    IPO in points of % prescription; ``*_rel`` = (IPAO - IPO) / IPO. Phantoms without both
    nominal rows are left out.
    """
    nom = df[(df["scenario"] < 0) & df["label"].isin(["ipo", "ipao"])]
    rows = []

    def row_of(phantom, controller, ipo_row, ipao_row):
        row = {"phantom": phantom, "controller": controller}
        for metric, name in (("ctv_d98", "d98"), ("ctv_d2", "d2")):
            ipo = 100.0 * float(ipo_row[metric]) / prescription_gy
            ipao = 100.0 * float(ipao_row[metric]) / prescription_gy
            row.update({f"ipo_{name}": ipo, f"ipao_{name}": ipao, f"{name}_diff": ipao - ipo,
                        f"{name}_rel": (ipao - ipo) / ipo if ipo else np.nan})
        return row

    for phantom, grp in nom.groupby("phantom", sort=True):
        by = grp.set_index("label")
        if not {"ipo", "ipao"} <= set(by.index):
            continue
        rows.append(row_of(phantom, "study", by.loc["ipo"], by.loc["ipao"]))
        if results_dir is None:
            continue
        for variant in NOMINAL_CONTROLLERS:
            f = Path(results_dir) / "ablations" / str(phantom) / f"scenarios_{variant}.csv"
            if not f.exists():
                continue
            v = read_table(f, {"scenario", "method", "ctv_d98", "ctv_d2"})
            v = v[(v["scenario"] < 0) & (v["method"] == "ipao")]
            if len(v):
                rows.append(row_of(phantom, variant, by.loc["ipo"], v.iloc[0]))
    cols = ["phantom", "controller"] + [f"{k}_{n}" for n in ("d98", "d2") for k in ("ipo", "ipao")] \
        + [f"{n}_{k}" for n in ("d98", "d2") for k in ("diff", "rel")]
    return pd.DataFrame(rows, columns=cols)


def build_report(results_dir: str | Path, prescription_gy: float = 2.0, figures: bool = True,
                 spot_dir: str | Path | None = None) -> dict[str, Path]:
    """Write the tables (and figures) of the study into ``results_dir``; returns name -> path."""
    results_dir = Path(results_dir)
    df = load_results(results_dir)
    # every input is read and validated before the first file is written
    lay = ipao_layer_table(results_dir)
    abl = None
    if (results_dir / "ablations").is_dir():
        from .ablations import ablation_table
        abl = ablation_table(results_dir, prescription_gy)
    mis = _misprediction_table(df, spot_dir)
    table = summary_table(df, prescription_gy)
    files = {}
    files["metrics"] = results_dir / "metrics.csv"
    write_frame_atomic(files["metrics"], table)
    comp = compact_summary(table)
    files["summary"] = results_dir / "summary.csv"
    write_frame_atomic(files["summary"], comp)
    files["delivery_time"] = results_dir / "delivery_time.csv"
    write_frame_atomic(files["delivery_time"], delivery_table(df))
    diag = nominal_ipao_vs_ipo(df, prescription_gy, results_dir)
    if len(diag):
        files["nominal_ipao_vs_ipo"] = results_dir / "nominal_ipao_vs_ipo.csv"
        write_frame_atomic(files["nominal_ipao_vs_ipo"], diag)
    if len(lay):
        files["ipao_layers"] = results_dir / "ipao_layers.csv"
        write_frame_atomic(files["ipao_layers"], lay)
    if figures:
        from ..report import figures as report_figures
        files.update(report_figures.all_figures(results_dir, df, prescription_gy, spot_dir))
    if len(mis):
        files["misprediction_dose"] = results_dir / "misprediction_dose.csv"
        write_frame_atomic(files["misprediction_dose"], mis)
    if abl is not None:
        from .ablations import ablation_figure
        files["ablations"] = results_dir / "ablations.csv"
        write_frame_atomic(files["ablations"], abl)
        if figures:
            files["ablations_figure"] = ablation_figure(abl, results_dir / "figures" / "ablations.png")
    return files
