import sys, time, json, os
import numpy as np
from ipao.dose.generate import rebuild_for, phase_matrix
out = {}
for name in sys.argv[1:]:
    rb = rebuild_for(f"data/{name}.h5")
    res = {}
    for rep in range(2):
        for eng in ("pencil-v2", "pencil-v2-halo"):
            t = time.perf_counter()
            m = phase_matrix(rb.phantom, rb.plan, 0, rb.voxel_index, rb.beam_model, rsp=rb.rsp[0], rel_cutoff=rb.rel_cutoff, engine=eng)
            dt = time.perf_counter() - t
            res.setdefault(eng, {"seconds": [], "nnz": int(m.nnz)})["seconds"].append(dt)
            print(name, eng, rep, f"{dt:.1f}s", m.nnz, flush=True)
    out[name] = res
json.dump(out, open("/tmp/halo/cost.json", "w"), indent=1)
print(json.dumps(out))
