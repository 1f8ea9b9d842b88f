"""``make plan-roundtrip``: a phantom's plans out as DICOM and back, and an outside reader's DVH.

``python -m ipao.dicom.plan_roundtrip [--phantom P101] [--spot-file data/P101.h5]``:

1. the phantom as a DICOM 4DCT + RT Structure Set (:func:`ipao.dicom.export.export_phantom_dicom`)
   and every stored plan and IPAO (nominal scenario) as RT Ion Plan + RT Dose
   (:func:`ipao.dicom.plan_export.export_plans`, checked against that structure set), in a
   temporary directory (``--keep DIR`` keeps them there instead);
2. each RT Ion Plan read back (:func:`ipao.dicom.rt_plan_read.read_rt_ion_plan`): spots,
   energies and order against the file's delivered spots, MU against ipao's, and the read
   plan's nominal dose (the evaluate stage's replay) against ipao's, relative to its maximum;
3. CTV D98 and D2 and the heart's and esophagus' D2 from the RT Dose and RT Structure Set by
   :mod:`ipao.dicom.outside_dvh` (no ipao code) against ipao's own, % of the prescription.

Writes ``results/plan_roundtrip.csv`` (one row per method) and prints it; exits 1 when a
number is outside its bound (spots not identical, MU beyond 1e-6 relative, dose beyond 0.1 %
of its maximum, a DVH number beyond 0.5 % of the prescription).
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np

ROIS = (("CTV", "ctv", (98.0, 2.0)), ("Heart", "heart", (2.0,)),
        ("Esophagus", "esophagus", (2.0,)))


def run(phantom: str, spot_file: str | Path, work: Path, config_file=None) -> list[dict]:
    """Steps 1-3 of the module docstring in ``work`` (an empty directory); one dict per method."""
    import pydicom

    from ..core.config import config_hash, load_experiment_config, load_phantom_config
    from ..dose.beam_model import load_default_beam_model
    from ..evaluate.replay import replay
    from ..model.phantom import build_phantom
    from .export import export_phantom_dicom
    from .hu_calibration import load_calibration
    from .outside_dvh import roi_dose_at_volumes
    from .plan_export import deliver, export_plans
    from .rt_plan_read import read_rt_ion_plan

    cfg = load_phantom_config(phantom)
    export_phantom_dicom(build_phantom(cfg), work / "ct", load_calibration(None),
                         identity=config_hash(cfg))
    report = export_plans(spot_file, work / "plans", config_file=config_file,
                          dicom_dir=work / "ct")
    rs = pydicom.dcmread(work / "ct" / "RS_reference.dcm")
    bm = load_default_beam_model()
    rx = load_experiment_config(config_file).prescription_gy
    methods = tuple(m.method for m in report.methods)
    ctx, dls = deliver(spot_file, methods, -1, config_file)
    s = ctx.data.spots
    rows = []
    for m in report.methods:
        dl = dls[m.method]
        idx = np.flatnonzero(dl.weights > 0)
        p = read_rt_ion_plan(m.plan_file, bm, frame_uid=str(rs.FrameOfReferenceUID),
                             rtstruct_uid=str(rs.SOPInstanceUID))
        same = (p.n_spots == idx.size and np.array_equal(p.field, s.field[idx])
                and np.allclose(p.y_cm, s.y_cm[idx], atol=1e-6)
                and np.allclose(p.z_cm, s.z_cm[idx], atol=1e-6)
                and np.allclose(p.energy_mev, s.energy_mev[idx], rtol=1e-12))
        row = {"method": m.method, "n_spots": int(p.n_spots), "same_spots": bool(same),
               "max_rel_mu": float(np.max(np.abs(p.mu / dl.weights[idx] - 1.0))) if same
               else float("nan")}
        if same:
            back = np.zeros(s.field.size)
            back[idx] = p.mu
            again = replay(ctx.stack, s, back, ctx.scenario(-1), ctx.cfg.timing, idx).dose
            row["dose_diff_of_max"] = float(np.max(np.abs(again - dl.dose)) / dl.dose.max())
        worst = 0.0
        for roi, key, percents in ROIS:
            got = roi_dose_at_volumes(m.dose_file, work / "ct" / "CT_phase_00",
                                      work / "ct" / "RS_reference.dcm", roi, percents)
            for x, v in zip(percents, got, strict=True):
                name = f"{key}_d{x:g}"
                row[f"{name}_gy"] = m.metrics[name]
                row[f"{name}_outside_gy"] = v
                worst = max(worst, abs(v - m.metrics[name]) / rx * 100.0)
        row["max_dvh_diff_percent_rx"] = worst
        rows.append(row)
    return rows


def within_bounds(row: dict) -> bool:
    return (row["same_spots"] and row["max_rel_mu"] <= 1e-6
            and row.get("dose_diff_of_max", 1.0) <= 1e-3 and row["max_dvh_diff_percent_rx"] <= 0.5)


def main(argv: list[str] | None = None) -> int:
    from ..core.atomic import write_csv_atomic
    from ..core.errors import IpaoError

    ap = argparse.ArgumentParser(prog="python -m ipao.dicom.plan_roundtrip",
                                 description=__doc__.splitlines()[0])
    ap.add_argument("--phantom", default="P101")
    ap.add_argument("--spot-file", default=None, help="default: data/<phantom>.h5")
    ap.add_argument("--config", default=None)
    ap.add_argument("--out", default="results/plan_roundtrip.csv")
    ap.add_argument("--keep", default=None, help="write the DICOM into this new directory")
    a = ap.parse_args(argv)
    spot = a.spot_file or f"data/{a.phantom}.h5"
    try:
        if a.keep:
            work = Path(a.keep)
            work.mkdir(parents=True, exist_ok=False)
            rows = run(a.phantom, spot, work, a.config)
        else:
            with tempfile.TemporaryDirectory(prefix="ipao-plan-roundtrip-") as tmp:
                rows = run(a.phantom, spot, Path(tmp), a.config)
    except (IpaoError, FileExistsError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    keys = list(dict.fromkeys(k for r in rows for k in r))
    write_csv_atomic(a.out, {k: np.asarray([r.get(k, np.nan) for r in rows]) for k in keys})
    for r in rows:
        print(f"{r['method']:<9} spots {r['n_spots']} same {r['same_spots']}, MU {r['max_rel_mu']:.1e} "
              f"rel, dose {r.get('dose_diff_of_max', float('nan')):.1e} of max, DVH outside "
              f"reader within {r['max_dvh_diff_percent_rx']:.4f} % of Rx")
    print(f"wrote {a.out}")
    return 0 if all(within_bounds(r) for r in rows) else 1


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
