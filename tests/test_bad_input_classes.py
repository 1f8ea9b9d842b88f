"""Bad-input corpus, round two (issue 16): one block of cases per class of failure.

Every case runs the command in-process (typer's runner, so a traceback shows up as an
exception) and must end with exit status 2 and one ``error: ...`` line naming the problem,
leave the listed files as they were (content hash) and leave no temporary file behind. The
behaviours that should *succeed* (a 250-byte file name, writing through a symlink, keeping the
mode, cleaning a leftover, recomputing a damaged checkpoint) have their own tests below.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import stat
from pathlib import Path

import h5py
import numpy as np
import pandas as pd
import pytest
from typer.testing import CliRunner

from ipao.cli.main import app
from ipao.core.store import Plan, plan_file, read_plan, write_plan
from ipao.dose import default_beam_model_path
from synthetic import write_corpus_spot_file

EXPERIMENT = Path(__file__).resolve().parents[1] / "data" / "experiment.toml"
OBJECTIVE = '[[objectives]]\nroi = "CTV"\nkind = "min"\ndose_gy = 2.0\nweight = 1.0\n'


def run(argv) -> tuple[int, str, BaseException | None]:
    """Run ``ipao argv`` in this process: (exit status, stderr, unexpected exception)."""
    r = CliRunner().invoke(app, [str(a) for a in argv])
    exc = r.exception if r.exception is not None and not isinstance(r.exception, SystemExit) else None
    return r.exit_code, r.stderr, exc


def digest(path: Path) -> str | None:
    if not path.exists():
        return None
    if path.is_dir():
        return "dir"
    return hashlib.sha256(path.read_bytes()).hexdigest()


def problems_of(argv, needle: str, keep: list[Path], root: Path) -> list[str]:
    """Why a bad-input case fails the contract (empty list if it passes)."""
    before = {p: digest(p) for p in keep}
    status, err, exc = run(argv)
    out = []
    if exc is not None:
        out.append(f"traceback: {type(exc).__name__}: {exc}")
    lines = err.strip().splitlines()
    if status != 2:
        out.append(f"exit {status}")
    if not lines or not lines[-1].startswith("error: "):
        out.append(f"no 'error:' line: {err.strip()[-300:]!r}")
    elif len([x for x in lines if x.startswith("error: ")]) != 1 or len(lines) != 1:
        out.append(f"stderr is not one line: {err.strip()[-300:]!r}")
    elif needle not in lines[0]:
        out.append(f"message lacks {needle!r}: {lines[0]!r}")
    for p, h in before.items():
        if digest(p) != h:
            out.append(f"{p.name} changed")
    stray = [p for p in root.rglob("*.tmp")]
    if stray:
        out.append(f"temporary files left: {stray}")
    return out


def check_cases(cases, root: Path) -> None:
    failures = []
    for name, argv, needle, keep in cases:
        probs = problems_of(argv, needle, keep, root)
        if probs:
            failures.append(f"{name}: {'; '.join(probs)}")
    assert not failures, "\n".join(failures)


@pytest.fixture(scope="module")
def good(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("good2") / "syn.h5"
    write_corpus_spot_file(path)
    return path


@pytest.fixture(scope="module")
def evaluated(tmp_path_factory, good) -> Path:
    """A results directory (one phantom) with 4DRO and IPAO rows of 3 scenarios."""
    root = tmp_path_factory.mktemp("results2")
    status, err, exc = run(["evaluate", good, "-m", "4dro,ipao", "-n", "2", "-j", "1", "-q",
                            "-o", root / "synthetic"])
    assert exc is None and status == 0, err
    return root


def edited_copy(src: Path, dst: Path, edit) -> Path:
    shutil.copyfile(src, dst)
    with h5py.File(dst, "r+") as h5:
        edit(h5)
    return dst


def set_attr(obj_path: str, key: str, value):
    def edit(h5):
        h5[obj_path].attrs[key] = value
    return edit


def replace(key: str, value):
    """Replace the object at ``key`` (group or dataset) by a dataset holding ``value``."""
    def edit(h5):
        del h5[key]
        h5[key] = value
    return edit


# ---- class 1 and 2: output paths ---------------------------------------------------------------


def test_output_paths(good, tmp_path):
    my_toml = tmp_path / "my.toml"
    shutil.copyfile(Path(__file__).resolve().parents[1] / "data" / "phantoms" / "tiny.toml", my_toml)
    exp = tmp_path / "exp.toml"
    shutil.copyfile(EXPERIMENT, exp)
    bm = tmp_path / "bm.toml"
    shutil.copyfile(default_beam_model_path(), bm)
    b = tmp_path / "b.h5"
    shutil.copyfile(good, b)
    link_to_toml = tmp_path / "link.csv"
    link_to_toml.symlink_to(my_toml)
    hard = tmp_path / "hard.csv"
    os.link(exp, hard)
    a_dir = tmp_path / "adir"
    a_dir.mkdir()
    ro = tmp_path / "ro.csv"
    ro.write_text("keep me\n")
    ro.chmod(0o444)
    ro_h5 = tmp_path / "ro.h5"
    shutil.copyfile(good, ro_h5)
    ro_h5.chmod(0o444)
    # optimize only reads the spot file: what it must not write into is a read-only plans folder
    (tmp_path / "ro.plans").mkdir()
    (tmp_path / "ro.plans").chmod(0o555)
    a_file = tmp_path / "afile"
    a_file.write_text("x")
    ev_in_out = tmp_path / "evout"
    ev_in_out.mkdir()
    spot_named_like_output = ev_in_out / "cycles.csv"
    shutil.copyfile(good, spot_named_like_output)
    bad_names = {}
    for label, name in (("dotdot", "../x"), ("empty", ""), ("hidden", ".h"), ("slash", "a/b"),
                        ("tab", "a\tb"), ("backslash", "a\\b"), ("trailing space", "a "),
                        ("too long", "p" * 65)):
        p = tmp_path / f"name_{label}.toml"
        text = my_toml.read_text().replace('name = "tiny"', f"name = {json.dumps(name)}")
        p.write_text(text)
        bad_names[label] = p
    sc = ["scenarios", "-n", "1"]
    cases = [
        ("bench output is its spot file", ["bench", b, "-o", b], "is also an input", [b]),
        ("bench output is its config", ["bench", b, "-o", exp, "--config", exp], "is also an input", [exp]),
        ("scenarios output is the phantom TOML", [*sc, "-p", my_toml, "-o", my_toml], "is also an input", [my_toml]),
        ("scenarios output is the config", [*sc, "-p", "tiny", "--config", exp, "-o", exp], "is also an input", [exp]),
        ("scenarios output is a symlink to an input", [*sc, "-p", my_toml, "-o", link_to_toml], "is also an input", [my_toml]),
        ("scenarios output is a hard link of the config", [*sc, "-p", "tiny", "--config", exp, "-o", hard], "is also an input", [exp]),
        ("beam-model csv is the model", ["beam-model", "-e", "150", "--model", bm, "--csv", bm], "is also an input", [bm]),
        ("evaluate output file is the spot file", ["evaluate", spot_named_like_output, "-m", "4dro", "-n", "1",
                                                   "-o", ev_in_out], "is also an input", [spot_named_like_output]),
        ("scenarios -o directory", [*sc, "-p", "tiny", "-o", a_dir], "is a directory", []),
        ("beam-model --csv .", ["beam-model", "-e", "150", "--csv", "."], "must name a file", []),
        ("beam-model --csv directory", ["beam-model", "-e", "150", "--csv", a_dir], "is a directory", []),
        ("bench -o directory", ["bench", b, "-o", a_dir], "is a directory", [b]),
        ("report output is a directory", ["report", tmp_path / "res_dir_metrics"], "is a directory", []),
        ("name longer than 255 bytes", [*sc, "-p", "tiny", "-o", tmp_path / ("y" * 256 + ".csv")], "longer than 255", []),
        ("read-only output", [*sc, "-p", "tiny", "-o", ro], "read-only", [ro]),
        ("optimize into a read-only plans folder", ["optimize", ro_h5, "-m", "4dro"], "ro.plans: output directory is read-only", [ro_h5]),
        ("optimize a directory", ["optimize", a_dir], "is a directory", []),
        ("output below a file", [*sc, "-p", "tiny", "-o", a_file / "x.csv"], "cannot create output directory", [a_file]),
        ("generate --figures is a file", ["generate", "-p", "tiny", "--out", tmp_path / "gen", "--figures", a_file],
         "--figures must be a directory", [a_file]),
        ("generate --out is a file", ["generate", "-p", "tiny", "--out", a_file], "--out must be a directory", [a_file]),
        ("evaluate --out is a file", ["evaluate", good, "-m", "4dro", "-n", "1", "-o", a_file], "--out must be a directory", [a_file]),
    ]
    (tmp_path / "res_dir_metrics" / "metrics.csv").mkdir(parents=True)
    for label, p in bad_names.items():
        cases.append((f"phantom name {label}", [*sc, "-p", p, "-o", tmp_path / f"{label}.csv"],
                      "is not a valid phantom name", [p]))
        cases.append((f"generate phantom name {label}", ["generate", "-p", p, "--out", tmp_path / "gen2"],
                      "is not a valid phantom name", [p]))
    check_cases(cases, tmp_path)
    assert not (tmp_path / "gen").exists() and not (tmp_path / "gen2").exists()
    assert not (tmp_path.parent / "x.h5").exists()


def test_long_name_symlink_mode(good, tmp_path):
    """A legal 250-byte name works; a symlinked output replaces its target, not the link; a
    replaced file keeps its permission bits."""
    long_name = tmp_path / ("z" * 246 + ".csv")
    assert len(long_name.name) == 250
    status, err, exc = run(["scenarios", "-p", "tiny", "-n", "1", "-o", long_name])
    assert exc is None and status == 0, err
    assert long_name.read_text().startswith("# ipao scenarios")
    real = tmp_path / "real.csv"
    real.write_text("old\n")
    real.chmod(0o640)
    link = tmp_path / "link.csv"
    link.symlink_to(real)
    status, err, exc = run(["scenarios", "-p", "tiny", "-n", "1", "-o", link])
    assert exc is None and status == 0, err
    assert link.is_symlink() and os.readlink(link) == str(real)
    assert real.read_text().startswith("# ipao scenarios")
    assert stat.S_IMODE(real.stat().st_mode) == 0o640
    # a plan written through a symlink lands beside the real spot file
    spot = tmp_path / "spot.h5"
    shutil.copyfile(good, spot)
    spot.chmod(0o600)
    spot_link = tmp_path / "spot-link.h5"
    spot_link.symlink_to(spot)
    w = np.linspace(0.1, 1.0, read_plan(spot, "4dro").weights.size)
    write_plan(spot_link, Plan("ipo", w))
    assert spot_link.is_symlink() and plan_file(spot, "ipo").exists()
    np.testing.assert_array_equal(read_plan(spot, "ipo").weights, w)
    assert stat.S_IMODE(spot.stat().st_mode) == 0o600
    assert not list(tmp_path.glob(".*.tmp"))


def test_leftover_of_killed_write_is_removed(tmp_path):
    """A `.name.XXXXXXXX.tmp` whose writer died is removed by the next write of the target; one
    whose writer still holds its lock is left alone."""
    from ipao.core.atomic import _try_lock

    out = tmp_path / "s.csv"
    dead = tmp_path / ".s.csv.abcd1234.tmp"
    dead.write_text("half a file")
    live = tmp_path / ".s.csv.live5678.tmp"
    live.write_text("being written")
    other = tmp_path / ".t.csv.abcd1234.tmp"  # another target's: not ours to touch
    other.write_text("x")
    fd = os.open(live, os.O_RDWR)
    try:
        assert _try_lock(fd) is True
        status, err, exc = run(["scenarios", "-p", "tiny", "-n", "1", "-o", out])
        assert exc is None and status == 0, err
        assert "removed" in err and dead.name in err
        assert not dead.exists() and live.exists() and other.exists()
    finally:
        os.close(fd)
    status, err, exc = run(["scenarios", "-p", "tiny", "-n", "1", "-o", out])
    assert status == 0 and not live.exists() and other.exists()


def test_killed_writer_leaves_a_file_the_next_run_removes(tmp_path):
    """SIGKILL a process in the middle of an atomic write; the next write cleans up."""
    import signal
    import subprocess
    import sys
    import time

    target = tmp_path / "t.csv"
    code = ("import time, sys\nfrom ipao.core.atomic import atomic_output\n"
            f"with atomic_output({str(target)!r}) as fh:\n"
            "    fh.write('partial'); fh.flush(); print('writing', flush=True); time.sleep(60)\n")
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout.readline().strip() == "writing"
        tmps = list(tmp_path.glob(".t.csv.*.tmp"))
        assert len(tmps) == 1
        # while the writer lives, another write leaves its file alone
        from ipao.core.atomic import clean_leftovers
        assert clean_leftovers(target) == [] and tmps[0].exists()
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    time.sleep(0.05)
    assert tmps[0].exists() and not target.exists()
    status, err, exc = run(["scenarios", "-p", "tiny", "-n", "1", "-o", target])
    assert exc is None and status == 0, err
    assert not tmps[0].exists() and target.exists()


# ---- class 3: types inside HDF5 files -----------------------------------------------------------


def test_hdf5_types(good, tmp_path):
    n = read_plan(good, "4dro").weights.size
    edits = [
        ("string schema_version", lambda h5: h5.attrs.__setitem__("schema_version", "1"), "schema_version"),
        ("float schema_version", lambda h5: h5.attrs.__setitem__("schema_version", 1.5), "schema_version"),
        ("bytes format", lambda h5: h5.attrs.__setitem__("format", np.bytes_(b"\xff\xfe")), "not an ipao spot-data file"),
        ("array format", lambda h5: h5.attrs.__setitem__("format", [1, 2]), "not an ipao spot-data file"),
        ("string grid_shape", set_attr("geometry", "grid_shape", "10,10,10"), "grid_shape"),
        ("2-element grid_shape", set_attr("geometry", "grid_shape", [10, 10]), "grid_shape"),
        ("float grid_shape", set_attr("geometry", "grid_shape", [10.5, 1.0, 30.0]), "grid_shape"),
        ("huge grid_shape", set_attr("geometry", "grid_shape", [2**40, 2**40, 2**40]), "grid_shape"),
        ("string voxel_size_cm", set_attr("geometry", "voxel_size_cm", "0.3"), "voxel_size_cm"),
        ("complex voxel_size_cm", set_attr("geometry", "voxel_size_cm", 0.3 + 1j), "voxel_size_cm"),
        ("NaN voxel_size_cm", set_attr("geometry", "voxel_size_cm", np.nan), "voxel_size_cm"),
        ("array voxel_size_cm", set_attr("geometry", "voxel_size_cm", [0.3, 0.3]), "voxel_size_cm"),
        ("string origin", set_attr("geometry", "origin_cm", "0 0 0"), "origin_cm"),
        ("string n_phases", set_attr("motion", "n_phases", "10"), "n_phases"),
        ("bool n_phases", set_attr("motion", "n_phases", True), "n_phases"),
        ("huge n_phases", set_attr("motion", "n_phases", 10**15), "n_phases"),
        ("string reference_phase", set_attr("motion", "reference_phase", "0"), "reference_phase"),
        ("complex mean period", set_attr("motion", "mean_period_s", 3.7 + 0j), "mean_period_s"),
        ("inf mean period", set_attr("motion", "mean_period_s", np.inf), "mean_period_s"),
        ("string field angles", set_attr("spots", "field_angles_deg", "0"), "field_angles_deg"),
        ("empty attribute", set_attr("motion", "sd_period_s", h5py.Empty("f8")), "sd_period_s"),
        ("string matrix shape", set_attr("dose/phase_03", "shape", "300,36"), "shape"),
        ("name ../x", lambda h5: h5.attrs.__setitem__("name", "../x"), "not a valid phantom name"),
        ("name empty", lambda h5: h5.attrs.__setitem__("name", ""), "not a valid phantom name"),
        ("name number", lambda h5: h5.attrs.__setitem__("name", 3), "expected a string"),
        ("bytes voxel index", replace("voxels/index", np.array([b"a", b"b"])), "voxels/index"),
        ("complex volumes", replace("voxels/volume_cm3", np.ones(300, complex)), "volume_cm3"),
        ("string spot energies", replace("spots/energy_mev", np.array(["150"] * 36, dtype=h5py.string_dtype())), "energy_mev"),
        ("2-D spot field", replace("spots/field", np.zeros((6, 6), np.int32)), "spots/field"),
        ("float ROI rows", replace("rois/CTV", np.array([1.5, 2.5])), "rois/CTV"),
        ("complex dose data", lambda h5: (h5["dose/phase_00"].__delitem__("data"),
                                          h5["dose/phase_00"].create_dataset("data", data=np.ones(3, complex))), "phase_00/data"),
        ("float64 dose data", lambda h5: (lambda d: (h5["dose/phase_01"].__delitem__("data"),
                                                     h5["dose/phase_01"].create_dataset("data", data=d.astype(np.float64))))(
            h5["dose/phase_01/data"][()]), "float32"),
        ("/dose is a dataset", replace("dose", np.zeros(3)), "'/dose' is a dataset"),
        ("/rois is a dataset", replace("rois", np.zeros(3)), "'/rois' is a dataset"),
        ("/motion is a dataset", replace("motion", np.zeros(3)), "'/motion' is a dataset"),
        ("dose phase is a dataset", replace("dose/phase_05", np.zeros(3)), "'/dose/phase_05' is a dataset"),
        ("/spots/y_cm is a group", lambda h5: (h5["spots"].__delitem__("y_cm"), h5["spots"].create_group("y_cm")), "spots/y_cm' is a group"),
        ("/plans is a dataset", replace("plans", np.zeros(3)), "'/plans' is a dataset"),
        ("plan is a dataset", replace("plans/4dro", np.ones(n)), "'/plans/4dro' is a dataset"),
        ("complex weights", replace("plans/4dro/weights", np.full(n, 0.5 + 0.1j)), "weights"),
        ("string weights", replace("plans/4dro/weights", np.array(["0.5"] * n, dtype="S3")), "weights"),
        ("huge weights", replace("plans/4dro/weights", np.full(n, 1e300)), "weights outside"),
        ("negative weights", replace("plans/4dro/weights", np.full(n, -0.5)), "weights outside"),
        ("2-D weights", replace("plans/4dro/weights", np.full((n, 1), 0.5)), "weights"),
        ("array config_hash", set_attr("plans/4dro", "config_hash", [1, 2]), "config_hash"),
    ]
    cases = []
    for i, (name, edit, needle) in enumerate(edits):
        p = edited_copy(good, tmp_path / f"e{i:02d}.h5", edit)
        cases.append((name, ["evaluate", p, "-m", "4dro", "-n", "1", "-o", tmp_path / f"ev{i:02d}"],
                      needle, [p]))
    check_cases(cases, tmp_path)
    assert not list(tmp_path.glob("ev*/scenarios_*.csv"))


def test_hdf5_types_in_sidecar_plan_files(good, tmp_path):
    """The same typed reader guards the plan files beside the spot data (data/<stem>.plans/)."""
    n = read_plan(good, "4dro").weights.size
    edits = [
        ("complex weights", replace("plan/weights", np.full(n, 0.5 + 0.1j)), "weights"),
        ("string weights", replace("plan/weights", np.array(["0.5"] * n, dtype="S3")), "weights"),
        ("huge weights", replace("plan/weights", np.full(n, 1e300)), "weights outside"),
        ("plan is a dataset", replace("plan", np.ones(n)), "'/plan' is a dataset"),
        ("float spot set", lambda h5: h5["plan"].create_dataset("spots", data=np.array([0.5, 1.5])), "spots"),
        ("array config_hash", set_attr("plan", "config_hash", [1, 2]), "config_hash"),
    ]
    cases = []
    for i, (name, edit, needle) in enumerate(edits):
        spot = tmp_path / f"s{i:02d}.h5"
        shutil.copyfile(good, spot)
        write_plan(spot, Plan("4dro", np.full(n, 0.5), {"config_hash": "0", "budget": "study"}))
        with h5py.File(plan_file(spot, "4dro"), "r+") as h5:
            edit(h5)
        cases.append((name, ["evaluate", spot, "-m", "4dro", "-n", "1", "-o", tmp_path / f"ev{i:02d}"],
                      needle, [spot, plan_file(spot, "4dro")]))
    check_cases(cases, tmp_path)


# ---- class 4: values inside the old ranges that crashed or hung ----------------------------------


def test_values_the_code_cannot_compute(good, tmp_path):
    def toml(name, text):
        p = tmp_path / name
        p.write_text(OBJECTIVE + text)
        return p
    dvh = toml("dvh.toml", "[evaluation]\ndvh_step_gy = 1e-12\n")
    switch = toml("switch.toml", "[timing]\nenergy_switch_ms = 1e300\n")
    rate = toml("rate.toml", "[timing]\ndose_rate_b = 0.001\ndose_rate_c = 50.0\n")
    scan = toml("scan.toml", "[timing]\nscan_y_slope = 1e200\n")
    scen = toml("scen.toml", "[evaluation]\nscenarios = 1000000000\n")
    huge = tmp_path / "huge.h5"
    shutil.copyfile(good, huge)
    n = read_plan(good, "4dro").weights.size
    with h5py.File(huge, "r+") as h5:
        h5["plans/4dro/weights"][...] = np.full(n, 9000.0)  # legal weights, absurd delivery time
    slow = toml("slow.toml", "[timing]\ndose_rate_d = 100.0\n")  # legal: 0.1 s per MU
    sc = ["scenarios", "-p", "tiny", "-n", "1"]
    cases = [
        ("dvh_step_gy = 1e-12", [*sc, "--config", dvh, "-o", tmp_path / "a.csv"], "DVH points", [dvh]),
        ("energy_switch_ms = 1e300", [*sc, "--config", switch, "-o", tmp_path / "b.csv"], "energy_switch_ms", [switch]),
        ("dose rate 1/b^c huge", [*sc, "--config", rate, "-o", tmp_path / "c.csv"], "dose rate", [rate]),
        ("scan slope 1e200", [*sc, "--config", scan, "-o", tmp_path / "d.csv"], "scan_y_slope", [scan]),
        ("evaluation.scenarios 1e9", [*sc, "--config", scen, "-o", tmp_path / "e.csv"], "evaluation.scenarios", [scen]),
        ("beam-model --step 1e-300", ["beam-model", "-e", "150", "--step", "1e-300", "--csv", tmp_path / "f.csv"], "--step", []),
        ("beam-model --step nan", ["beam-model", "-e", "150", "--step", "nan"], "--step", []),
        ("scenarios --duration 1e9", ["scenarios", "-p", "tiny", "--duration", "1e9", "-o", tmp_path / "g.csv"], "--duration", []),
        ("scenarios --duration inf", ["scenarios", "-p", "tiny", "--duration", "inf", "-o", tmp_path / "h.csv"], "--duration", []),
        ("scenarios too many rows", ["scenarios", "-p", "tiny", "-n", "100000", "--fields", "50", "--duration", "3600",
                                     "-o", tmp_path / "i.csv"], "ask for fewer", []),
        ("evaluate -n 1e9", ["evaluate", good, "-m", "4dro", "-n", "1000000000", "-o", tmp_path / "ev1"], "--scenarios", []),
        ("plan takes hours to deliver", ["evaluate", huge, "-m", "4dro", "-n", "1", "--config", slow,
                                         "-o", tmp_path / "ev2"],
         "cannot be replayed", [huge]),
    ]
    check_cases(cases, tmp_path)
    for name in "abcdefghi":
        assert not (tmp_path / f"{name}.csv").exists()


# ---- class 5: damaged checkpoints and result files -----------------------------------------------


def test_damaged_checkpoints(good, tmp_path):
    out = tmp_path / "ev"
    args = ["evaluate", good, "-m", "4dro", "-n", "6", "-j", "1", "-q", "-o", out]
    status, err, exc = run(args)
    assert exc is None and status == 0, err
    reference = (out / "scenarios_study.csv").read_text().splitlines()[1:]
    parts = out / "parts-study"
    man = parts / "manifest.json"
    chunks = sorted(parts.glob("chunk_*.npz"))
    assert len(chunks) == 2
    # a truncated manifest: refused without --force, accepted (and rebuilt) with it
    man.write_text(man.read_text()[:20])
    assert not problems_of(args, "checkpoint manifest is damaged", [], tmp_path)
    status, err, exc = run([*args, "--force"])
    assert exc is None and status == 0, err
    # a directory where the manifest belongs
    man.unlink()
    man.mkdir()
    assert not problems_of(args, "checkpoint manifest is not a regular file", [], tmp_path)
    status, err, exc = run([*args, "--force"])
    assert exc is None and status == 0, err
    assert man.is_file()
    # damaged chunks are recomputed, never trusted: truncated, directory, foreign rows, NaN
    chunks[0].write_bytes(chunks[0].read_bytes()[:100])
    shutil.rmtree(chunks[1]) if chunks[1].is_dir() else chunks[1].unlink()
    chunks[1].mkdir()
    status, err, exc = run(args)
    assert exc is None and status == 0, err
    assert err.count("recomputing") == 2
    assert chunks[0].is_file() and chunks[1].is_file()
    with np.load(chunks[1]) as z:
        bad = {k: z[k] for k in z.files}
    bad["row_ctv_d98"] = bad["row_ctv_d98"].copy()
    bad["row_ctv_d98"][0] = np.nan
    np.savez(chunks[1], **bad)
    status, err, exc = run(args)
    assert status == 0 and "recomputing" in err and "ctv_d98" in err
    with np.load(chunks[0]) as z:
        foreign = {k: z[k] for k in z.files}
    foreign["row_scenario"] = foreign["row_scenario"] + 1
    np.savez(chunks[0], **foreign)
    status, err, exc = run(args)
    assert status == 0 and "scenario column" in err
    assert (out / "scenarios_study.csv").read_text().splitlines()[1:] == reference


def test_damaged_result_tables(evaluated, tmp_path):
    base = tmp_path / "base"
    shutil.copytree(evaluated, base)
    src = base / "synthetic"
    frame = pd.read_csv(src / "scenarios_study.csv", comment="#")
    layers = pd.read_csv(src / "layers_study.csv", comment="#")

    def variant(name, scen=None, lay=None, extra=None):
        root = tmp_path / name
        shutil.copytree(base, root)
        d = root / "synthetic"
        if scen is not None:
            (d / "scenarios_study.csv").write_text(scen if isinstance(scen, str) else scen.to_csv(index=False))
        if lay is not None:
            (d / "layers_study.csv").write_text(lay if isinstance(lay, str) else lay.to_csv(index=False))
        if extra:
            extra(root)
        return root

    def with_cell(col, value, row=1):
        f = frame.astype(object).copy()
        f.loc[row, col] = value
        return f

    def copy_phantom(root):
        shutil.copytree(root / "synthetic", root / "synthetic-copy")

    cases = [
        ("string in a metric", with_cell("ctv_d98", "abc"), None, None, "column 'ctv_d98'"),
        ("NaN metric", with_cell("ctv_d2", "nan"), None, None, "not finite"),
        ("empty metric cell", with_cell("lung_mean", ""), None, None, "column 'lung_mean'"),
        ("inf metric", with_cell("heart_d2", "inf"), None, None, "not finite"),
        ("negative dose", with_cell("ctv_mean", "-1.0"), None, None, "outside"),
        ("huge dose", with_cell("ctv_mean", "1e308"), None, None, "outside"),
        ("string scenario", with_cell("scenario", "first"), None, None, "column 'scenario'"),
        ("fractional scenario", with_cell("scenario", "1.5"), None, None, "integers >= -1"),
        ("scenario -7", with_cell("scenario", "-7"), None, None, "integers >= -1"),
        ("unknown method", with_cell("method", "magic"), None, None, "unknown method"),
        ("duplicated rows", pd.concat([frame, frame.iloc[2:4]]), None, None, "duplicated rows"),
        ("same phantom twice", None, None, copy_phantom, "duplicated rows"),
        ("empty table", "", None, None, "unreadable results table"),
        ("header only", ",".join(frame.columns) + "\n", None, None, "no rows"),
        ("empty layers", None, "", None, "layers_study.csv"),
        ("column-less layers", None, "\n\n", None, "layers_study.csv"),
        ("layers without rows", None, ",".join(layers.columns) + "\n", None, "no rows"),
        ("string in layers", None, layers.astype(object).assign(predicted_correct="x"), None, "predicted_correct"),
        ("fraction above 1", None, layers.assign(predicted_correct=2.0), None, "outside"),
        ("layers missing a column", None, layers.drop(columns="iterations"), None, "missing columns"),
    ]
    built = []
    for i, (name, scen, lay, extra, needle) in enumerate(cases):
        root = variant(f"v{i:02d}", scen, lay, extra)
        keep = sorted(p for p in root.rglob("*.csv"))
        built.append((name, ["report", root, "--no-figures"], needle, keep))
    check_cases(built, tmp_path)
    assert not list(tmp_path.glob("v*/metrics.csv"))
    status, err, exc = run(["report", base, "--no-figures"])  # the untouched copy still works
    assert exc is None and status == 0, err


# ---- class 7 and 8: duplicates and option forms --------------------------------------------------


def test_duplicate_methods_evaluated_once(good, tmp_path):
    out = tmp_path / "ev"
    status, err, exc = run(["evaluate", good, "-m", "4dro,4dro, 4DRO", "-n", "2", "-j", "1", "-q", "-o", out])
    assert exc is None and status == 0, err
    frame = pd.read_csv(out / "scenarios_study.csv", comment="#")
    assert len(frame) == 3 and not frame.duplicated(["method", "scenario"]).any()
    assert json.loads((out / "parts-study" / "manifest.json").read_text())["methods"] == ["4dro"]


def test_option_forms(good, tmp_path):
    def toml(name, text):
        p = tmp_path / name
        p.write_text(text)
        return p
    cases = [
        ("--scheduler notanaddress", ["evaluate", good, "-m", "4dro", "--scheduler", "notanaddress", "-o", tmp_path / "a"],
         "is not a scheduler address", []),
        ("--scheduler port 0", ["evaluate", good, "-m", "4dro", "--scheduler", "tcp://h:0", "-o", tmp_path / "b"],
         "is not a scheduler address", []),
        ("--scheduler port 99999", ["evaluate", good, "-m", "4dro", "--scheduler", "h:99999", "-o", tmp_path / "c"],
         "is not a scheduler address", []),
        ("--scheduler with path", ["evaluate", good, "-m", "4dro", "--scheduler", "tcp://h:1/x", "-o", tmp_path / "d"],
         "is not a scheduler address", []),
    ]
    for i, entries in enumerate(["1", '"CTV"', "[1, 2]", "true", '{roi = "CTV", kind = "min", dose_gy = 2.0, weight = 1.0}, 3']):
        p = toml(f"obj{i}.toml", f"objectives = [{entries}]\n")
        cases.append((f"objectives entry {entries}", ["scenarios", "-p", "tiny", "-n", "1", "--config", p,
                                                      "-o", tmp_path / f"o{i}.csv"], "expected a table", [p]))
    p = toml("objnot.toml", 'objectives = "CTV"\n')
    cases.append(("objectives a string", ["scenarios", "-p", "tiny", "--config", p, "-o", tmp_path / "on.csv"],
                  "expected an array of tables", [p]))
    check_cases(cases, tmp_path)
    assert not [p for p in tmp_path.iterdir() if p.suffix == ".csv" or p.is_dir()]
