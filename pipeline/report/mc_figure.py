"""The figure of ``ipao validate-dose``: ipao's spots over MCsquare's, and the plan's
MC/ipao dose ratio by depth inside the CTV (docs/method.md §4.3).

Top row: laterally integrated depth dose of one example spot per class (and one in water),
ipao as a line, MC as points, both over MC's peak; bottom row: the lateral profile at MC's
peak depth (integrated over the other lateral axis), same normalisation. Last column: the
plan's MC/ipao ratio in the depth bins below the CTV surface.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

IPAO_COLOUR = "#1f77b4"
MC_COLOUR = "#d62728"


def plot_mc_comparison(examples: list[dict], depth_rows: list[dict], path: str | Path,
                       title: str = "") -> Path:
    """Draw the figure (PNG, written atomically)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ..core.atomic import save_figure_atomic

    n = max(len(examples) + (1 if depth_rows else 0), 1)
    fig, axes = plt.subplots(2, n, figsize=(3.0 * n, 5.6), squeeze=False)
    for c, ex in enumerate(examples):
        top, bottom = axes[0, c], axes[1, c]
        peak = float(np.max(ex["idd_mc"])) or 1.0
        top.plot(ex["depth_cm"], ex["idd_ipao"] / peak, color=IPAO_COLOUR, lw=1.2, label="ipao")
        top.plot(ex["depth_cm"], ex["idd_mc"] / peak, "o", ms=2.5, color=MC_COLOUR, label="MC")
        nz = np.flatnonzero(np.asarray(ex["idd_mc"]) > 1e-3 * peak)
        if nz.size:
            top.set_xlim(ex["depth_cm"][nz[0]] - 1.0, ex["depth_cm"][nz[-1]] + 1.0)
        top.set_title(ex["label"], fontsize=7)
        top.set_xlabel("depth (cm)", fontsize=7)
        lat = float(np.max(ex["lateral_mc"])) if len(ex["lateral_mc"]) else 1.0
        bottom.plot(ex["lateral_ipao_cm"], ex["lateral_ipao"] / lat, color=IPAO_COLOUR, lw=1.2)
        bottom.plot(ex["lateral_mc_cm"], ex["lateral_mc"] / lat, "o", ms=2.5, color=MC_COLOUR)
        bottom.set_xlim(-3.0, 3.0)
        bottom.set_xlabel("lateral offset at MC's peak (cm)", fontsize=7)
        for ax in (top, bottom):
            ax.tick_params(labelsize=6)
        if c == 0:
            top.set_ylabel("integrated depth dose / MC peak", fontsize=7)
            bottom.set_ylabel("lateral profile / MC max", fontsize=7)
            top.legend(fontsize=6, frameon=False)
    if depth_rows:
        ax = axes[0, n - 1]
        labels = [f"{r['depth_lo_mm']:g}-{r['depth_hi_mm']:g}" if np.isfinite(r["depth_hi_mm"])
                  else f">{r['depth_lo_mm']:g}" for r in depth_rows]
        ax.bar(range(len(depth_rows)), [r["ratio"] for r in depth_rows], color="#7f7f7f")
        ax.axhline(1.0, color="k", lw=0.6)
        lo = min(r["ratio"] for r in depth_rows if np.isfinite(r["ratio"]))
        ax.set_ylim(min(0.9, lo - 0.02), 1.05)
        ax.set_xticks(range(len(depth_rows)), labels, fontsize=6)
        ax.set_xlabel("depth inside the CTV surface (mm)", fontsize=7)
        ax.set_ylabel("plan dose MC / ipao", fontsize=7)
        ax.set_title("plan, phase 0", fontsize=7)
        ax.tick_params(labelsize=6)
        axes[1, n - 1].axis("off")
    if title:
        fig.suptitle(title, fontsize=7)
    fig.tight_layout()
    save_figure_atomic(fig, path)
    plt.close(fig)
    return Path(path)
