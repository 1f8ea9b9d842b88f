"""``make dicom-roundtrip``: a phantom through DICOM and back, and the study on both (issue 25).

    python -m ipao.dicom.roundtrip [--phantom P101] [--scenarios 20] [--workers 1]
                                   [--work data/dicom_roundtrip] [--results results]

Stages (each skipped when its inputs, command and the sources are unchanged, as in
:mod:`ipao.reproduce`), in ``--work``:

1. ``ipao generate`` the phantom -> ``phantom/<name>.h5`` (the phantom's own spot data);
2. export it as DICOM (:func:`ipao.dicom.export.export_phantom_dicom`) -> ``dicom/``;
3. import that DICOM with the phantom's own TOML as the patient TOML and the packaged import
   configuration, or ``--import-config``'s (:func:`ipao.dicom.spot_import.import_dicom`) ->
   ``imported/<name>.h5``;
   beside it ``imported/anatomy.json``: the ROI volumes of both and the registration's
   displacement against the phantom's known deformation inside the phantom's ITV
   (:func:`registration_error_mm`), which the spot file does not keep;
4. ``ipao optimize --method all`` on both files, then ``ipao evaluate`` (4DRO, IPO, IPRO, IPAO)
   on the nominal and the first ``--scenarios`` sampled scenarios of the evaluation seed: both
   files carry the phantom's name and breathing statistics, so they see the same breathing;
5. the comparison (:func:`roundtrip_table`) -> ``<results>/dicom_roundtrip.csv`` and the run
   record (command, git commit, machine, stage times, registration per phase)
   ``<results>/dicom_roundtrip.json``.

The targets are the issue's: ROI volumes within 2 %, registration error inside the ITV mean
<= 1 mm and 95th percentile <= 2 mm, CTV D98 (mean over the scenarios, and nominal) within
1 point of the prescription per method. The table reports whether each is met; nothing here
is tuned towards them.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path

import numpy as np

from ..core.config import data_file, load_experiment_config, phantom_config_path
from ..core.provenance import source_fingerprint
from ..reproduce import Stage, plan_files, run_stages

METHODS = ("4dro", "ipo", "ipro", "ipao")
#: ROIs whose volumes are compared (the import derives CTV+1cm and healthy lung itself).
VOLUME_ROIS = ("CTV", "ITV", "CTV+1cm", "heart", "esophagus", "right lung", "healthy lung", "body")
VOLUME_TOL = 0.02
REG_MEAN_MM, REG_P95_MM = 1.0, 2.0
D98_TOL_POINTS = 1.0


def registration_error_mm(phantom, patient, mask: np.ndarray | None = None,
                          phases=None) -> dict:
    """Error of an imported patient's pull maps against the phantom's exact deformation.

    Parameters
    ----------
    phantom : ipao.model.phantom.Phantom
        The phantom the DICOM was exported from (its ``pull_points`` are exact).
    patient : ipao.dicom.anatomy.ImportedPatient
        The import of that DICOM (pull maps from the registration).
    mask : bool array on the phantom's grid, optional
        Where the error is measured (default: the phantom's reference-phase ITV).
    phases : iterable of int, optional
        The phases pooled (default: every non-reference phase of ``patient``).

    Returns
    -------
    dict
        ``mean_mm``, ``p95_mm``, ``max_mm`` over the voxel centres of ``mask`` (the phantom's
        reference-phase ITV) in the phases (pooled), ``largest_true_mm`` (the
        largest true displacement there, so that a small error means something), and
        ``per_phase``: phase -> {mean_mm, p95_mm, true_mean_mm}.
    """
    if mask is None:
        mask = phantom.roi_masks(phantom.reference_phase)["ITV"]
    pts = phantom.grid.centres(np.flatnonzero(mask.ravel()))
    errors, per_phase, largest = [], {}, 0.0
    for s in (range(len(patient.forward_cm)) if phases is None else phases):
        if s == phantom.reference_phase:
            continue
        true = phantom.pull_points(s, pts) - pts
        est = patient.pull_points(s, pts) - pts
        err = 10.0 * np.linalg.norm(est - true, axis=1)
        errors.append(err)
        tlen = 10.0 * np.linalg.norm(true, axis=1)
        largest = max(largest, float(tlen.max()))
        per_phase[str(s)] = {"mean_mm": float(err.mean()),
                             "p95_mm": float(np.percentile(err, 95)),
                             "true_mean_mm": float(tlen.mean())}
    err = np.concatenate(errors)
    return {"mean_mm": float(err.mean()), "p95_mm": float(np.percentile(err, 95)),
            "max_mm": float(err.max()), "largest_true_mm": largest, "n_points": int(pts.shape[0]),
            "per_phase": per_phase}


def phantom_roi_volumes(phantom) -> dict[str, float]:
    """cm^3 of :data:`VOLUME_ROIS` on the phantom's reference phase."""
    masks = phantom.roi_masks(phantom.reference_phase)
    vv = phantom.grid.voxel_volume_cm3
    return {roi: float(masks[roi].sum()) * vv for roi in VOLUME_ROIS if roi in masks}


def d98_summary(scenarios_csv: Path, prescription_gy: float) -> dict[str, dict[str, float]]:
    """Per method, CTV D98 in % of the prescription: ``nominal`` (scenario -1) and ``mean``
    over the sampled scenarios, with their count ``n``."""
    import pandas as pd

    df = pd.read_csv(scenarios_csv, comment="#")
    out = {}
    for m, g in df.groupby("method"):
        d = 100.0 * g.set_index("scenario")["ctv_d98"] / prescription_gy
        sampled = d[d.index >= 0]
        out[str(m)] = {"nominal": float(d.loc[-1]), "mean": float(sampled.mean()),
                       "n": int(sampled.size)}
    return out


def roundtrip_table(anatomy: dict, d98_phantom: dict, d98_imported: dict):
    """The comparison as one long table: a row per quantity and item, the phantom's value,
    the imported one, their difference, the target and whether it is met."""
    import pandas as pd

    rows = []
    for roi, want in anatomy["volumes_phantom_cm3"].items():
        got = anatomy["volumes_imported_cm3"][roi]
        rel = got / want - 1.0
        rows.append(("roi_volume", roi, "cm3", want, got, 100.0 * rel, "|rel| <= 2 %",
                     abs(rel) <= VOLUME_TOL))
    reg = anatomy["registration_error"]
    rows.append(("registration_error_itv", "mean", "mm", np.nan, reg["mean_mm"], np.nan,
                 "<= 1 mm", reg["mean_mm"] <= REG_MEAN_MM))
    rows.append(("registration_error_itv", "p95", "mm", np.nan, reg["p95_mm"], np.nan,
                 "<= 2 mm", reg["p95_mm"] <= REG_P95_MM))
    for stat in ("mean", "nominal"):
        for m in METHODS:
            if m not in d98_phantom or m not in d98_imported:
                continue
            a, b = d98_phantom[m][stat], d98_imported[m][stat]
            rows.append((f"ctv_d98_{stat}", m, "% of prescription", a, b, b - a,
                         "|diff| <= 1 point", abs(b - a) <= D98_TOL_POINTS))
    return pd.DataFrame(rows, columns=["quantity", "item", "unit", "phantom", "imported",
                                       "difference", "target", "met"])


def _stages(phantom: str, n: int, workers: int, work: Path, cache: dict,
            import_config: Path | None = None) -> list[Stage]:
    exp = data_file("experiment.toml")
    cfg_path = phantom_config_path(phantom)
    ph_dir, dicom, imp_dir = work / "phantom", work / "dicom", work / "imported"
    ph_h5, imp_h5 = ph_dir / f"{phantom}.h5", imp_dir / f"{phantom}.h5"
    anatomy = imp_dir / "anatomy.json"

    def build():
        if "phantom" not in cache:
            from ..core.config import load_phantom_config
            from ..model.phantom import build_phantom
            cfg = load_phantom_config(phantom)
            cache["config"], cache["phantom"] = cfg, build_phantom(cfg)
        return cache["config"], cache["phantom"]

    def export():
        from ..core.config import config_hash
        from .export import export_phantom_dicom
        from .hu_calibration import load_calibration
        cfg, ph = build()
        if dicom.exists():  # the export refuses a non-empty folder: this one is ours
            shutil.rmtree(dicom)
        print(export_phantom_dicom(ph, dicom, load_calibration(),
                                   identity=config_hash(cfg)).format_report(), flush=True)

    def import_():
        from ..core.atomic import atomic_output
        from .spot_import import import_dicom
        cfg, ph = build()
        imp_dir.mkdir(parents=True, exist_ok=True)
        _, report = import_dicom(dicom, cfg.source, imp_dir, import_toml=import_config,
                                 progress=lambda line: print(line, flush=True))
        print(report.format_report(registration=False), flush=True)  # the log printed them
        info = {"volumes_phantom_cm3": phantom_roi_volumes(ph),
                "volumes_imported_cm3": {r: report.roi_volumes_cm3[r] for r in VOLUME_ROIS
                                         if r in report.roi_volumes_cm3},
                "registration_error": registration_error_mm(ph, report.patient),
                "registration_quality": [vars(q) for q in report.quality],
                "motion_measured_cm": report.motion_cm,
                "n_spots": report.n_spots, "n_rows": report.n_rows,
                "import_seconds": report.seconds}
        with atomic_output(anatomy) as fh:
            fh.write(json.dumps(info, indent=1))

    cal = data_file("hu_calibration.toml")
    imp_cfg = data_file("dicom_import.toml")
    stages = [
        Stage(f"generate {phantom}", "generate",
              ["generate", "--phantom", phantom, "--out", str(ph_dir), "--figures", str(work),
               "--quiet"],
              [cfg_path, data_file("beam_model.toml")], [ph_h5]),
        Stage(f"export-dicom {phantom}", "export-dicom",
              ["export-dicom", "--phantom", phantom, "--out", str(dicom)],
              [cfg_path, cal], [dicom], action=export),
        # its input is a folder (no fingerprint): it runs whenever the export ran
        Stage(f"import {phantom}", "import",
              ["import", str(dicom), "--patient", str(cfg_path), "--out", str(imp_dir),
               *(["--config", str(import_config)] if import_config else [])],
              [cfg_path, cal, imp_cfg, data_file("beam_model.toml"),
               *([import_config] if import_config else [])], [imp_h5, anatomy],
              action=import_, after_any=True),
    ]
    for label, h5 in (("phantom", ph_h5), ("imported", imp_h5)):
        stages.append(Stage(f"optimize {label}", "optimize",
                            ["optimize", str(h5), "--method", "all", "--budget", "study",
                             "--config", str(exp), "--no-progress"],
                            [h5, exp], plan_files(h5)))
    for label, h5 in (("phantom", ph_h5), ("imported", imp_h5)):
        out = work / "results" / label
        stages.append(Stage(f"evaluate {label}", "evaluate",
                            ["evaluate", str(h5), "--methods", ",".join(METHODS), "--scenarios",
                             str(n), "--workers", str(workers), "--out", str(out), "--force",
                             "--config", str(exp), "--quiet"],
                            [h5, exp, *plan_files(h5)], [out / "scenarios_study.csv"]))
    return stages


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m ipao.dicom.roundtrip",
                                 description=__doc__.splitlines()[0])
    ap.add_argument("--phantom", default="P101")
    ap.add_argument("--scenarios", type=int, default=20,
                    help="sampled scenarios (the first N of the evaluation seed), besides the nominal")
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--work", type=Path, default=Path("data/dicom_roundtrip"),
                    help="folder for the spot files, the DICOM, plans and evaluate runs")
    ap.add_argument("--results", type=Path, default=Path("results"),
                    help="where dicom_roundtrip.csv and .json go (default results/)")
    ap.add_argument("--import-config", type=Path, default=None,
                    help="an import TOML for `ipao import` (default: the packaged one)")
    ap.add_argument("--force", action="store_true", help="re-run every stage")
    args = ap.parse_args(argv)
    if args.scenarios < 1 or args.workers < 1:
        print("error: --scenarios and --workers must be >= 1", file=sys.stderr)
        return 2
    from ..core.errors import IpaoError
    try:
        phantom_config_path(args.phantom)
    except IpaoError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    work = args.work.resolve()
    stamps = work / ".stamps"
    stamps.mkdir(parents=True, exist_ok=True)
    t_all = time.perf_counter()
    if args.import_config is not None and not args.import_config.is_file():
        print(f"error: --import-config {args.import_config}: no such file", file=sys.stderr)
        return 2
    ic = args.import_config.resolve() if args.import_config else None
    stages = _stages(args.phantom, args.scenarios, args.workers, work, {}, ic)
    rc, timings = run_stages(stages, stamps, source_fingerprint(), args.force)
    if rc != 0:
        return rc

    from ..bench import machine, peak_memory_mb
    from ..core.atomic import atomic_output, write_frame_atomic
    from ..core.provenance import git_commit

    cfg = load_experiment_config(data_file("experiment.toml"))
    anatomy = json.loads((work / "imported" / "anatomy.json").read_text())
    d98 = {label: d98_summary(work / "results" / label / "scenarios_study.csv", cfg.prescription_gy)
           for label in ("phantom", "imported")}
    table = roundtrip_table(anatomy, d98["phantom"], d98["imported"])
    results = args.results.resolve()
    results.mkdir(parents=True, exist_ok=True)
    command = "python -m ipao.dicom.roundtrip " + " ".join(argv if argv is not None else sys.argv[1:])
    header = (f"ipao dicom-roundtrip phantom={args.phantom} scenarios={args.scenarios} "
              f"seed={cfg.seeds.evaluation} git={git_commit()}")
    write_frame_atomic(results / "dicom_roundtrip.csv", table.round(4), header)
    info = {"command": command.strip(), "git_commit": git_commit(), "machine": machine(),
            "finished_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            "phantom": args.phantom, "scenarios": args.scenarios,
            "import_config": str(args.import_config) if ic else "packaged dicom_import.toml",
            "evaluation_seed": cfg.seeds.evaluation,
            "stages": [{"stage": n, "status": s, "seconds": round(dt, 1)} for n, s, dt in timings],
            "total_seconds": round(time.perf_counter() - t_all, 1),
            "peak_memory_mb": round(max(peak_memory_mb(), peak_memory_mb(children=True)), 1),
            "targets_met": bool(table["met"].all()),
            "registration_error_itv": anatomy["registration_error"],
            "registration_quality": anatomy["registration_quality"],
            "motion_measured_cm": anatomy["motion_measured_cm"],
            "import_seconds": anatomy["import_seconds"],
            "spots_grid": {"imported": anatomy["n_spots"]},
            "ctv_d98_percent": d98}
    with atomic_output(results / "dicom_roundtrip.json") as fh:
        fh.write(json.dumps(info, indent=1))
    print("\nstage timings:")
    for name, status, dt in timings:
        print(f"  {name:<28s} {status:<28s} {dt:8.1f} s")
    with np.printoptions(suppress=True):
        print("\n" + table.to_string(index=False, float_format=lambda v: f"{v:.3f}"))
    print(f"\ntable {results / 'dicom_roundtrip.csv'}, record {results / 'dicom_roundtrip.json'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
