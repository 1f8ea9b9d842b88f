"""Commission the nuclear halo's width in water against MCsquare (docs/method.md §4.2).

``pencil-v2-halo`` puts Bortfeld's nuclear part of the depth dose on a Gaussian wider than the
core by ``sigma_n = k R0`` (:class:`ipao.dose.engine.EngineOptions`, ``nuclear_halo = k``). The
one parameter ``k`` is chosen in **water only**, the way a planning system's beam model is
commissioned in a water tank: for every water spot of ``ipao validate-dose`` (the same sample,
seed and MC runs, taken from its cache) and a quarter, half and three quarters of MC's peak
depth, the share of the depth slab's dose in rings around the spot axis (:data:`RING_EDGES_CM`),
ipao's against MC's; the rms of the differences over spots, depths and rings (points of %) is
minimised over the values given. The phantom's spots and plans are the validation and play no
part here.

Run: ``python -m ipao.halo_commissioning data/P101.h5 --values 0,0.05,0.1,0.15``;
writes ``<out>/halo_commissioning.csv`` (one row per value: rms, and the median differences in
the core (r < 0.9 cm), at 1.2-2.1 cm and beyond 2.1 cm, per depth).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

#: Ring edges around the spot axis, cm.
RING_EDGES_CM = np.array([0.0, 0.3, 0.6, 0.9, 1.2, 1.5, 1.8, 2.1, 2.4, 3.0, 3.6, 4.5, 6.0])
#: Depths of the rings as fractions of MC's peak depth (laterally integrated).
DEPTH_FRACTIONS = (0.25, 0.5, 0.75)


def ring_shares(dose: np.ndarray, frame, peak_slab: int, fractions=DEPTH_FRACTIONS,
                edges: np.ndarray = RING_EDGES_CM) -> np.ndarray:
    """Share of each depth slab's dose in rings around a spot's axis.

    Parameters
    ----------
    dose : ndarray, grid shape
        A spot's dose (any unit).
    frame : :class:`ipao.evaluate.dose_comparison.BeamFrame`
        The spot's depth and BEV coordinates.
    peak_slab : int
        Index of the slab the fractions refer to (MC's laterally integrated peak).

    Returns
    -------
    ndarray, shape (len(fractions), len(edges) - 1)
        Rows sum to at most 1 (dose beyond the last edge is left out).
    """
    slab = frame.slab_index()
    r = np.sqrt(frame.u_cm**2 + frame.w_cm**2)
    out = np.zeros((len(fractions), len(edges) - 1))
    for i, fr in enumerate(fractions):
        sel = slab == int(round(fr * peak_slab))
        total = float(dose[sel].sum())
        if total <= 0.0:
            continue
        ring = np.digitize(r[sel], edges) - 1
        inside = ring < len(edges) - 1
        out[i] = np.bincount(ring[inside], dose[sel][inside], minlength=len(edges) - 1) / total
    return out


def ring_summary(diff_points: np.ndarray) -> dict:
    """rms and median differences (ipao - MC, points of %) by region, from an array of shape
    (spots, depths, rings) over :data:`RING_EDGES_CM`'s rings."""
    ring = np.searchsorted(RING_EDGES_CM, [0.9, 1.2, 2.1])   # the regions' edges, as ring indices

    def med(a):
        return [float(x) for x in np.median(a, axis=0)]
    return {"rms": float(np.sqrt(np.mean(diff_points**2))),
            "core": med(diff_points[:, :, :ring[0]].sum(-1)),
            "r_1.2_2.1": med(diff_points[:, :, ring[1]:ring[2]].sum(-1)),
            "beyond_2.1": med(diff_points[:, :, ring[2]:].sum(-1))}


def commission(path: str | Path, values, settings) -> list[dict]:
    """One row per halo value ``k`` (``sigma_n / R0``), from the water spots of
    ``validate_dose(path, settings)`` run with ``pencil-v2`` plus that halo."""
    import dataclasses

    from .dose.engine import engine_options
    from .evaluate.dose_comparison import integrated_depth_dose
    from .validate_dose import validate_dose

    rows = []
    for k in values:
        seen = []

        def observe(medium, stop, ipao, mc, frame, seen=seen):
            if medium != "water":
                return
            peak = int(np.argmax(integrated_depth_dose(mc, frame)))
            seen.append(100.0 * (ring_shares(ipao, frame, peak) - ring_shares(mc, frame, peak)))

        opts = engine_options("pencil-v2").with_(nuclear_halo=float(k),
                                                 name=f"pencil-v2+halo{float(k):g}")
        validate_dose(path, dataclasses.replace(settings, ipao_engine=opts), observe=observe)
        d = np.array(seen)
        summ = ring_summary(d)
        rows.append({"nuclear_halo": float(k), "spots": len(seen), "rms_points": summ["rms"],
                     **{f"{reg}_{fr:g}": v for reg in ("core", "r_1.2_2.1", "beyond_2.1")
                        for fr, v in zip(DEPTH_FRACTIONS, summ[reg], strict=True)}})
    return rows


def main(argv: list[str] | None = None) -> int:
    from .core.errors import IpaoError
    from .validate_dose import ValidateSettings

    ap = argparse.ArgumentParser(prog="python -m ipao.halo_commissioning",
                                 description=__doc__.split("\n\n")[0])
    ap.add_argument("spot_file")
    ap.add_argument("--values", default="0,0.05,0.08,0.1,0.12,0.15,0.2,0.3,0.45",
                    help="halo widths sigma_n / R0 to try (comma-separated)")
    ap.add_argument("--out", default="results/mc", help="directory of halo_commissioning.csv")
    ap.add_argument("--cache", default="data/mc-cache")
    a = ap.parse_args(argv)
    try:
        values = [float(v) for v in a.values.split(",") if v.strip()]
        if not values or any(not 0.0 <= v <= 1.0 for v in values):
            raise ValueError
    except ValueError:
        print(f"error: --values {a.values}: give halo widths in [0, 1], comma-separated",
              file=sys.stderr)
        return 2
    import tempfile

    out = Path(a.out)
    with tempfile.TemporaryDirectory(prefix="ipao-halo-") as tmp:
        # validate-dose's own tables of each value are not kept: only the rings are the result
        settings = ValidateSettings(plan=None, out_dir=Path(tmp), cache_dir=Path(a.cache),
                                    progress=False)
        try:
            rows = commission(a.spot_file, values, settings)
        except IpaoError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
    import pandas as pd

    from .core.atomic import write_frame_atomic
    from .core.provenance import provenance
    prov = provenance(stage="halo-commissioning", spot_file=str(a.spot_file))
    header = " ".join(f"{k}={v}" for k, v in prov.items()
                      if k in ("ipao_version", "source_hash", "git_commit"))
    p = out / "halo_commissioning.csv"
    write_frame_atomic(p, pd.DataFrame(rows), header_comment=header)
    best = min(rows, key=lambda r: r["rms_points"])
    print(f"wrote {p}; smallest rms {best['rms_points']:.3f} points at sigma_n/R0 = "
          f"{best['nuclear_halo']:g}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
