"""Guards of the sidecar-plan layout (issue 26 §1): plans live in ``X.plans/<method>.h5``, so

* ``ipao optimize`` only reads the spot file (a read-only one is fine) and treats ``X.plans`` as
  its output directory: read-only by its mode bits (as root too) or a file in its place is a
  one-line refusal before any work;
* every reader (evaluate, bench, report's figures) names a file in place of ``X.plans`` as the
  problem instead of reporting the plans missing;
* a Python warning (the report skipping a garbage DVH file) is one ``warning:`` line.
"""

import os
import shutil
import stat

import numpy as np
import pytest
from typer.testing import CliRunner

from ipao.cli.main import app
from ipao.core.atomic import check_output_path
from ipao.core.errors import IpaoError
from ipao.core.store import Plan, list_plans, read_plan, write_plan, write_spot_data
from synthetic import make_spot_data


@pytest.fixture(scope="module")
def spot(tmp_path_factory):
    """A small synthetic spot file with no plans."""
    path = tmp_path_factory.mktemp("sidecar") / "syn.h5"
    write_spot_data(path, make_spot_data(n_fields=1, n_layers=3))
    return path


def _copy(spot, dst):
    shutil.copyfile(spot, dst)
    return dst


def _ipao(*argv):
    r = CliRunner().invoke(app, [str(a) for a in argv])
    assert r.exception is None or isinstance(r.exception, SystemExit), repr(r.exception)
    return r


def _one_line_error(r, *texts):
    assert r.exit_code == 2, (r.exit_code, r.stdout[-300:], r.stderr[-300:])
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), r.stderr
    for t in texts:
        assert t in lines[0], lines[0]
    return lines[0]


def test_optimize_stores_the_plans_of_a_read_only_spot_file(spot, tmp_path):
    ro = _copy(spot, tmp_path / "ro.h5")
    ro.chmod(0o444)
    before = ro.read_bytes()
    r = _ipao("optimize", ro, "-m", "4dro", "--no-progress")
    assert r.exit_code == 0, r.stderr
    assert (tmp_path / "ro.plans" / "4dro.h5").is_file()
    assert read_plan(ro, "4dro").weights.size == make_spot_data(n_fields=1, n_layers=3).n_spots
    assert ro.read_bytes() == before and stat.S_IMODE(ro.stat().st_mode) == 0o444


def test_optimize_refuses_a_read_only_plans_directory_as_root_too(spot, tmp_path):
    """Mode bits r-x say "keep" even to root, whom os.access lets write; the refusal comes before
    any optimization and leaves the directory as it was."""
    f = _copy(spot, tmp_path / "rop.h5")
    d = tmp_path / "rop.plans"
    d.mkdir()
    d.chmod(0o555)
    try:
        r = _ipao("optimize", f, "-m", "ipo", "--no-progress")
        _one_line_error(r, "rop.plans", "read-only")
        assert r.stdout == ""  # no summary: refused before 4DRO and IPO ran
        assert list(d.iterdir()) == []
    finally:
        d.chmod(0o755)


def test_check_output_path_refuses_a_directory_with_no_write_bit(tmp_path):
    d = tmp_path / "keep"
    d.mkdir()
    d.chmod(0o555)
    try:
        with pytest.raises(IpaoError, match="read-only"):
            check_output_path(d / "table.csv")
        with pytest.raises(IpaoError, match="read-only"):  # a new folder inside it
            check_output_path(d / "new" / "table.csv")
    finally:
        d.chmod(0o755)
    assert check_output_path(d / "table.csv") == d / "table.csv"


@pytest.fixture
def plans_is_a_file(spot, tmp_path):
    """``X.h5`` (no plans) with a regular file named ``X.plans`` beside it."""
    x = _copy(spot, tmp_path / "X.h5")
    (tmp_path / "X.plans").write_text("my notes, not a directory\n")
    return x


def test_a_file_named_like_the_plans_directory_is_named_as_the_problem(plans_is_a_file):
    x = plans_is_a_file
    note = x.with_name("X.plans").read_bytes()
    for argv in (["evaluate", x, "-m", "4dro", "-n", "1", "-j", "1", "-q", "--out",
                  x.parent / "res"],
                 ["optimize", x, "-m", "ipo", "--no-progress"],
                 ["bench", x, "-o", x.parent / "bench.json"]):
        line = _one_line_error(_ipao(*argv), "X.plans", "is not a directory", "move")
        assert "no plan" not in line and "run `ipao optimize" not in line
    assert x.with_name("X.plans").read_bytes() == note
    assert not (x.parent / "res").exists() and not (x.parent / "bench.json").exists()
    with pytest.raises(IpaoError, match="is not a directory"):
        list_plans(x)


def test_readers_still_read_plans_in_a_read_only_plans_directory(spot, tmp_path):
    f = _copy(spot, tmp_path / "r.h5")
    n = make_spot_data(n_fields=1, n_layers=3).n_spots
    write_plan(f, Plan("4dro", np.full(n, 0.5)))
    d = tmp_path / "r.plans"
    d.chmod(0o555)
    try:
        assert list_plans(f) == ["4dro"]
        assert np.all(read_plan(f, "4dro").weights == 0.5)
    finally:
        d.chmod(0o755)


def test_report_prints_a_python_warning_as_one_line(spot, tmp_path):
    """A garbage DVH file: one ``warning:`` line (not the two-line UserWarning with the source
    path of the module that warned), and the report still finishes."""
    f = _copy(spot, tmp_path / "syn.h5")
    write_plan(f, Plan("4dro", np.full(make_spot_data(n_fields=1, n_layers=3).n_spots, 0.5)))
    res = tmp_path / "results"
    r = _ipao("evaluate", f, "-m", "4dro", "-n", "1", "-j", "1", "-q", "--out", res / "syn")
    assert r.exit_code == 0, r.stderr
    (res / "syn" / "dvh_study.h5").write_bytes(b"garbage, not HDF5\n" * 10)
    r = _ipao("report", res, "--spot-dir", tmp_path)
    assert r.exit_code == 0, r.stderr
    warned = [ln for ln in r.stderr.splitlines() if "dvh_study.h5" in ln]
    assert warned and all(ln.startswith("warning: ") for ln in warned), r.stderr
    assert "UserWarning" not in r.stderr and os.sep + "figures.py" not in r.stderr
    assert (res / "summary.csv").is_file()
