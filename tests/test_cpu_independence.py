"""Which CPU-dependent arithmetic reaches the plans (issue 26 §2; results/notes/cpu-dependence.md).
Tiny's 4DRO, IPO and IPRO plans are made with numpy's SIMD-dispatched loops switched off set by
set (``NPY_DISABLE_CPU_FEATURES``) and compared with each other:

* numpy's AVX2-level loops (``X86_V3``) must not reach the plans: with them off as well as the
  AVX-512 ones, the plans are bit-identical to the plans with only the AVX-512 ones off (on a CPU
  without AVX-512: to the default dispatch's).
* numpy's AVX-512 loops (``X86_V4``, ``AVX512_*``) do reach them: their exp, log and power round
  differently in the last bit (the soft maximum and the p-norm of ``optimize/problem.py``).
  Measured on an AVX-512 EPYC: 4DRO 5.1e-13 MU apart, IPO 0.37 MU, IPRO 0.52 MU; IPO and IPRO
  re-time the spots after every update, so a last-bit change that moves a spot across a phase
  boundary changes their problem. 4DRO, with fixed phases, must stay within rounding.

(The other source, the kernel OpenBLAS picks for the BLAS/LAPACK calls inside scipy's L-BFGS-B,
is documented in results/notes/cpu-dependence.md, not tested here.)"""

import os
import shutil
import subprocess
import sys

import numpy as np
import pytest

from ipao.core.store import read_plan

METHODS = ("4dro", "ipo", "ipro")


def _dispatched_sets_of_this_cpu() -> list[str]:
    from numpy._core._multiarray_umath import __cpu_dispatch__, __cpu_features__
    return [f for f in __cpu_dispatch__ if __cpu_features__.get(f)]


def _plans_without(sets: list[str], tiny_planned, path) -> dict[str, np.ndarray]:
    """Tiny's plans optimized in a fresh process with numpy's dispatched ``sets`` disabled."""
    if not sets:
        return {m: read_plan(tiny_planned, m).weights for m in METHODS}
    shutil.copyfile(tiny_planned, path)
    env = {**os.environ, "NPY_DISABLE_CPU_FEATURES": " ".join(sets), "OPENBLAS_NUM_THREADS": "1"}
    probe = subprocess.run([sys.executable, "-c", "from numpy._core._multiarray_umath import "
                            "__cpu_features__ as f; import sys; sys.stdout.write(' '.join("
                            f"k for k in {sets!r} if f[k]))"],
                           env=env, capture_output=True, text=True, timeout=120)
    assert probe.returncode == 0 and probe.stdout == "", (probe.stdout, probe.stderr)
    r = subprocess.run([sys.executable, "-m", "ipao.cli.main", "optimize", str(path), "-m", "all",
                        "--budget", "study", "--no-progress"],
                       env=env, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    return {m: read_plan(path, m).weights for m in METHODS}


@pytest.mark.slow
def test_numpy_simd_dispatch_reaches_the_plans_only_through_avx512(tiny_planned, tmp_path):
    wide = _dispatched_sets_of_this_cpu()
    if not wide:
        pytest.skip("numpy dispatches nothing above its baseline on this CPU")
    avx512 = [f for f in wide if f == "X86_V4" or f.startswith("AVX512")]
    without_avx512 = _plans_without(avx512, tiny_planned, tmp_path / "no_avx512.h5")
    without_any = _plans_without(wide, tiny_planned, tmp_path / "baseline.h5")
    for m in METHODS:
        a, b = without_avx512[m], without_any[m]
        assert np.array_equal(a, b), (m, float(np.max(np.abs(a - b))))
    if avx512:
        default = read_plan(tiny_planned, "4dro").weights
        gap = float(np.max(np.abs(default - without_avx512["4dro"])))
        assert gap <= 1e-9 * float(np.max(default)), gap
