import os
import sys
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("MPLBACKEND", "Agg")
sys.path.insert(0, str(Path(__file__).parent))


import pytest  # noqa: E402


@pytest.fixture(scope="session")
def tiny_generated(tmp_path_factory):
    """``ipao generate --phantom tiny`` once per session, with its picture: (path, report).
    Read it, do not change it (copy it first, as :func:`tiny_planned` does)."""
    from ipao.dose.generate import generate_phantom

    out = tmp_path_factory.mktemp("tiny_generated")
    return generate_phantom("tiny", out, progress=False, figure_path=out / "phantom.png")


@pytest.fixture(scope="session")
def tiny_planned(tmp_path_factory, tiny_generated):
    """data/tiny.h5 (a copy of :func:`tiny_generated`, alone in a temporary directory) with
    4DRO, IPO and IPRO plans (~20 s)."""
    import shutil

    from ipao.core.config import load_experiment_config
    from ipao.optimize.run import optimize_file

    path = tmp_path_factory.mktemp("tiny") / "tiny.h5"
    shutil.copyfile(tiny_generated[0], path)
    optimize_file(path, "all", "study", load_experiment_config(), progress=False)
    return path
