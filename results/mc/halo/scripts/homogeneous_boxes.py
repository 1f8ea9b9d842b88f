"""MC vs ipao in homogeneous boxes of water and of the phantom's soft tissue (density 1.04) and
lung (0.26): isolates a material effect from geometry. Spots of P101's energies, 180-degree field."""
import numpy as np, json
from pathlib import Path
from ipao.core.store import read_spot_data
from ipao.dicom.hu_calibration import load_calibration
from ipao.dose import load_default_beam_model, rsp_from_density, field_dose_influence
from ipao.dose.mcsquare import McsquareEngine, find_mcsquare, phantom_ct, water_ct
from ipao.dose.mcsquare_io import DEFAULT_BANDS, read_materials, McField
from ipao.evaluate.dose_comparison import BeamFrame, integrated_depth_dose
from ipao.model.geometry import Grid
data = read_spot_data('/work/v1data/P101.h5', matrices=False, extras=True)
grid = Grid(tuple(data.grid_shape), float(data.voxel_size_cm), tuple(data.origin_cm))
iso = np.asarray(data.provenance.get('isocentre_cm', None) or [0,0,0])
from ipao.validate_dose import _isocentre
iso = _isocentre(data)
install = find_mcsquare(None)
mats = read_materials(install.materials_dir, ["Water", *(n for n, _ in DEFAULT_BANDS)])
hu = load_calibration(); bm = load_default_beam_model()
out = {}
with McsquareEngine(install, bm, 1, Path('data/mc-cache')) as mc:
    for label, dens in (("water", None), ("tissue", 1.04), ("lung", 0.26)):
        if dens is None:
            ct = water_ct(grid, mats); rsp = np.ones(grid.shape, np.float32)
        else:
            d = np.full(grid.shape, dens, np.float32)
            ct = phantom_ct(d, grid, hu, mats); rsp = rsp_from_density(d)
        for e in (80.0, 100.0):
            if label == "lung" and e > 80: continue
            run = mc.run(ct, [McField(180.0, tuple(iso), np.array([e]), np.array([0.0]), np.array([0.0]), np.ones(1))], 200000, 777 + int(e), label=f"{label} {e}")
            ip = field_dose_influence(rsp, grid, 180.0, iso, [0.0], [0.0], [e], grid.centres(), bm, rel_cutoff=3e-4, engine="pencil-v2").toarray().reshape(grid.shape)
            fr = BeamFrame.of(grid, 180.0, iso, 0.0, 0.0)
            a = integrated_depth_dose(ip, fr); b = integrated_depth_dose(run.dose.astype(float), fr)
            k = int(np.argmax(b)); q = slice(max(1, k // 4), max(2, 3 * k // 4))
            r = float(np.median(rsp))
            edep_ratio = float((ip * rsp).sum() / (run.dose * rsp).sum())
            out[f"{label} {e}"] = dict(plateau_ratio=float(a[q].sum() / b[q].sum()), integral_ratio=float(a.sum() / b.sum()), edep_ratio=edep_ratio, peak_ratio=float(a.max()/b.max()), mc_unc=run.uncertainty_percent)
            print(label, e, {k2: round(v, 4) for k2, v in out[f"{label} {e}"].items()}, flush=True)
json.dump(out, open('/tmp/halo/muscle.json', 'w'), indent=1)
