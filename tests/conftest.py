import contextlib
import fcntl
import os
import pickle
import sys
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("MPLBACKEND", "Agg")
sys.path.insert(0, str(Path(__file__).parent))


import pytest  # noqa: E402


@contextlib.contextmanager
def _built_once(tmp_path_factory, name: str):
    """A directory ``name`` made once per test run, whatever the number of pytest-xdist
    workers: ``(directory, done)``; the caller builds into it when ``done`` is False. Under
    xdist the workers share the run's base directory and take turns through a lock, so the
    second worker reads the first one's files instead of building the same bytes again (the
    tiny spot file and its plans are deterministic; they are read, never changed)."""
    base = tmp_path_factory.getbasetemp()
    if os.environ.get("PYTEST_XDIST_WORKER"):
        base = base.parent  # pytest-N/, shared by popen-gw0, popen-gw1, ... of this run
    folder = base / name
    with open(base / f"{name}.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        marker = folder / ".done"
        folder.mkdir(exist_ok=True)
        yield folder, marker.exists()
        marker.touch()


@pytest.fixture(scope="session")
def tiny_generated(tmp_path_factory):
    """``ipao generate --phantom tiny`` once per test run, with its picture: (path, report).
    Read it, do not change it (copy it first, as :func:`tiny_planned` does)."""
    from ipao.dose.generate import generate_phantom

    with _built_once(tmp_path_factory, "tiny_generated") as (out, done):
        if not done:
            made = generate_phantom("tiny", out, progress=False, figure_path=out / "phantom.png")
            (out / "report.pickle").write_bytes(pickle.dumps(made))
        return pickle.loads((out / "report.pickle").read_bytes())


@pytest.fixture(scope="session")
def tiny_planned(tmp_path_factory, tiny_generated):
    """data/tiny.h5 (a copy of :func:`tiny_generated`, alone in a temporary directory) with
    4DRO, IPO and IPRO plans (~20 s), made once per test run."""
    import shutil

    from ipao.core.config import load_experiment_config
    from ipao.optimize.run import optimize_file

    with _built_once(tmp_path_factory, "tiny_planned") as (folder, done):
        path = folder / "tiny.h5"
        if not done:
            shutil.copyfile(tiny_generated[0], path)
            optimize_file(path, "all", "study", load_experiment_config(), progress=False)
        return path
