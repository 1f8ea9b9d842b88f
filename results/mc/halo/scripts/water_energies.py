"""Laterally integrated depth dose in water, ipao (pencil-v2 and pencil-v2-halo) against MCsquare,
70-230 MeV: the peak height, the entrance (WE 1-3 cm) and R80. One spot on the axis of a water box
(3 mm voxels, 12 x 39 x 12 cm), 2e5 primaries, 1 thread."""
import json
from pathlib import Path
import numpy as np
from ipao.dose import load_default_beam_model, field_dose_influence
from ipao.dose.mcsquare import McsquareEngine, find_mcsquare, water_ct
from ipao.dose.mcsquare_io import DEFAULT_BANDS, read_materials, McField
from ipao.evaluate.dose_comparison import BeamFrame, integrated_depth_dose, r80
from ipao.model.geometry import Grid
h = 0.3
shape = (41, 130, 41)
grid = Grid(shape=shape, voxel_size_cm=h, origin_cm=(-6.0, 0.0, -6.0))
iso = np.array([0.0, 19.5, 0.0])
install = find_mcsquare(None)
mats = read_materials(install.materials_dir, ["Water", *(n for n, _ in DEFAULT_BANDS)])
bm = load_default_beam_model()
ct = water_ct(grid, mats)
rsp = np.ones(shape, np.float32)
out = {}
with McsquareEngine(install, bm, 1, Path('data/mc-cache')) as mc:
    for e in (70.0, 90.0, 120.0, 150.0, 190.0, 230.0):
        run = mc.run(ct, [McField(180.0, tuple(iso), np.array([e]), np.array([0.0]), np.array([0.0]), np.ones(1))], 200000, 4242 + int(e), label=f"water {e}")
        fr = BeamFrame.of(grid, 180.0, iso, 0.0, 0.0)
        b = integrated_depth_dose(run.dose.astype(float), fr)
        depth = fr.slab_depths()
        row = {"mc_uncertainty_percent": run.uncertainty_percent}
        for eng in ("pencil-v2", "pencil-v2-halo"):
            ip = field_dose_influence(rsp, grid, 180.0, iso, [0.0], [0.0], [e], grid.centres(), bm, rel_cutoff=3e-4, engine=eng).toarray().reshape(shape)
            a = integrated_depth_dose(ip, fr)
            ent = (depth >= 1.0) & (depth <= 3.0)
            row[eng] = {"peak_ratio": float(a.max() / b.max()), "entrance_ratio": float(a[ent].sum() / b[ent].sum()),
                        "integral_ratio": float(a.sum() / b.sum()), "r80_diff_mm": float(10 * (r80(depth, a).r80_cm - r80(depth, b).r80_cm))}
        out[f"{e:g}"] = row
        print(e, json.dumps(row), flush=True)
json.dump(out, open('/tmp/halo/water_energies.json', 'w'), indent=1)
