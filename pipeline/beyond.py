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


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m ipao.beyond", description=__doc__.splitlines()[0])
    ap.add_argument("--phantoms", nargs="+", default=["P101", "P111", "P114"])
    ap.add_argument("--scenarios", type=int, default=200,
                    help="sampled scenarios per phantom and model (the first N of the evaluation seed)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--force", action="store_true", help="re-run every stage")
    ap.add_argument("--data", type=Path, default=None,
                    help="the spot-data files (default: $IPAO_DATA or ./data)")
    ap.add_argument("--results", type=Path, default=Path("results"),
                    help="results root; this writes <results>/beyond/ (default results/)")
    args = ap.parse_args(argv)
    if args.scenarios < 1 or args.workers < 1:
        print("error: --scenarios and --workers must be >= 1", file=sys.stderr)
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
    stages = plan_beyond_stages(args.phantoms, args.scenarios, args.workers, data, results)
    stamps = results / "beyond" / ".stamps"
    stamps.mkdir(parents=True, exist_ok=True)
    source = source_fingerprint()
    t_all = time.perf_counter()
    rc, timings = run_stages(stages, stamps, source, args.force)
    if rc != 0:
        return rc

    from .core.atomic import atomic_output, write_frame_atomic
    from .core.errors import IpaoError
    from .core.provenance import git_commit
    from .report.beyond import MODELS, beyond_figure, beyond_table

    cfg = load_experiment_config(data_file("experiment.toml"))
    try:
        table = beyond_table(results, cfg.prescription_gy, args.phantoms)
    except IpaoError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    out = results / "beyond"
    header = (f"ipao beyond phantoms={','.join(args.phantoms)} scenarios={args.scenarios} "
              f"seed={cfg.seeds.evaluation} git={git_commit()} models="
              + json.dumps({m.name: m.description for m in MODELS}))
    write_frame_atomic(out / "beyond.csv", table.round(4), header)
    beyond_figure(table, out / "beyond.png")
    total = time.perf_counter() - t_all
    info = {"command": "python -m ipao.beyond " + " ".join(argv if argv is not None else sys.argv[1:]),
            "git_commit": git_commit(), "finished_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            "stages": [{"stage": n, "status": s, "seconds": round(dt, 1)} for n, s, dt in timings],
            "total_seconds": round(total, 1)}
    with atomic_output(out / "run_info.json") as fh:
        fh.write(json.dumps(info, indent=1))
    print("\nstage timings:")
    for name, status, dt in timings:
        print(f"  {name:<44s} {status:<28s} {dt:8.1f} s")
    print(f"\ntable {out / 'beyond.csv'}, figure {out / 'beyond.png'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
