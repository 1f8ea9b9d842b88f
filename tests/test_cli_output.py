"""What ipao prints (issue 26 §4): ``ipao --version``, and progress bars off a terminal."""

import io
import shutil

import pytest
from typer.testing import CliRunner

from ipao.cli.main import app
from ipao.core.progress import EVERY_S_ENV, progress_bar
from ipao.core.provenance import git_commit, ipao_version, provenance, source_fingerprint


def test_version_prints_the_version_and_the_source_hash_results_record():
    r = CliRunner().invoke(app, ["--version"])
    assert r.exit_code == 0, r.stderr
    (line,) = r.stdout.strip().splitlines()
    assert line == f"ipao {ipao_version()} source_hash={source_fingerprint()} git={git_commit()}"
    assert provenance()["source_hash"] in line  # what plan files and run records carry


class _Pipe(io.StringIO):
    def isatty(self):
        return False


def test_a_bar_off_a_terminal_writes_whole_lines_now_and_then(monkeypatch):
    """No carriage-return redraws: with a long interval, a line when the bar starts and one when
    it ends, however many updates; with no interval, a line per update; and a bar that does not
    stay on a terminal (leave=False) still ends with its last line in a log."""
    monkeypatch.setenv(EVERY_S_ENV, "3600")
    out = _Pipe()
    for _ in progress_bar(range(500), desc="IPAO replays", file=out):
        pass
    lines = out.getvalue().splitlines()
    assert "\r" not in out.getvalue()
    assert len(lines) == 2 and lines[-1].startswith("IPAO replays: 100% 500/500 [")
    monkeypatch.setenv(EVERY_S_ENV, "0")
    out = _Pipe()
    bar = progress_bar(total=4, desc="tiny 4DRO", unit="it", leave=False, file=out)
    for _ in range(4):
        bar.update(1)
    bar.close()
    lines = out.getvalue().splitlines()
    assert "\r" not in out.getvalue() and len(lines) >= 3, lines
    done = [int(ln.split()[3].split("/")[0]) for ln in lines]
    assert done[0] == 0 and done[-1] == 4 and done == sorted(done), lines
    monkeypatch.setenv(EVERY_S_ENV, "not a number")  # the default, not an exception
    out = _Pipe()
    with progress_bar(total=2, desc="x", file=out) as bar:
        bar.update(2)
    assert out.getvalue().splitlines()[-1].startswith("x: 100% 2/2 [")


def test_a_bar_on_a_terminal_stays_live(monkeypatch):
    class _Tty(io.StringIO):
        def isatty(self):
            return True

    out = _Tty()
    bar = progress_bar(total=3, desc="live", file=out, mininterval=0)
    bar.update(3)
    bar.close()
    assert "\r" in out.getvalue()


@pytest.fixture
def spot(tmp_path):
    from ipao.core.store import write_spot_data
    from synthetic import make_spot_data
    path = tmp_path / "syn.h5"
    write_spot_data(path, make_spot_data(n_fields=1, n_layers=3))
    return path


def test_a_command_piped_to_a_log_prints_plain_progress_lines(spot, tmp_path, monkeypatch):
    """``ipao optimize`` with stderr not a terminal (as in ``ipao bench > bench.log``): whole
    progress lines, not tqdm's carriage-return redraws."""
    monkeypatch.setenv(EVERY_S_ENV, "3600")
    r = CliRunner().invoke(app, ["optimize", str(spot), "-m", "4dro"])
    assert r.exit_code == 0, r.stderr
    assert "\r" not in r.stderr
    bar = [ln for ln in r.stderr.splitlines() if "4DRO" in ln]
    assert len(bar) == 2 and " 100% " in bar[-1], r.stderr
    shutil.rmtree(tmp_path / "syn.plans")
