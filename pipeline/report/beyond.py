"""The study repeated under other motion and delivery-time models (issue #17; docs/method.md
§3.7, §5.1): one table and one figure.

Every model is one ``ipao evaluate`` run into ``<results>/beyond/<phantom>/``, its files named by
the run tag (``scenarios_<tag>.csv``; :data:`MODELS`), on the same first N scenarios of the
evaluation seed: the breathing cycles (A, tau, n) are common to every model, each added
uncertainty has its own stream. A model whose IPAO needs another predictor takes its fixed-plan
rows (4DRO, IPO, IPRO) from the run of the same breathing and timing (``fixed_from``), which
replays the very same scenarios.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from ..core.atomic import save_figure_atomic
from ..core.errors import IpaoError

METHODS = ("4dro", "ipo", "ipro", "ipao")


@dataclass(frozen=True)
class BeyondModel:
    """One row group of the table: a breathing model, a timing model and IPAO's predictor."""

    name: str
    motion: str = "study"
    timing: str = "nominal"
    ipao_clock: str = "nominal"
    predictor: str = "study"
    fixed_from: str = ""   # model whose fixed-plan rows this one shares ("" = its own run)
    description: str = ""

    @property
    def tag(self) -> str:
        """The run tag of this model's ``ipao evaluate`` files."""
        from ..evaluate.runner import model_suffix
        return self.predictor + model_suffix(self.motion, self.timing, self.ipao_clock)

    @property
    def methods(self) -> tuple[str, ...]:
        return ("ipao",) if self.fixed_from else METHODS


#: The models of ``make beyond``, each adding one uncertainty to the one before, in order.
MODELS = (
    BeyondModel("study", description="the study: Lujan cycles within the 4DCT, nominal timing"),
    BeyondModel("timing", timing="uncertain",
                description="+ energy-switch and dose-rate uncertainty; IPAO plans nominal times"),
    BeyondModel("timing-retime", timing="uncertain", ipao_clock="retime", fixed_from="timing",
                description="as timing, IPAO re-times from the true start of every layer"),
    BeyondModel("irregular", motion="irregular",
                description="+ irregular breathing (A to 1.3, drift, pauses); IPAO still told A, n"),
    BeyondModel("irregular-adaptive", motion="irregular", predictor="adaptive", fixed_from="irregular",
                description="irregular breathing, IPAO's predictor sees only the past signal"),
    BeyondModel("irregular-timing-adaptive", motion="irregular", timing="uncertain",
                predictor="adaptive",
                description="irregular breathing, uncertain timing, the adaptive predictor"),
)

COLUMNS = ["phantom", "model", "method", "scenarios", "d98_p5", "d98_iqr", "d98_mean", "d2_mean",
           "ipao_minus_ipro_d98_p5", "ipao_iqr_rel_ipro", "advantage_survives",
           "iqr_advantage_survives", "signal_correct",
           "predicted_correct", "phase_off_1", "phase_off_2", "phase_off_3plus", "wrong_half",
           "solve_ms_p50", "solve_ms_p99", "delivery_time_mean_s"]
#: Predictor-accuracy columns of layers_<run>.csv averaged into the table (IPAO rows).
ACCURACY = ("signal_correct", "predicted_correct", "phase_off_1", "phase_off_2", "phase_off_3plus",
            "wrong_half")


def _read(path: Path) -> pd.DataFrame:
    try:
        return pd.read_csv(path, comment="#")
    except FileNotFoundError:
        raise IpaoError(f"{path}: missing (run `make beyond`)") from None
    except (OSError, pd.errors.ParserError, pd.errors.EmptyDataError, UnicodeDecodeError) as exc:
        raise IpaoError(f"{path}: unreadable results table ({str(exc).splitlines()[0][:80]})") from None


def _iqr(v: np.ndarray) -> float:
    return float(np.percentile(v, 75) - np.percentile(v, 25))


def _model_rows(folder: Path, model: BeyondModel, models: dict) -> pd.DataFrame:
    """Sampled-scenario rows of every method under ``model``."""
    own = _read(folder / f"scenarios_{model.tag}.csv")
    own = own[own["scenario"] >= 0]
    if model.fixed_from:
        fixed = _read(folder / f"scenarios_{models[model.fixed_from].tag}.csv")
        fixed = fixed[(fixed["scenario"] >= 0) & (fixed["method"] != "ipao")]
        if set(fixed["scenario"]) != set(own["scenario"]):
            raise IpaoError(f"{folder}: models {model.name} and {model.fixed_from} cover different "
                            "scenarios (re-run `make beyond` with the same BEYOND_SCENARIOS)")
        own = pd.concat([fixed, own[own["method"] == "ipao"]], ignore_index=True)
    return own


def _share(value: float, study: float | None) -> float:
    """``value / study``, the share of the study model's advantage left; NaN unless the study
    model had an advantage (``study > 0``), since a share of none (or of a deficit) is no number."""
    if study is None or not np.isfinite(study) or study <= 0.0:
        return float("nan")
    return float(value / study)


def beyond_table(results_dir: str | Path, prescription_gy: float, phantoms: list[str],
                 models: tuple[BeyondModel, ...] = MODELS) -> pd.DataFrame:
    """The table of ``make beyond`` (% of prescription; accuracy a fraction; times ms, s).

    Per phantom, model and method: CTV D98 5th percentile, IQR and mean, CTV D2 mean over the
    sampled scenarios. Per model (on the IPAO row): IPAO's D98 p5 minus IPRO's (points),
    IPAO's D98 IQR over IPRO's, ``advantage_survives`` = that p5 difference over the same
    difference under the ``study`` model (1 = all of IPAO's advantage survives the added
    uncertainty, 0 = none, < 0 = IPRO is better; NaN when the study model gave IPAO no p5
    advantage), ``iqr_advantage_survives`` the same for the IQR advantage 1 - IQR ratio, the
    predictor's accuracy as in ``layers_<run>.csv`` (``signal_correct``: fraction of each
    re-optimized layer's spots whose predicted phase was right at the planned times;
    ``predicted_correct`` the same as
    delivered; ``phase_off_*``, ``wrong_half``; means over layers and scenarios) and the
    per-layer solve wall time (p50, p99).
    """
    results_dir = Path(results_dir)
    by_name = {m.name: m for m in models}
    pct = 100.0 / prescription_gy
    rows = []
    for ph in phantoms:
        folder = results_dir / "beyond" / ph
        study_adv = study_iqr_rel = None
        for model in models:
            df = _model_rows(folder, model, by_name)
            stats = {}
            for method in METHODS:
                d = df[df["method"] == method]
                if d.empty:
                    raise IpaoError(f"{folder}: no {method} rows for model {model.name}")
                d98 = pct * d["ctv_d98"].to_numpy(dtype=float)
                stats[method] = {"phantom": ph, "model": model.name, "method": method,
                                 "scenarios": int(d["scenario"].nunique()),
                                 "d98_p5": float(np.percentile(d98, 5)), "d98_iqr": _iqr(d98),
                                 "d98_mean": float(d98.mean()),
                                 "d2_mean": float(pct * d["ctv_d2"].mean()),
                                 "delivery_time_mean_s": float(d["delivery_time_s"].mean())}
            adv = stats["ipao"]["d98_p5"] - stats["ipro"]["d98_p5"]
            iqr_rel = (stats["ipao"]["d98_iqr"] / stats["ipro"]["d98_iqr"]
                       if stats["ipro"]["d98_iqr"] > 0 else float("nan"))
            if model.name == "study":
                study_adv, study_iqr_rel = adv, iqr_rel
            lay = _read(folder / f"layers_{model.tag}.csv")
            tim = _read(folder / f"timings_{model.tag}.csv")
            lay, tim = lay[lay["scenario"] >= 0], tim[tim["scenario"] >= 0]
            stats["ipao"].update(
                ipao_minus_ipro_d98_p5=adv,
                ipao_iqr_rel_ipro=iqr_rel,
                # a share of an advantage only exists where the study had one (P111's p5: no)
                advantage_survives=_share(adv, study_adv),
                iqr_advantage_survives=_share(1.0 - iqr_rel, None if study_iqr_rel is None
                                              else 1.0 - study_iqr_rel),
                **{k: float(lay[k].mean()) for k in ACCURACY},
                solve_ms_p50=float(np.percentile(tim["solve_ms"], 50)),
                solve_ms_p99=float(np.percentile(tim["solve_ms"], 99)))
            rows.extend(stats[m] for m in METHODS)
    return pd.DataFrame(rows).reindex(columns=COLUMNS)


def beyond_figure(table: pd.DataFrame, path: str | Path) -> Path:
    """Per phantom: CTV D98 p5 (marker) and IQR (bar) of every method under every model, and
    IPAO's D98 p5 advantage over IPRO."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    phantoms = list(dict.fromkeys(table["phantom"]))
    models = list(dict.fromkeys(table["model"]))
    colors = {"4dro": "#8c8c8c", "ipo": "#4c72b0", "ipro": "#55a868", "ipao": "#c44e52"}
    fig, axes = plt.subplots(2, len(phantoms), figsize=(4.2 * len(phantoms) + 1.0, 7.2),
                             squeeze=False, sharex=True)
    x = np.arange(len(models))
    w = 0.8 / len(METHODS)
    for j, ph in enumerate(phantoms):
        t = table[table["phantom"] == ph]
        ax = axes[0, j]
        for k, method in enumerate(METHODS):
            r = t[t["method"] == method].set_index("model").reindex(models)
            xs = x + (k - (len(METHODS) - 1) / 2) * w
            ax.bar(xs, r["d98_iqr"].to_numpy(dtype=float), width=w, color=colors[method], alpha=0.35)
        ax.set_title(f"{ph}: CTV D98 IQR (bars)")
        ax.set_ylabel("IQR (% of prescription)")
        ax2 = ax.twinx()
        for k, method in enumerate(METHODS):
            r = t[t["method"] == method].set_index("model").reindex(models)
            xs = x + (k - (len(METHODS) - 1) / 2) * w
            ax2.plot(xs, r["d98_p5"].to_numpy(dtype=float), "o", color=colors[method],
                     label=method.upper())
        ax2.set_ylabel("D98 p5 (% of prescription, markers)")
        if j == 0:
            ax2.legend(loc="lower left", fontsize=8)
        ipao = t[t["method"] == "ipao"].set_index("model").reindex(models)
        axes[1, j].bar(x, ipao["ipao_minus_ipro_d98_p5"].to_numpy(dtype=float), color=colors["ipao"])
        axes[1, j].axhline(0.0, color="0.3", lw=0.8)
        axes[1, j].set_ylabel("IPAO − IPRO, D98 p5 (points)")
        axes[1, j].set_xticks(x, models, rotation=35, ha="right", fontsize=8)
        axes[1, j].grid(axis="y", color="0.9")
    fig.suptitle("The study under added uncertainty: irregular breathing and delivery times")
    fig.tight_layout()
    save_figure_atomic(fig, Path(path))
    plt.close(fig)
    return Path(path)
