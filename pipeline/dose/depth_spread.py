"""How much a lung texture spreads the water-equivalent depth of the target, per field.

A probe of the lung-texture data ablation (docs/method.md §2.2): the phantom is built twice,
smooth and textured (the same calibration, the same deformation), and for every CTV voxel of
one phase the WEPL along each field's parallel ray is traced through both RSP maps
(:func:`ipao.dose.raytrace.wepl_at_points`, the dose engine's own ray tracing). The spread of
the difference, textured − smooth, is the spread of the Bragg-peak positions that the texture
adds to the beam's rays at the target. It is set against the prediction of the texture's
formula, ``RSP_lung sd sqrt(L ell)`` with ``L`` the geometric lung path of each ray (traced
the same way through the lung mask).

Run::

    python -m ipao.dose.depth_spread P101 --lung-texture 0.3 --out results/lung_texture_depth_spread.csv

Units: cm (WEPL in cm of water).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from ..core.config import load_phantom_config
from ..core.errors import IpaoError
from ..model.anatomy import with_lung_texture
from ..model.phantom import Phantom, build_phantom
from .raytrace import wepl_at_points
from .rsp import rsp_from_density

COLUMNS = ("phantom", "field_deg", "phase", "lung_texture_sd", "lung_texture_length_cm",
           "ctv_voxels", "lung_path_cm_median", "wepl_smooth_cm_median", "wepl_shift_cm_mean",
           "wepl_spread_cm", "wepl_spread_predicted_cm", "spread_ratio")


def depth_spread(smooth: Phantom, tex: Phantom, gantry_deg, phase: int) -> list[dict]:
    """Per field: the CTV's WEPL in the smooth and textured phantom, and the predicted spread.

    Parameters
    ----------
    smooth, tex : Phantom
        The same phantom without and with lung texture (``tex.lung_texture`` not None).
    gantry_deg : sequence of float
        Field angles, degrees.
    phase : int
        Breathing phase whose CTV voxels and RSP are used.

    Returns
    -------
    list of dict
        One row per field with the keys of :data:`COLUMNS` (except ``phantom``); the spread is
        the standard deviation over the CTV voxels, cm.
    """
    if tex.lung_texture is None:
        raise IpaoError("depth_spread: the textured phantom has no lung texture (sd = 0)")
    grid = smooth.grid
    m = smooth.roi_masks(phase, include_itv=False)
    pts = grid.centres(np.flatnonzero(m["CTV"].ravel()))
    lung = (m["right lung"] | m["left lung"]) & ~m["CTV"]
    rsp_s = rsp_from_density(smooth.density(phase))
    rsp_t = rsp_from_density(tex.density(phase))
    rsp_lung = float(np.median(rsp_s[lung]))     # the smooth lung of this phase
    sd, ell = tex.anatomy.lung_texture_sd, tex.anatomy.lung_texture_length_cm
    rows = []
    for g in gantry_deg:
        w_s = wepl_at_points(rsp_s, grid, float(g), pts)
        w_t = wepl_at_points(rsp_t, grid, float(g), pts)
        path = wepl_at_points(lung.astype(np.float32), grid, float(g), pts)
        diff = w_t - w_s
        predicted = rsp_lung * sd * np.sqrt(np.mean(path) * ell)
        rows.append({"field_deg": float(g), "phase": int(phase), "lung_texture_sd": sd,
                     "lung_texture_length_cm": ell, "ctv_voxels": int(len(pts)),
                     "lung_path_cm_median": float(np.median(path)),
                     "wepl_smooth_cm_median": float(np.median(w_s)),
                     "wepl_shift_cm_mean": float(diff.mean()),
                     "wepl_spread_cm": float(diff.std()),
                     "wepl_spread_predicted_cm": float(predicted),
                     "spread_ratio": float(diff.std() / predicted) if predicted > 0 else np.nan})
    return rows


def main(argv: list[str] | None = None) -> int:
    from ..core.atomic import atomic_output
    from .plan_geometry import plan_config

    ap = argparse.ArgumentParser(prog="python -m ipao.dose.depth_spread",
                                 description=__doc__.splitlines()[0])
    ap.add_argument("phantoms", nargs="+", help="phantom names or TOMLs (P101, P111, P114, tiny)")
    ap.add_argument("--lung-texture", type=float, default=0.3, metavar="SD",
                    help="relative sd of the lung texture, (0, 1] (default 0.3)")
    ap.add_argument("--phase", type=int, default=None,
                    help="breathing phase (default: the reference phase)")
    ap.add_argument("--out", type=Path, default=None, help="CSV to write (default: print)")
    args = ap.parse_args(argv)
    try:
        if not 0.0 < args.lung_texture <= 1.0:
            raise IpaoError(f"--lung-texture must be in (0, 1], got {args.lung_texture}")
        if args.phase is not None and not 0 <= args.phase < 10:
            raise IpaoError(f"--phase must be in 0-9, got {args.phase}")
        import pandas as pd
        rows = []
        for name in args.phantoms:
            cfg = load_phantom_config(name)
            smooth = build_phantom(cfg)
            tex = build_phantom(with_lung_texture(cfg, args.lung_texture))
            phase = smooth.reference_phase if args.phase is None else args.phase
            angles = plan_config(cfg).gantry_deg
            rows += [{"phantom": cfg.name, **r} for r in depth_spread(smooth, tex, angles, phase)]
        table = pd.DataFrame(rows, columns=list(COLUMNS))
        if args.out is None:
            print(table.to_string(index=False))
        else:
            with atomic_output(args.out) as fh:
                table.to_csv(fh, index=False, float_format="%.6g")
            print(f"wrote {args.out}")
    except IpaoError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
