"""``make reproduce``: the whole study, stage by stage, skipping stages whose inputs are unchanged.

    python -m ipao.reproduce [--quick] [--phantoms P101 P111 P114] [--workers 2]

Stages: generate -> optimize -> evaluate (study predictor) -> report; with
``--predictor-ablations`` (``make ablations``) also IPAO with other predictors on the same 500
scenarios, and with ``--ablations`` the other IPAO variants. Each stage runs as an ``ipao``
sub-process; a stage is skipped when a stamp file records the same fingerprint of its inputs
(configuration files, input data files, the command line and the ipao source).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import re
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from .core.config import data_file, output_data_dir, phantom_config_path
from .core.errors import IpaoError
from .core.provenance import source_fingerprint


@dataclass
class Stage:
    name: str
    module: str  # the ipao command (ipao.cli.<module>) the stage runs
    argv: list[str]
    inputs: list[Path] = field(default_factory=list)
    outputs: list[Path] = field(default_factory=list)
    action: Callable[[], None] | None = None  # done in this process instead of ``ipao argv``
    always: bool = False  # run even when its fingerprint is unchanged (its inputs are folders)
    after_any: bool = False  # run when a stage before it ran now (they write its input folders)


#: Ablations on the spot data or the plans rather than on IPAO's controller (issue 15): each is
#: a study run of IPRO and IPAO of its own, on the same scenarios, in
#: ``<results>/ablations/<phantom>-<suffix>/``. ``motion``: the phantom regenerated with its
#: breathing motion scaled (interplay strength); ``config``: one setting of the experiment
#: configuration changed (written to ``<results>/ablations/configs/<name>.toml``), the spot
#: file shared through a hard link so that its plans are its own; ``texture``: the phantom
#: regenerated with a random lung density texture of that relative sd (Bragg-peak spread in
#: lung, docs/method.md §2.3).
DATA_ABLATIONS: dict[str, dict] = {
    "motion-0.5": {"motion": 0.5},
    "motion-1.5": {"motion": 1.5},
    "lung-texture-0.3": {"texture": 0.3},
    "filtering-off": {"config": ("filtering", "enabled", "false")},
    "objective-sum": {"config": (None, "objective_normalization", '"sum"')},
}


#: IPAO's predictor ablations: IPAO with a perfect and with an adaptive-period prediction on the
#: study's own scenarios (all 500; 20 with ``--quick``), so that the predictor's share of IPAO's
#: result is measured at the study's precision. ``make ablations`` runs them
#: (``--predictor-ablations``); ``make reproduce`` does not: they take longer than the study.
PREDICTOR_ABLATIONS = ("oracle", "adaptive-period")


def resolve_ablations(spec: str, known: list[str],
                      predictor_ablations: tuple[str, ...] = ()) -> list[str]:
    """The IPAO variants ``--ablations spec`` names: a comma-separated list, or ``all``: every
    variant of ``known`` (data/ablations.toml) that this run does not already run on all the
    study's scenarios as one of its ``predictor_ablations`` (predictor variants included), and
    that is not a named method (:data:`ipao.core.config.NAMED_IPAO_METHODS`)."""
    if spec.strip() == "all":
        from .core.config import NAMED_IPAO_METHODS
        return [n for n in known if n not in predictor_ablations and n not in NAMED_IPAO_METHODS]
    return [n for n in (t.strip() for t in spec.split(",")) if n]


def _file_fingerprint(p: Path) -> str:
    if not p.exists():
        return f"{p}:missing"
    if p.is_dir():
        return f"{p}:dir"
    st = p.stat()
    if st.st_size < 5_000_000:
        return f"{p}:{hashlib.sha256(p.read_bytes()).hexdigest()}"
    return f"{p}:{st.st_size}:{st.st_mtime_ns}"


def fingerprint(stage: Stage, source: str) -> str:
    h = hashlib.sha256()
    h.update(json.dumps(stage.argv).encode())
    h.update(source.encode())
    for p in stage.inputs:
        h.update(_file_fingerprint(p).encode())
    return h.hexdigest()


def plan_stages(phantoms: list[str], quick: bool, workers: int, data: Path, results: Path,
                ablations: list[str] | None = None, ablation_scenarios: int = 200,
                data_ablations: list[str] | None = None, study: bool = True,
                predictor_ablations: tuple[str, ...] = ()) -> list[Stage]:
    """The study's stages (generate, optimize, evaluate, report); IPAO as each of
    ``predictor_ablations`` (e.g. :data:`PREDICTOR_ABLATIONS`) on all the study's scenarios;
    with ``ablations`` (names in data/ablations.toml) the IPAO ablation runs on the first
    ``ablation_scenarios`` scenarios; ``data_ablations`` (names in :data:`DATA_ABLATIONS`) add
    runs on changed spot data or plans. ``study=False``: the ablations (and the report) only, on
    a study run that exists. A variant named in both ``predictor_ablations`` and ``ablations``
    runs once, on all the study's scenarios.
    """
    exp = data_file("experiment.toml")
    stages: list[Stage] = []
    scen = ["--scenarios", "20"] if quick else []
    budget = ["--budget", "study"]
    for ph in phantoms:
        h5 = data / f"{ph}.h5"
        cfg = phantom_config_path(ph)
        if study:
            stages.append(Stage(f"generate {ph}", "generate",
                                ["generate", "--phantom", ph, "--out", str(data), "--figures",
                                 str(results), "--quiet"],
                                [cfg, data_file("beam_model.toml")], [h5]))
            stages.append(Stage(f"optimize {ph}", "optimize",
                                ["optimize", str(h5), "--method", "all", *budget, "--config",
                                 str(exp), "--no-progress"],
                                [h5, exp], plan_files(h5)))
            stages.append(Stage(f"evaluate {ph} (study)", "evaluate",
                                ["evaluate", str(h5), "--methods", "4dro,ipo,ipro,ipao",
                                 "--predictor", "study", "--workers", str(workers), "--out",
                                 str(results / ph), "--force", *scen],
                                [h5, exp, *plan_files(h5)], [results / ph]))
        # the configured 500 scenarios (20 with --quick), as the study's own evaluate
        stages.extend(_ablation_stages(ph, h5, exp, workers, results,
                                       list(predictor_ablations), 20 if quick else None))
        extra = [n for n in ablations or [] if n not in predictor_ablations]
        stages.extend(_ablation_stages(ph, h5, exp, workers, results, extra,
                                       20 if quick else ablation_scenarios))
        stages.extend(_data_ablation_stages(ph, h5, exp, workers, data, results,
                                            data_ablations or [],
                                            20 if quick else ablation_scenarios))
    # its input folders have no fingerprint: after ablations alone the report must run, and in
    # any run after a stage that ran (an ablation added to a finished study updates the tables)
    stages.append(Stage("report", "report", ["report", str(results), "--spot-dir", str(data)],
                        [results / ph for ph in phantoms], [results], always=not study,
                        after_any=True))
    return stages


def plan_files(h5: Path, methods: tuple[str, ...] = ("4dro", "ipo", "ipro")) -> list[Path]:
    """The sidecar plan files of spot file ``h5``: what an optimize stage writes (the spot file
    itself is only read) and what the stages that evaluate plans read."""
    from .core.store import plan_file
    return [plan_file(h5, m) for m in methods]


def _ablation_stages(ph: str, h5: Path, exp: Path, workers: int, results: Path, names: list[str],
                     n_scenarios: int | None) -> list[Stage]:
    """Every named IPAO variant on phantom ``ph``; 'study' is the study run's own IPAO rows.
    ``n_scenarios``: the first N of the study's scenarios; None: all of them (as configured)."""
    from .core.config import load_ablations

    variants = load_ablations()
    abl = data_file("ablations.toml")
    out = results / "ablations" / ph
    stages = []
    if any(variants[n].start_plan == "4dro-converge" for n in names):
        stages.append(Stage(f"optimize {ph} (4dro converged)", "optimize",
                            ["optimize", str(h5), "--method", "4dro", "--budget", "converge",
                             "--store-as", "4dro-converge", "--config", str(exp), "--no-progress"],
                            [h5, exp], plan_files(h5, ("4dro-converge",))))
    for name in names:
        if name == "study":
            continue
        stages.append(Stage(f"ablation {ph} ({name})", "evaluate",
                            ["evaluate", str(h5), "--ablation", name,
                             *([] if n_scenarios is None else ["--scenarios", str(n_scenarios)]),
                             "--workers", str(workers), "--out", str(out), "--force"],
                            [h5, exp, abl, *plan_files(h5, tuple(dict.fromkeys(
                                ("4dro", "ipo", "ipro", variants[name].start_plan))))],
                            [out]))
    return stages


def _data_ablation_stages(ph: str, h5: Path, exp: Path, workers: int, data: Path, results: Path,
                          names: list[str], n_scenarios: int) -> list[Stage]:
    """Per name of :data:`DATA_ABLATIONS`: make the spot file, optimize all plans, and evaluate
    IPRO and IPAO (study predictor) on the first ``n_scenarios`` scenarios."""
    stages = []
    for name in names:
        spec = DATA_ABLATIONS[name]
        cfg_in = exp
        if "motion" in spec or "texture" in spec:
            from .dose.generate import stem_suffix
            f, sd = spec.get("motion", 1.0), spec.get("texture")
            folder = f"{ph}{stem_suffix(f, sd)}"
            target = data / f"{folder}.h5"
            option = (["--motion-scale", f"{f:g}"] if "motion" in spec
                      else ["--lung-texture", f"{sd:g}"])
            stages.append(Stage(f"generate {folder}", "generate",
                                ["generate", "--phantom", ph, *option, "--out",
                                 str(data), "--figures", str(results / "ablations"), "--quiet"],
                                [phantom_config_path(ph), data_file("beam_model.toml")], [target]))
        else:
            folder = f"{ph}-{name}"
            target = data / f"{folder}.h5"
            cfg_in = results / "ablations" / "configs" / f"{name}.toml"
            stages.append(Stage(f"prepare {folder}", "prepare", [f"(link {h5.name}, write "
                                                                  f"{cfg_in.name})"],
                                [h5, exp], [target, cfg_in],
                                action=_prepare_config_variant(h5, target, exp, cfg_in,
                                                               spec["config"])))
        out = results / "ablations" / folder
        stages.append(Stage(f"optimize {folder}", "optimize",
                            ["optimize", str(target), "--method", "all", "--budget", "study",
                             "--config", str(cfg_in), "--no-progress"], [target, cfg_in],
                            plan_files(target)))
        stages.append(Stage(f"ablation {folder}", "evaluate",
                            ["evaluate", str(target), "--methods", "ipro,ipao", "--predictor",
                             "study", "--scenarios", str(n_scenarios), "--config", str(cfg_in),
                             "--workers", str(workers), "--out", str(out), "--force"],
                            [target, cfg_in, *plan_files(target)], [out]))
    return stages


def _prepare_config_variant(h5: Path, target: Path, exp: Path, cfg_out: Path,
                            change: tuple[str | None, str, str]) -> Callable[[], None]:
    """The action of a configuration ablation: ``target`` a hard link of ``h5`` (the same
    bytes, its own plans directory) and ``cfg_out`` the experiment TOML with one value changed."""
    def run() -> None:
        from .core.atomic import atomic_output
        from .core.config import load_experiment_config
        text = set_toml_value(exp.read_text(), *change)
        cfg_out.parent.mkdir(parents=True, exist_ok=True)
        with atomic_output(cfg_out) as fh:
            fh.write(text)
        load_experiment_config(cfg_out)  # the changed file must still be a valid configuration
        if target.exists() and not os.path.samefile(target, h5):
            target.unlink()  # a link to an older version of the spot file
        if not target.exists():
            os.link(h5, target)
    return run


def set_toml_value(text: str, table: str | None, key: str, value: str) -> str:
    """``text`` (a TOML document) with ``key = value`` in ``[table]`` (``None``: the top level).

    Only the value is replaced, so comments and layout stay. Raises ``ValueError`` unless the
    key occurs exactly once in that table."""
    lines = text.splitlines(keepends=True)
    current: str | None = None
    hits = []
    for i, line in enumerate(lines):
        head = re.match(r"\s*\[+\s*([^\]]+?)\s*\]+", line)
        if head:
            current = head.group(1)
            continue
        if current == table and re.match(rf"\s*{re.escape(key)}\s*=", line):
            hits.append(i)
    if len(hits) != 1:
        raise ValueError(f"{key!r} occurs {len(hits)} times in table {table or 'top level'!r}")
    i = hits[0]
    m = re.match(rf"(\s*{re.escape(key)}\s*=\s*)(\"[^\"]*\"|[^#\s]+)(.*)", lines[i], re.S)
    if m is None:
        raise ValueError(f"cannot parse the value of {key!r}")
    lines[i] = m.group(1) + value + m.group(3)
    return "".join(lines)


# ---- progress --------------------------------------------------------------------------------

_BAR = re.compile(r"(\d+)/(\d+) \[")
PROGRESS_EVERY_S = 60.0


def speed_probe_gbs() -> float:
    """This machine's read bandwidth (GB/s, best of 3 sums over 100 MB): the study is bound by
    passes over the dose-influence matrices, so stage times scale with it."""
    import numpy as np
    a = np.ones(25_000_000, dtype=np.float32)
    best = np.inf
    for _ in range(3):
        t = time.perf_counter()
        float(a.sum())
        best = min(best, time.perf_counter() - t)
    return a.nbytes / best / 1e9


def expected_seconds(results: Path, stages: list[Stage], probe_gbs: float) -> dict[str, float]:
    """Expected wall time per stage: the stage's time in the last recorded run that ran it
    (``run_info.json`` of the study, else ``ablations/run_info.json``), scaled by that run's
    speed probe against this machine's (unscaled when it recorded none). A stage no record ran
    has no entry."""
    runs = []
    for record in (results / "ablations" / "run_info.json", results / "run_info.json"):
        try:
            info = json.loads(record.read_text())
        except (OSError, ValueError):
            continue
        if isinstance(info, dict):
            runs.extend(info.get("runs", [info]))
    past: dict[str, float] = {}
    for info in runs:  # the ablation runs in order, then the study run: the study's times win
        if not isinstance(info, dict):
            continue
        scale = float(info.get("speed_probe_gbs", probe_gbs)) / probe_gbs
        # a record may hold stages run by hand (no time, or another status): no estimate
        past.update({r["stage"]: float(r["seconds"]) * scale for r in info.get("stages", [])
                     if isinstance(r, dict) and r.get("status") == "ran"
                     and isinstance(r.get("seconds"), int | float)})
    return {st.name: past[st.name] for st in stages if st.name in past}


def _fmt_s(sec: float) -> str:
    sec = max(0.0, float(sec))
    return f"{sec / 60:.0f} min" if sec >= 90 else f"{sec:.0f} s"


class _Relay:
    """Reads a stage's stderr: tqdm status updates (carriage returns) are kept as the latest
    ``done/total``, everything else is passed on line by line."""

    def __init__(self, stream):
        self.done: int | None = None
        self.total: int | None = None
        self._stream = stream
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self):
        buf = b""
        while True:
            chunk = self._stream.read1(4096) if hasattr(self._stream, "read1") \
                else self._stream.read(4096)
            if not chunk:
                break
            buf += chunk
            *lines, buf = re.split(rb"[\r\n]", buf)
            for raw in lines:
                self._line(raw.decode(errors="replace"))
        if buf:
            self._line(buf.decode(errors="replace"))

    def _line(self, line: str):
        m = _BAR.search(line)
        if m:
            self.done, self.total = int(m.group(1)), int(m.group(2))
        elif line.strip():
            print(line, file=sys.stderr, flush=True)

    def join(self):
        self._thread.join(timeout=5)


def run_stage(cmd: list[str], label: str, stage_expected: float | None, rest_expected: float,
              tty: bool, every_s: float = PROGRESS_EVERY_S) -> int:
    """Run one stage. On a terminal the stage's own live bar is shown; otherwise a line every
    ``every_s`` seconds: stage k of N, scenarios done of the total, ETA of the stage and of the
    whole run (``rest_expected``: the expected time of the stages after this one)."""
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1"}
    if tty:
        return subprocess.call(cmd, env=env)
    # the stage's bars, off a terminal, write a line per refresh: often, for a fresh ETA here
    env.setdefault("IPAO_PROGRESS_EVERY_S", "2")
    proc = subprocess.Popen(cmd, env=env, stderr=subprocess.PIPE)
    relay = _Relay(proc.stderr)
    t0 = time.perf_counter()
    while True:
        try:
            rc = proc.wait(timeout=every_s)
            break
        except subprocess.TimeoutExpired:
            el = time.perf_counter() - t0
            msg = f"   {label}: running {_fmt_s(el)}"
            if relay.done is not None and relay.total:
                msg += f", {relay.done}/{relay.total} scenarios"
                if relay.done > 0:
                    left = el * (relay.total - relay.done) / relay.done
                    msg += (f", stage ETA {_fmt_s(left)}, whole run ETA "
                            f"{_fmt_s(left + rest_expected)}")
            elif stage_expected is not None:
                left = max(stage_expected - el, 0.0)
                msg += (f" of about {_fmt_s(stage_expected)}, whole run ETA "
                        f"{_fmt_s(left + rest_expected)}")
            print(msg, flush=True)
    relay.join()
    return rc


def stamp_file(stamps: Path, st: Stage) -> Path:
    """The file in ``stamps`` that records the fingerprint stage ``st`` last succeeded with."""
    return stamps / (hashlib.sha1(st.name.encode()).hexdigest()[:12] + ".json")


def write_stamp(stamps: Path, st: Stage, source: str) -> None:
    """Record stage ``st`` as done with its inputs as they are now (a later run skips it while
    they stay so and its outputs exist)."""
    stamp_file(stamps, st).write_text(json.dumps({"stage": st.name,
                                                  "fingerprint": fingerprint(st, source)}))


def run_stages(stages: list[Stage], stamps: Path, source: str, force: bool = False,
               expected: dict[str, float] | None = None) -> tuple[int, list[tuple[str, str, float]]]:
    """Run ``stages`` in order, skipping each whose stamp in ``stamps`` records the same
    fingerprint (its inputs, command line and ``source``) and whose outputs exist.

    ``expected``: expected seconds per stage name (progress lines and ETA). Returns the exit
    status of the first failing stage (0 when all succeed) and ``(stage, status, seconds)``
    per stage run or skipped so far. Shared by ``make reproduce`` and ``make beyond``.
    """
    expected = expected or {}
    ipao = [sys.executable, "-m", "ipao.cli.main"]
    tty = sys.stdout.isatty()
    timings: list[tuple[str, str, float]] = []
    ran_any = False
    for k, st in enumerate(stages, start=1):
        label = f"[stage {k}/{len(stages)}] {st.name}"
        rest = sum(expected.get(s2.name, 0.0) for s2 in stages[k:])
        stamp = stamp_file(stamps, st)
        fp = fingerprint(st, source)
        if not force and not st.always and not (st.after_any and ran_any) and stamp.exists() \
                and json.loads(stamp.read_text()).get("fingerprint") == fp \
                and all(p.exists() for p in st.outputs):
            timings.append((st.name, "skipped (inputs unchanged)", 0.0))
            print(f"== {label}: up to date, skipped", flush=True)
            continue
        eta = (f" (expected {_fmt_s(expected[st.name])}; whole run done in about "
               f"{_fmt_s(expected[st.name] + rest)})" if st.name in expected else "")
        what = " ".join(st.argv) if st.action is not None else "ipao " + " ".join(st.argv)
        print(f"== {label}: {what}{eta}", flush=True)
        t0 = time.perf_counter()
        if st.action is not None:
            try:
                st.action()
                rc = 0
            except (OSError, ValueError, IpaoError) as exc:
                print(f"error: {st.name}: {exc}", file=sys.stderr)
                rc = 2
        else:
            rc = run_stage(ipao + st.argv, label, expected.get(st.name), rest, tty)
        dt = time.perf_counter() - t0
        if rc != 0:
            print(f"== {st.name} failed (exit {rc}) after {dt:.1f} s", file=sys.stderr)
            return rc, timings
        # stamp after success only, with the inputs as they are now (outputs may be inputs later)
        write_stamp(stamps, st, source)
        timings.append((st.name, "ran", dt))
        ran_any = True
    return 0, timings


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m ipao.reproduce", description=__doc__.splitlines()[0])
    ap.add_argument("--phantoms", nargs="+", default=["P101", "P111", "P114"])
    ap.add_argument("--quick", action="store_true", help="tiny phantom, few scenarios")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--ablations", default="",
                    help="comma-separated IPAO ablations of data/ablations.toml to run after the "
                         "study, on --ablation-scenarios ('all': every one that "
                         "--predictor-ablations does not run already, predictor variants included)")
    ap.add_argument("--predictor-ablations", default="",
                    help="IPAO predictor ablations to run on all the study's scenarios (make "
                         "ablations: " + ",".join(PREDICTOR_ABLATIONS) + "; default none: "
                         "together they take longer than the study itself)")
    ap.add_argument("--ablation-scenarios", type=int, default=200,
                    help="scenarios of each ablation run (the first N of the evaluation seed's; "
                         "the study itself always uses the configured 500)")
    ap.add_argument("--data-ablations", default="",
                    help="comma-separated ablations on the spot data or plans ("
                         + ", ".join(DATA_ABLATIONS) + "; 'all' for every one; default none)")
    ap.add_argument("--ablations-only", action="store_true",
                    help="run only the ablations (and the report) on the study run that exists "
                         "in --data and --results, whatever code made it")
    ap.add_argument("--force", action="store_true", help="re-run every stage")
    ap.add_argument("--data", type=Path, default=None,
                    help="where spot-data files go (default: $IPAO_DATA or ./data)")
    ap.add_argument("--results", type=Path, default=None,
                    help="where results go (default results/, or results/quick with --quick)")
    args = ap.parse_args(argv)
    phantoms = ["tiny"] if args.quick else args.phantoms
    results = args.results or Path("results/quick" if args.quick else "results")
    stamps = results / ".stamps"
    from .core.config import load_ablations
    known = list(load_ablations())
    predictors = tuple(dict.fromkeys(n.strip() for n in args.predictor_ablations.split(",")
                                     if n.strip()))
    names = resolve_ablations(args.ablations, known, predictors)
    unknown = [n for n in (*names, *predictors) if n not in known]
    if unknown:
        print(f"error: unknown ablation(s) {', '.join(unknown)} (known: {', '.join(known)})",
              file=sys.stderr)
        return 2
    data_names = (list(DATA_ABLATIONS) if args.data_ablations == "all"
                  else [n for n in args.data_ablations.split(",") if n])
    unknown = [n for n in data_names if n not in DATA_ABLATIONS]
    if unknown:
        print(f"error: unknown data ablation(s) {', '.join(unknown)} "
              f"(known: {', '.join(DATA_ABLATIONS)})", file=sys.stderr)
        return 2
    stages = plan_stages(phantoms, args.quick, args.workers,
                         (args.data or output_data_dir()).resolve(), results.resolve(), names,
                         args.ablation_scenarios, data_names, study=not args.ablations_only,
                         predictor_ablations=predictors)
    if args.ablations_only:
        data_dir = (args.data or output_data_dir()).resolve()
        missing = [data_dir / f"{ph}.h5" for ph in phantoms
                   if not (data_dir / f"{ph}.h5").exists()]
        if not names and not data_names:
            print("error: --ablations-only needs --ablations or --data-ablations", file=sys.stderr)
            return 2
        if missing:
            print(f"error: --ablations-only: no spot file {missing[0]} (run the study first)",
                  file=sys.stderr)
            return 2
    stamps.mkdir(parents=True, exist_ok=True)
    source = source_fingerprint()
    probe = speed_probe_gbs()
    expected = expected_seconds(results, stages, probe)
    if expected:
        unknown = len(stages) - len(expected)
        print(f"== {len(stages)} stages; expected total about {_fmt_s(sum(expected.values()))} "
              f"(the recorded stage times scaled to this machine's measured speed, "
              f"{probe:.1f} GB/s; stages that are up to date are skipped"
              + (f"; {unknown} stage(s) never recorded are not counted" if unknown else "")
              + ")", flush=True)
    else:
        print(f"== {len(stages)} stages (no recorded run to estimate the time from)", flush=True)
    t_all = time.perf_counter()
    rc, timings = run_stages(stages, stamps, source, args.force, expected)
    if rc != 0:
        return rc
    total = time.perf_counter() - t_all
    print("\nstage timings:")
    for name, status, dt in timings:
        print(f"  {name:<34s} {status:<42s} {dt:8.1f} s")
    print(f"  {'total':<34s} {'':<42s} {total:8.1f} s")
    from .bench import machine, peak_memory_mb
    from .core.atomic import atomic_output
    from .core.provenance import git_commit
    info = {"command": "python -m ipao.reproduce " + " ".join(argv if argv is not None else sys.argv[1:]),
            "git_commit": git_commit(), "machine": machine(),
            "finished_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            "stages": [{"stage": n, "status": st, "seconds": round(dt, 1)} for n, st, dt in timings],
            "total_seconds": round(total, 1), "peak_memory_mb_children": peak_memory_mb(children=True),
            "speed_probe_gbs": round(probe, 2)}
    # the study's record (run_info.json) is that of the last run that ran a stage of the study;
    # a run that ran ablations (the predictor ones too) is also appended to
    # ablations/run_info.json (often run phantom by phantom: that record keeps every run)
    study_names = {st.name for st in plan_stages(phantoms, args.quick, args.workers, Path("."),
                                                 Path("."))} - {"report"}
    ran = {name for name, status, _ in timings if status == "ran"} - {"report"}
    records = []
    if not args.ablations_only and ran & study_names:
        # the study's stages only, so that its record gives the time of the study itself
        mine = [r for r in info["stages"] if r["stage"] in study_names | {"report"}]
        records.append((results / "run_info.json",
                        {**info, "stages": mine,
                         "total_seconds": round(sum(r["seconds"] for r in mine), 1)}))
    extra = ran if args.ablations_only else ran - study_names
    if extra:
        record = results / "ablations" / "run_info.json"
        try:
            old = json.loads(record.read_text())
        except (OSError, ValueError):
            old = {}
        runs = old.get("runs", [old] if old.get("command") else []) if isinstance(old, dict) else []
        records.append((record, {"runs": [*runs, info]}))
    for record, content in records:
        record.parent.mkdir(parents=True, exist_ok=True)
        with atomic_output(record) as fh:
            fh.write(json.dumps(content, indent=1))
    where = ", ".join(str(r) for r, _ in records) or "unchanged (no stage ran)"
    print(f"\ntables and figures: {results}/ (figures in {results}/figures/); run record {where}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
