"""Which registration: the import's set-ups against a phantom's exact deformation (issue 33).

    OPENBLAS_NUM_THREADS=1 python -m ipao.dicom.registration_compare PHANTOM
        [--phases 2,5,8] [--setups demons,sliding,bspline] [--out results/registration]
        [--dicom DIR] [--threads 1] [--bspline-iterations N]

The phantom (``data/phantoms/PHANTOM.toml``) is exported as DICOM
(:func:`ipao.dicom.export.export_phantom_dicom`, into a temporary folder deleted afterwards,
or ``--dicom``: a folder ``ipao export-dicom --phantom PHANTOM`` wrote) and read back as
``ipao import`` reads it (:func:`ipao.dicom.anatomy.prepare_imported_patient`, the phantom's
TOML as the patient TOML, the packaged import configuration). Then, for every set-up
(:data:`SETUPS`) and phase, the reference phase is registered to that phase
(:func:`ipao.dicom.registration.register_phases`, with the inverse consistency), and one row
records:

* the error of the forward field against the phantom's exact deformation
  (:func:`ipao.dicom.roundtrip.registration_error_mm`), mean and 95th percentile in mm, in each
  of :data:`REGIONS` (the phantom's reference-phase masks), with the tissue's true mean motion
  there;
* the inverse consistency inside the body (mean / p95 / max, mm), the residual and the
  Jacobian's range;
* the wall and CPU time of the forward registration alone (s) and SimpleITK's thread count.

Rows go to ``<out>/registration_compare.csv`` (rows of an earlier run into the same folder are
kept unless re-measured: the same phantom, phase and set-up), and ``<out>/summary.md`` is
re-written from all of them after every row (a stopped run keeps what it measured). When
``<out>/expectation.md`` exists (the expectation and the decision rule, written before the
runs) the summary quotes it first, and ``<out>/notes.md`` (the reading of the numbers and the
decision) after the tables; ``--summary-only`` re-writes the summary from the CSV and those
files without registering. docs/method.md §11.1, "Which registration".
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from ..core.errors import IpaoError

#: Set-up name -> the changes to the packaged ``[registration]`` table.
SETUPS = {"demons": {}, "sliding": {"sliding_lungs": True}, "bspline": {"method": "bspline"}}
#: Error regions (column stem -> description); masks from :func:`error_regions`.
REGIONS = {"itv": "ITV", "heart": "heart", "esophagus": "esophagus",
           "rlung": "right lung outside the ITV", "llung": "left lung outside the ITV",
           "body": "body outside the ROIs"}
CSV_NAME, SUMMARY_NAME = "registration_compare.csv", "summary.md"
EXPECTATION_NAME, NOTES_NAME = "expectation.md", "notes.md"
N_PHASES = 10


def parse_phases(text: str, reference_phase: int) -> list[int]:
    """``"2,5,8"`` -> [2, 5, 8]; each a phase 0..9 other than the reference phase."""
    out = []
    for part in text.split(","):
        try:
            s = int(part.strip())
        except ValueError:
            raise IpaoError(f"--phases: '{part.strip()}' is not a phase number (0-9)") from None
        if not 0 <= s < N_PHASES:
            raise IpaoError(f"--phases: phase {s} is not among 0-9")
        if s == reference_phase:
            raise IpaoError(f"--phases: phase {s} is the reference phase (nothing to register)")
        if s not in out:
            out.append(s)
    return out


def parse_setups(text: str) -> list[str]:
    """``"demons,sliding"`` -> ["demons", "sliding"]; each a key of :data:`SETUPS`."""
    out = [p.strip() for p in text.split(",") if p.strip()]
    bad = [p for p in out if p not in SETUPS]
    if bad or not out:
        what = ", ".join(repr(b) for b in bad) if bad else "none given"
        raise IpaoError(f"--setups: unknown set-up {what} (choose from {', '.join(SETUPS)})")
    return list(dict.fromkeys(out))


def setup_config(base, setup: str, bspline_iterations: int | None = None):
    """The :class:`~ipao.dicom.registration.RegistrationConfig` of ``setup``: ``base`` with
    the set-up's changes, the inverse consistency on and, for the B-spline, ``bspline_iterations``
    optimiser iterations on every level (None: ``base``'s)."""
    cfg = dataclasses.replace(base, inverse_consistency=True, **SETUPS[setup])
    if setup == "bspline" and bspline_iterations is not None:
        cfg = dataclasses.replace(cfg, iterations=(int(bspline_iterations),) * len(cfg.iterations))
    return cfg


def error_regions(phantom) -> dict[str, np.ndarray]:
    """Masks (phantom grid, reference phase) of :data:`REGIONS`: the ITV, heart, esophagus,
    each lung minus the ITV, and the body minus all of those."""
    m = phantom.roi_masks(phantom.reference_phase)
    itv = m["ITV"]
    rois = itv | m["heart"] | m["esophagus"] | m["right lung"] | m["left lung"]
    return {"itv": itv, "heart": m["heart"] & ~itv, "esophagus": m["esophagus"] & ~itv,
            "rlung": m["right lung"] & ~itv, "llung": m["left lung"] & ~itv,
            "body": m["body"] & ~rois}


def set_threads(n: int) -> int:
    """Set SimpleITK's global default number of threads; returns the number it then reports."""
    import SimpleITK as sitk
    sitk.ProcessObject.SetGlobalDefaultNumberOfThreads(int(n))
    return int(sitk.ProcessObject.GetGlobalDefaultNumberOfThreads())


def read_back(phantom_name: str, dicom_dir: Path):
    """The phantom, its import settings and its DICOM export read as ``ipao import`` reads it
    (an :class:`~ipao.dicom.anatomy.ImportedPatient` with its CT numbers, not registered)."""
    from ..core.config import load_phantom_config
    from ..model.phantom import build_phantom
    from .anatomy import prepare_imported_patient
    from .hu_calibration import load_calibration
    from .read import read_4dct
    from .spot_import import load_import_settings

    cfg = load_phantom_config(phantom_name)
    phantom = build_phantom(cfg)
    settings = load_import_settings(cfg.source)
    if settings.grid.reference_phase != phantom.reference_phase:
        settings = dataclasses.replace(settings, grid=dataclasses.replace(
            settings.grid, reference_phase=phantom.reference_phase))
    ct = read_4dct(dicom_dir, settings.phases)
    if tuple(ct.shape) != tuple(phantom.grid.shape):
        raise IpaoError(f"{dicom_dir}: {'x'.join(map(str, ct.shape))} voxels, not the "
                        f"{'x'.join(map(str, phantom.grid.shape))} of phantom {phantom_name}: "
                        "not its export")
    patient = prepare_imported_patient(settings.name, ct, load_calibration(), settings.synonyms,
                                       settings.grid)
    return phantom, settings, patient


def measure(phantom, patient, cfg, phase: int, regions: dict[str, np.ndarray]) -> dict:
    """One registration of the reference phase to ``phase`` with ``cfg`` and its numbers (one
    CSV row without the run's identity; module docstring). Lengths mm, times s."""
    from .registration import register_phases
    from .roundtrip import registration_error_mm

    grid = patient.grid
    forward, _, quality = register_phases(patient.hu, (grid.voxel_size_cm,) * 3, grid.origin_cm,
                                          patient.reference_phase, patient.masks["body"], cfg,
                                          rois=patient.masks, phases=[phase])
    q = next(q for q in quality if q.phase == phase)
    patient.forward_cm = forward
    row = {}
    for key, mask in regions.items():
        e = registration_error_mm(phantom, patient, mask=mask, phases=[phase])
        row[f"{key}_mean_mm"] = e["mean_mm"]
        row[f"{key}_p95_mm"] = e["p95_mm"]
        row[f"{key}_true_mean_mm"] = e["per_phase"][str(phase)]["true_mean_mm"]
        row[f"{key}_voxels"] = e["n_points"]
    row.update(ic_mean_mm=q.inverse_consistency_mean_mm, ic_p95_mm=q.inverse_consistency_p95_mm,
               ic_max_mm=q.inverse_consistency_max_mm,
               ic_p95_region=q.inverse_consistency_p95_region.strip("'"),
               residual_before_hu=q.residual_before_hu, residual_after_hu=q.residual_after_hu,
               jacobian_min=q.jacobian_min, jacobian_max=q.jacobian_max,
               forward_wall_s=q.forward_seconds, forward_cpu_s=q.forward_cpu_seconds,
               phase_wall_s=q.seconds)
    return row


def merge_rows(csv_path: Path, new):
    """The rows of ``csv_path`` (if any) with ``new`` (a DataFrame) replacing those of the same
    phantom, phase and set-up, sorted."""
    import pandas as pd

    key = ["phantom", "phase", "setup"]
    if csv_path.is_file():
        old = pd.read_csv(csv_path, comment="#")
        keep = ~old.set_index(key).index.isin(new.set_index(key).index)
        new = pd.concat([old[keep], new], ignore_index=True)
    order = {s: i for i, s in enumerate(SETUPS)}
    new = new.assign(_o=new["setup"].map(order)).sort_values(["phantom", "phase", "_o"])
    return new.drop(columns="_o").reset_index(drop=True)


def _cell(row, key: str) -> str:
    return f"{row[f'{key}_mean_mm']:.2f} / {row[f'{key}_p95_mm']:.2f}"


def summary_markdown(table, expectation: str | None = None, notes: str | None = None) -> str:
    """The summary file: the expectation (if given), a table per phantom and phase (error mean
    / p95 mm per region, inverse consistency mean / p95 / max, forward wall and CPU time), the
    notes on them (if given) and the runs (command, git commit, machine, threads)."""
    lines = ["# Which registration: set-ups against the phantom's exact deformation", "",
             "Made by `python -m ipao.dicom.registration_compare` (pipeline/dicom/"
             "registration_compare.py); rows in registration_compare.csv.", ""]
    if expectation:
        lines += ["## Expectation and rule (written before the runs)", "", expectation.strip(), ""]
    lines += ["## Measured", "",
              "Error of the forward field against the phantom's exact deformation, mean / p95 mm, "
              "per region of the phantom's reference phase (the tissue's true mean motion there "
              "above each table); inverse consistency inside the body, mean / p95 / max mm; "
              "smallest Jacobian determinant; wall and CPU time of one forward registration, "
              "on SimpleITK's thread count given.", ""]
    head = ("| set-up | " + " | ".join(REGIONS.values())
            + " | inverse consistency | det J min | forward wall / CPU s | threads |")
    for (ph, s), g in table.groupby(["phantom", "phase"], sort=False):
        r0 = g.iloc[0]
        motion = ", ".join(f"{REGIONS[k]} {r0[f'{k}_true_mean_mm']:.1f}" for k in REGIONS)
        lines += [f"### {ph}, phase {s}", "", f"True mean motion, mm: {motion}.", "", head,
                  "|" + "---|" * (len(REGIONS) + 5)]
        for _, r in g.iterrows():
            name = r["setup"] + (f" ({r['iterations_per_level']} it./level)"
                                 if r["setup"] == "bspline" else "")
            lines.append(f"| {name} | " + " | ".join(_cell(r, k) for k in REGIONS)
                         + f" | {r['ic_mean_mm']:.2f} / {r['ic_p95_mm']:.2f} / {r['ic_max_mm']:.1f}"
                         f" | {r['jacobian_min']:.3f} | {r['forward_wall_s']:.0f} / "
                         f"{r['forward_cpu_s']:.0f} | {int(r['sitk_threads'])} |")
        lines.append("")
    if notes:
        lines += ["## Reading and decision (written after the runs)", "", notes.strip(), ""]
    lines += ["## Runs", ""]
    cols = ["command", "git_commit", "machine", "finished_utc"]
    for _, r in table.drop_duplicates("command")[cols].iterrows():
        lines.append(f"- `{r['command']}` (git {r['git_commit']}; {r['machine']}; finished "
                     f"{r['finished_utc']})")
    return "\n".join(lines) + "\n"


def write_summary(out: Path, table) -> Path:
    """``<out>/summary.md`` from ``table`` and, if present, ``<out>/expectation.md`` and
    ``<out>/notes.md``."""
    from ..core.atomic import atomic_output

    texts = [f.read_text() if f.is_file() else None
             for f in (out / EXPECTATION_NAME, out / NOTES_NAME)]
    with atomic_output(out / SUMMARY_NAME) as fh:
        fh.write(summary_markdown(table, *texts))
    return out / SUMMARY_NAME


def compare_registrations(phantom_name: str, phases: list[int], setups: list[str], out: Path,
                          dicom_dir: Path | None = None, threads: int = 1,
                          bspline_iterations: int | None = None, command: str = "",
                          log=print):
    """Run the comparison (module docstring); returns the merged table (a DataFrame)."""
    import pandas as pd

    from ..bench import machine
    from ..core.atomic import write_frame_atomic
    from ..core.provenance import git_commit

    n_threads = set_threads(threads)
    out.mkdir(parents=True, exist_ok=True)
    tmp = None
    if dicom_dir is None:
        from ..core.config import config_hash, load_phantom_config
        from ..model.phantom import build_phantom
        from .export import export_phantom_dicom
        from .hu_calibration import load_calibration
        tmp = tempfile.TemporaryDirectory(prefix=f"ipao-regcmp-{phantom_name}-")
        dicom_dir = Path(tmp.name) / "dicom"
        cfg = load_phantom_config(phantom_name)
        log(export_phantom_dicom(build_phantom(cfg), dicom_dir, load_calibration(),
                                 identity=config_hash(cfg)).format_report())
    try:
        phantom, settings, patient = read_back(phantom_name, dicom_dir)
        regions = error_regions(phantom)
        mach = machine()
        ident = {"phantom": phantom_name, "command": command, "git_commit": git_commit(),
                 "machine": f"{mach['cpu']}, {mach['cores']} cores", "sitk_threads": n_threads}
        for setup in setups:
            cfg = setup_config(settings.registration, setup, bspline_iterations)
            for s in phases:
                log(f"{phantom_name} phase {s}: {setup} ...")
                row = measure(phantom, patient, cfg, s, regions)
                row = {**ident, "phase": s, "setup": setup,
                       "iterations_per_level": ",".join(map(str, cfg.iterations)), **row,
                       "finished_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
                if setup == "bspline":  # its optimiser runs max(iterations) on every level
                    row["iterations_per_level"] = str(max(cfg.iterations))
                log(f"  ITV {_cell(row, 'itv')} mm, heart {_cell(row, 'heart')}, esophagus "
                    f"{_cell(row, 'esophagus')}, inverse consistency {row['ic_mean_mm']:.2f} mm; "
                    f"forward {row['forward_wall_s']:.0f} s wall, {row['forward_cpu_s']:.0f} s CPU")
                table = merge_rows(out / CSV_NAME, pd.DataFrame([row]))
                write_frame_atomic(out / CSV_NAME, table,
                                   "ipao registration_compare; lengths mm, times s")
                write_summary(out, table)
    finally:
        if tmp is not None:
            tmp.cleanup()
    return table


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m ipao.dicom.registration_compare",
                                 description=__doc__.splitlines()[0])
    ap.add_argument("phantom", help="a phantom of data/phantoms (tiny, P101, ...)")
    ap.add_argument("--phases", default="5", help="phases to register, e.g. 2,5,8 (default 5)")
    ap.add_argument("--setups", default=",".join(SETUPS),
                    help=f"set-ups, from {', '.join(SETUPS)} (default all)")
    ap.add_argument("--out", type=Path, default=Path("results/registration"))
    ap.add_argument("--dicom", type=Path, default=None,
                    help="an existing export of the phantom (default: export into a temporary folder)")
    ap.add_argument("--threads", type=int, default=1, help="SimpleITK threads (default 1)")
    ap.add_argument("--bspline-iterations", type=int, default=None,
                    help="B-spline optimiser iterations on every level (default: the import's)")
    ap.add_argument("--summary-only", action="store_true",
                    help="re-write <out>/summary.md from its CSV (and notes) without registering")
    args = ap.parse_args(argv)
    if args.summary_only:
        import pandas as pd
        if not (args.out / CSV_NAME).is_file():
            print(f"error: {args.out / CSV_NAME}: no such file", file=sys.stderr)
            return 2
        print(write_summary(args.out, pd.read_csv(args.out / CSV_NAME, comment="#")))
        return 0
    from ..core.config import phantom_config_path
    try:
        phantom_config_path(args.phantom)
        setups = parse_setups(args.setups)
        from .anatomy import GridConfig
        phases = parse_phases(args.phases, reference_phase=GridConfig().reference_phase)
        if args.threads < 1:
            raise IpaoError("--threads must be >= 1")
        if args.bspline_iterations is not None and args.bspline_iterations < 1:
            raise IpaoError("--bspline-iterations must be >= 1")
        if args.dicom is not None and not args.dicom.is_dir():
            raise IpaoError(f"--dicom {args.dicom}: no such folder")
    except IpaoError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    command = "python -m ipao.dicom.registration_compare " + " ".join(
        argv if argv is not None else sys.argv[1:])
    try:
        compare_registrations(args.phantom, phases, setups, args.out, args.dicom, args.threads,
                              args.bspline_iterations, command.strip())
    except IpaoError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"table {args.out / CSV_NAME}, summary {args.out / SUMMARY_NAME}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
