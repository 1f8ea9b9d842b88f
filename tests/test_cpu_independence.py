"""Which CPU-dependent arithmetic reaches the plans (issue 26 §2; results/README.md, "CPU
dependence"). numpy's SIMD-dispatched loops must not: tiny's 4DRO, IPO and IPRO plans made with
every dispatched SIMD set above numpy's baseline disabled are bit-identical to the plans of the
default dispatch. (What does differ between CPU models is the kernel OpenBLAS picks for the
BLAS/LAPACK calls inside scipy's L-BFGS-B; it is documented there, not tested here.)"""

import os
import shutil
import subprocess
import sys

import numpy as np
import pytest

from ipao.core.store import read_plan


def _dispatched_sets_of_this_cpu() -> list[str]:
    from numpy._core._multiarray_umath import __cpu_dispatch__, __cpu_features__
    return [f for f in __cpu_dispatch__ if __cpu_features__.get(f)]


@pytest.mark.slow
def test_numpy_simd_dispatch_does_not_change_the_plans(tiny_planned, tmp_path):
    wide = _dispatched_sets_of_this_cpu()
    if not wide:
        pytest.skip("numpy dispatches nothing above its baseline on this CPU")
    spot = tmp_path / "tiny.h5"
    shutil.copyfile(tiny_planned, spot)
    env = {**os.environ, "NPY_DISABLE_CPU_FEATURES": " ".join(wide), "OPENBLAS_NUM_THREADS": "1"}
    probe = subprocess.run([sys.executable, "-c", "from numpy._core._multiarray_umath import "
                            "__cpu_features__ as f; import sys; sys.stdout.write(' '.join("
                            f"k for k in {wide!r} if f[k]))"],
                           env=env, capture_output=True, text=True, timeout=120)
    assert probe.returncode == 0 and probe.stdout == "", (probe.stdout, probe.stderr)
    r = subprocess.run([sys.executable, "-m", "ipao.cli.main", "optimize", str(spot), "-m", "all",
                        "--budget", "study", "--no-progress"],
                       env=env, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    for m in ("4dro", "ipo", "ipro"):
        a, b = read_plan(tiny_planned, m), read_plan(spot, m)
        assert np.array_equal(a.weights, b.weights), \
            (m, float(np.max(np.abs(a.weights - b.weights))))
