"""Commission the depth dose in water against MCsquare: ``data/depth_dose_mcsquare.csv``.

For each energy of the beam model, one spot on the axis of a water box (16 × 36 × 16 cm, 1 mm
voxels, the beam along +y from the box's face), ``--primaries`` MCsquare primaries on one
thread, seed ``9000 + int(E)``; the dose of each 1 mm slab along the beam times its area, per
proton (Gy cm²), is one row of the table :mod:`ipao.dose.commissioned_idd` reads for the engine
``pencil-v2-mcidd``. MC doses are cached like validate-dose's, so a re-run with the same inputs
runs no Monte Carlo and writes the same table.

Run: ``python -m ipao.commission_depth_dose [--out data/depth_dose_mcsquare.csv]`` (needs
``make mc-env``; about 1 min of MC per energy on one loaded core at 5·10⁵ primaries).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

VOXEL_CM = 0.1
SHAPE = (160, 360, 160)
PRIMARIES = 500_000


def depth_dose_rows(energies, beam_model, install, cache_dir, primaries: int = PRIMARIES,
                    progress=print) -> list[tuple]:
    """``(energy, depth_lo, depth_hi, idd_gy_cm2_per_proton)`` rows, slab by slab."""
    from .dose.mcsquare import McsquareEngine, water_ct
    from .dose.mcsquare_io import DEFAULT_BANDS, McField, read_materials
    from .model.geometry import Grid

    grid = Grid(shape=SHAPE, voxel_size_cm=VOXEL_CM,
                origin_cm=(-0.5 * VOXEL_CM * (SHAPE[0] - 1), 0.0, -0.5 * VOXEL_CM * (SHAPE[2] - 1)))
    iso = (0.0, 0.5 * VOXEL_CM * SHAPE[1], 0.0)
    mats = read_materials(install.materials_dir, ["Water", *(n for n, _ in DEFAULT_BANDS)])
    ct = water_ct(grid, mats)
    rows = []
    edges = VOXEL_CM * np.arange(SHAPE[1] + 1)
    with McsquareEngine(install, beam_model, 1, cache_dir) as mc:
        for e in energies:
            run = mc.run(ct, [McField(180.0, iso, np.array([e]), np.array([0.0]), np.array([0.0]),
                                      np.ones(1))], int(primaries), 9000 + int(e),
                         label=f"depth dose {e:g} MeV")
            # gantry 180 runs along +y: a slab is one y index; dose (Gy per MU) x area / (N/MU)
            per_mu = run.dose.astype(np.float64).sum(axis=(0, 2)) * VOXEL_CM**2
            nmu = float(np.asarray(beam_model.protons_per_mu_at([e])).ravel()[0])
            for k in range(SHAPE[1]):
                rows.append((float(e), float(edges[k]), float(edges[k + 1]), per_mu[k] / nmu))
            progress(f"{e:g} MeV: MC noise {run.uncertainty_percent:g} % "
                     f"({'cached' if run.cached else f'{run.seconds:.0f} s'})")
    return rows


def main(argv: list[str] | None = None) -> int:
    from .core.atomic import atomic_output
    from .core.errors import IpaoError
    from .core.provenance import provenance
    from .dose import load_default_beam_model
    from .dose.mcsquare import find_mcsquare

    ap = argparse.ArgumentParser(prog="python -m ipao.commission_depth_dose",
                                 description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default="data/depth_dose_mcsquare.csv")
    ap.add_argument("--primaries", type=float, default=PRIMARIES)
    ap.add_argument("--cache", default="data/mc-cache")
    ap.add_argument("--mcsquare", default=None)
    a = ap.parse_args(argv)
    if not 1e3 <= a.primaries <= 1e9:
        print(f"error: --primaries {a.primaries:g}: give 1e3 to 1e9", file=sys.stderr)
        return 2
    try:
        install = find_mcsquare(a.mcsquare)
        bm = load_default_beam_model()
        rows = depth_dose_rows([float(e) for e in bm.energy_mev], bm, install, Path(a.cache),
                               int(a.primaries))
    except IpaoError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    prov = provenance(stage="commission-depth-dose")
    with atomic_output(Path(a.out)) as fh:
        fh.write(f"# MCsquare {install.version} laterally integrated depth dose in water, Gy cm2 "
                 "per proton per slab (docs/method.md §4.2)\n")
        fh.write(f"# machine = {bm.name}\n")
        fh.write(f"# made by python -m ipao.commission_depth_dose, {int(a.primaries)} primaries "
                 f"per energy, 1 thread, seed 9000 + int(E); git {prov.get('git_commit', '')}\n")
        fh.write("# energy_mev,depth_lo_cm,depth_hi_cm,idd_gy_cm2\n")
        for r in rows:
            fh.write(f"{r[0]:g},{r[1]:.4f},{r[2]:.4f},{r[3]:.6e}\n")
    print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
