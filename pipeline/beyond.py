"""``make beyond``: the study repeated under the motion and delivery-time models beyond it.

    python -m ipao.beyond [--phantoms P101 P111 P114] [--scenarios 200] [--workers 2]

Issue #17; docs/method.md §3.7 (irregular breathing, extra-amplitude anatomy), §5.1 (delivery-time
uncertainty), §8 (the adaptive predictor). Works on existing spot-data files with their stored
plans (``make reproduce`` makes them): every model of :data:`ipao.report.beyond.MODELS` is one
``ipao evaluate`` stage into ``<results>/beyond/<phantom>/`` on the first N scenarios of the
evaluation seed (skipped when its inputs are unchanged, as in :mod:`ipao.reproduce`); then
``<results>/beyond/beyond.csv`` and ``beyond.png``. A file generated with
``--extra-amplitudes`` gives the irregular models their extra phases.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from .core.config import data_file, load_experiment_config, output_data_dir
from .core.provenance import source_fingerprint
from .reproduce import Stage, plan_files, run_stages


def plan_beyond_stages(phantoms: list[str], n_scenarios: int, workers: int, data: Path,
                       results: Path, models=None) -> list[Stage]:
    """One ``ipao evaluate`` stage per phantom and model."""
    from .report.beyond import MODELS

    exp = data_file("experiment.toml")
    stages = []
    for ph in phantoms:
        h5 = data / f"{ph}.h5"
        out = results / "beyond" / ph
        for m in models or MODELS:
            argv = ["evaluate", str(h5), "--methods", ",".join(m.methods), "--predictor", m.predictor,
                    "--motion", m.motion, "--timing", m.timing, "--scenarios", str(n_scenarios),
                    "--workers", str(workers), "--out", str(out), "--force", "--config", str(exp)]
            if m.ipao_clock != "nominal":
                argv += ["--ipao-timing", m.ipao_clock]
            # the plans are inputs: a re-optimized plan re-runs the stage
            stages.append(Stage(f"beyond {ph} ({m.name})", "evaluate", argv,
                                [h5, exp, *plan_files(h5)], [out]))
    return stages


def plan_uncertainty_stages(phantoms: list[str], errors: str, n_scenarios: int, workers: int,
                            data: Path, results: Path, families=None) -> list[Stage]:
    """Setup and range errors (issue 36) per phantom: the perturbed dose of ``errors``, the
    ``4dro-robust`` plan, then one ``ipao evaluate --uncertainty nominal,<errors>`` per family
    of :data:`ipao.report.uncertainty.FAMILIES` into ``<results>/beyond/<phantom>/uncertainty/``
    (its own folder: its nominal run has N scenarios of its own)."""
    from .core.store import plan_file, uncertainty_file
    from .dose.uncertainty import scenario_list
    from .report.uncertainty import FAMILIES

    exp = data_file("experiment.toml")
    names = [e.name for e in scenario_list(errors)]
    argv_errors = ",".join(names)
    stages = []
    for ph in phantoms:
        h5 = data / f"{ph}.h5"
        side = [uncertainty_file(h5, n) for n in names]
        robust = plan_file(h5, "4dro-robust")
        out = results / "beyond" / ph / "uncertainty"
        stages.append(Stage(f"perturbed dose {ph}", "generate",
                            ["generate", "--extend", str(h5), "--uncertainty", argv_errors, "--quiet"],
                            [h5], side))
        stages.append(Stage(f"optimize {ph} (4dro-robust)", "optimize",
                            ["optimize", str(h5), "--method", "4dro-robust", "--robust-errors",
                             argv_errors, "--budget", "study", "--config", str(exp),
                             "--no-progress"], [h5, exp, *side], [robust]))
        for fam in families or FAMILIES:
            argv = ["evaluate", str(h5), "--uncertainty", "nominal," + argv_errors,
                    "--scenarios", str(n_scenarios), "--workers", str(workers), "--out", str(out),
                    "--force", "--quiet", "--config", str(exp)]
            if fam.tag == "study":
                argv += ["--methods", ",".join(fam.labels)]
            elif fam.tag.startswith("study-from-"):
                argv += ["--methods", "ipao", "--ipao-start", fam.tag[len("study-from-"):]]
            else:
                argv += ["--methods", f"ipao-{fam.tag}"]
            stages.append(Stage(f"uncertainty {ph} ({fam.tag})", "evaluate", argv,
                                [h5, exp, robust, *plan_files(h5), *side], [out]))
    return stages


def uncertainty_report(results: Path, phantoms: list[str], errors: str, n_scenarios: int) -> None:
    """``<results>/beyond/uncertainty.csv`` and ``uncertainty.png`` over the phantoms."""
    import pandas as pd

    from .core.atomic import write_frame_atomic
    from .core.provenance import git_commit
    from .dose.uncertainty import scenario_list
    from .report.uncertainty import uncertainty_figure, uncertainty_table

    cfg = load_experiment_config(data_file("experiment.toml"))
    scen = ["nominal"] + [e.name for e in scenario_list(errors)]
    parts = []
    for ph in phantoms:
        folder = results / "beyond" / ph / "uncertainty"
        # a phantom run on fewer error scenarios (disk: P114's are 5 GB each) is tabled on
        # those it has, and said so
        have = [s for s in scen if (folder / ("scenarios_study.csv" if s == "nominal" else
                                              f"scenarios_study-{s}.csv")).exists()]
        missing = [s for s in scen if s not in have]
        if missing:
            print(f"warning: {ph}: no uncertainty runs for {', '.join(missing)}; its table "
                  "rows are the others'", file=sys.stderr)
        parts.append(uncertainty_table(folder, ph, have or scen, cfg.prescription_gy))
    table = pd.concat(parts, ignore_index=True)
    out = results / "beyond"
    header = (f"ipao beyond uncertainty phantoms={','.join(phantoms)} errors={','.join(scen[1:])} "
              f"scenarios={n_scenarios} seed={cfg.seeds.evaluation} git={git_commit()}")
    write_frame_atomic(out / "uncertainty.csv", table.round(4), header)
    uncertainty_figure(table, out / "uncertainty.png")


def _write_run_info(path: Path, argv, timings, total_s: float) -> None:
    """The command, commit and every stage's status and seconds of a run, as JSON."""
    from .core.atomic import atomic_output
    from .core.provenance import git_commit

    info = {"command": "python -m ipao.beyond " + " ".join(argv if argv is not None else sys.argv[1:]),
            "git_commit": git_commit(), "finished_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            "stages": [{"stage": n, "status": s, "seconds": round(dt, 1)} for n, s, dt in timings],
            "total_seconds": round(total_s, 1)}
    with atomic_output(path) as fh:
        fh.write(json.dumps(info, indent=1))


def _drop_perturbed(h5: Path, errors: str) -> None:
    """Delete the sidecar files of ``errors`` for spot file ``h5`` (see ``--drop-perturbed``)."""
    from .core.store import uncertainty_file
    from .dose.uncertainty import scenario_list

    freed = 0
    for e in scenario_list(errors):
        f = uncertainty_file(h5, e.name)
        if f.is_file():
            freed += f.stat().st_size
            f.unlink()
    print(f"dropped the perturbed dose of {h5.name} ({freed / 1e9:.1f} GB)", flush=True)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m ipao.beyond", description=__doc__.splitlines()[0])
    ap.add_argument("--phantoms", nargs="+", default=["P101", "P111", "P114"])
    ap.add_argument("--scenarios", type=int, default=200,
                    help="sampled scenarios per phantom and model (the first N of the evaluation seed)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--force", action="store_true", help="re-run every stage")
    ap.add_argument("--uncertainty", default="lung",
                    help="setup / range error scenarios of the uncertainty runs (names or sets, as "
                         "ipao generate --uncertainty); 'none' skips them")
    ap.add_argument("--uncertainty-scenarios", type=int, default=50,
                    help="breathing scenarios per error scenario and method family")
    ap.add_argument("--drop-perturbed", action="store_true",
                    help="delete a phantom's perturbed dose once its uncertainty runs are done, "
                         "so that the disk holds one phantom's at a time (P114's lung set: 40 GB; "
                         "ipao generate --uncertainty makes it again, and a later run re-runs them)")
    ap.add_argument("--only-uncertainty", action="store_true",
                    help="run the uncertainty stages only (not the breathing models)")
    ap.add_argument("--data", type=Path, default=None,
                    help="the spot-data files (default: $IPAO_DATA or ./data)")
    ap.add_argument("--results", type=Path, default=Path("results"),
                    help="results root; this writes <results>/beyond/ (default results/)")
    args = ap.parse_args(argv)
    if args.scenarios < 1 or args.workers < 1 or args.uncertainty_scenarios < 1:
        print("error: --scenarios, --uncertainty-scenarios and --workers must be >= 1",
              file=sys.stderr)
        return 2
    with_errors = args.uncertainty.strip().lower() != "none"
    if with_errors:
        from .core.errors import ConfigError
        from .dose.uncertainty import scenario_list
        try:
            scenario_list(args.uncertainty)
        except ConfigError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
    data = (args.data or output_data_dir()).resolve()
    missing = [ph for ph in args.phantoms if not (data / f"{ph}.h5").is_file()]
    if missing:
        print(f"error: no spot data for {', '.join(missing)} in {data} (run `make reproduce` or "
              "`ipao generate` and `ipao optimize` first)", file=sys.stderr)
        return 2
    from .core.store import read_extra_dose

    for ph in args.phantoms:
        # without extra-amplitude phases the irregular models clip amplitudes above end-inhale
        # to phase 0 (docs/method.md §3.7): legitimate, but not what the published run used
        if not read_extra_dose(data / f"{ph}.h5", matrices=False)[0]:
            print(f"warning: {data / f'{ph}.h5'} has no extra-amplitude phases: the irregular "
                  "models clip amplitudes above end-inhale to phase 0 (add them with `ipao "
                  f"generate --phantom {ph} --extra-amplitudes 1.15,1.3 --extend "
                  f"{data / f'{ph}.h5'}`)", file=sys.stderr, flush=True)
    results = args.results.resolve()
    # (phantom, stages): the breathing models first, then one group per phantom's uncertainty
    # stages, so that --drop-perturbed can free a phantom's perturbed dose before the next one's
    # is computed
    groups = [(None, [] if args.only_uncertainty else plan_beyond_stages(
        args.phantoms, args.scenarios, args.workers, data, results))]
    if with_errors:
        groups += [(ph, plan_uncertainty_stages([ph], args.uncertainty, args.uncertainty_scenarios,
                                                args.workers, data, results)) for ph in args.phantoms]
    stamps = results / "beyond" / ".stamps"
    stamps.mkdir(parents=True, exist_ok=True)
    source = source_fingerprint()
    t_all = time.perf_counter()
    timings = []
    for phantom, group in groups:
        rc, done = run_stages(group, stamps, source, args.force)
        timings += done
        if rc != 0:
            return rc
        if phantom is not None and args.drop_perturbed:
            _drop_perturbed(data / f"{phantom}.h5", args.uncertainty)

    from .core.atomic import write_frame_atomic
    from .core.errors import IpaoError
    from .core.provenance import git_commit
    from .report.beyond import MODELS, beyond_figure, beyond_table

    cfg = load_experiment_config(data_file("experiment.toml"))
    out = results / "beyond"
    if with_errors:
        try:
            uncertainty_report(results, args.phantoms, args.uncertainty, args.uncertainty_scenarios)
        except IpaoError as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
        print(f"table {out / 'uncertainty.csv'}, figure {out / 'uncertainty.png'}")
    if args.only_uncertainty:
        _write_run_info(out / "uncertainty_run_info.json", argv, timings, time.perf_counter() - t_all)
        return 0
    try:
        table = beyond_table(results, cfg.prescription_gy, args.phantoms)
    except IpaoError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    header = (f"ipao beyond phantoms={','.join(args.phantoms)} scenarios={args.scenarios} "
              f"seed={cfg.seeds.evaluation} git={git_commit()} models="
              + json.dumps({m.name: m.description for m in MODELS}))
    write_frame_atomic(out / "beyond.csv", table.round(4), header)
    beyond_figure(table, out / "beyond.png")
    _write_run_info(out / "run_info.json", argv, timings, time.perf_counter() - t_all)
    print("\nstage timings:")
    for name, status, dt in timings:
        print(f"  {name:<44s} {status:<28s} {dt:8.1f} s")
    print(f"\ntable {out / 'beyond.csv'}, figure {out / 'beyond.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
