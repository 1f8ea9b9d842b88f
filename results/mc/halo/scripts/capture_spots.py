"""Capture ipao (v2) and MC water/phantom spot doses from the validate-dose cache (no new MC)."""
import sys, pickle
from pathlib import Path
import numpy as np
import ipao.evaluate.engine_comparison as ec
from ipao.validate_dose import ValidateSettings, validate_dose

store = []
orig = ec.spot_metrics
def spy(ipao, mc, frame, rsp, ctv):
    store.append(dict(ipao=ipao.astype(np.float32), mc=mc.astype(np.float32), depth=frame.depth_cm.astype(np.float32),
                      u=frame.u_cm.astype(np.float32), w=frame.w_cm.astype(np.float32), water=ctv is None, rsp=rsp.astype(np.float32)))
    return orig(ipao, mc, frame, rsp, ctv)
ec.spot_metrics = spy
s = ValidateSettings(plan=None, out_dir=Path('/tmp/halo/vd_capture'), ipao_engine=sys.argv[1] if len(sys.argv) > 1 else 'pencil-v2', progress=False)
r = validate_dose('/work/v1data/P101.h5', s)
print("\n".join(r.lines))
np.savez_compressed('/tmp/halo/spots_all.npz', **{f"{k}_{i}": v for i, d in enumerate(store) for k, v in d.items() if k != 'water'}, water=np.array([d['water'] for d in store]))
print(len(store))
