import numpy as np, pandas as pd
z = np.load('/tmp/halo/spots_all.npz'); water = z['water']
rows = pd.read_csv('/tmp/halo/vd_capture/P101_spots.csv', comment='#')
h = 0.3
acc = []
for i in range(len(water)):
    if water[i]: continue
    r = rows.iloc[i]
    if r['class'] not in ('ctv',): continue
    ip, mc, d, rsp, u, w = (z[f"{k}_{i}"].astype(np.float64) for k in ("ipao", "mc", "depth", "rsp", "u", "w"))
    slab = np.floor(d / h).astype(int)
    rad = np.sqrt(u**2 + w**2)
    # slabs where the axis voxel is tissue after the lung: the CTV slabs
    out = []
    for k in np.unique(slab):
        sel = slab == k
        ax = sel & (rad < 0.3)
        if not ax.any() or mc[sel].sum() < 0.15 * max(mc[slab == kk].sum() for kk in [k]): pass
    # simpler: CTV voxels vs lung voxels at the same depths as the CTV voxels of this spot
    tis = rsp > 0.9
    ctv_slabs = np.unique(slab[(tis) & (rad < 0.5) & (d > 6.0)])
    insl = np.isin(slab, ctv_slabs)
    for lab, m in (("tissue", insl & tis), ("lung", insl & (rsp > 0.05) & (rsp < 0.6)), ("all", insl)):
        out.append(ip[m].sum() / mc[m].sum())
    # radial split in tissue: r<0.6, 0.6-1.2, >1.2
    rr = [ip[insl & tis & (rad >= a) & (rad < b)].sum() / max(mc[insl & tis & (rad >= a) & (rad < b)].sum(), 1e-30) for a, b in ((0, .6), (.6, 1.2), (1.2, 9))]
    acc.append(out + rr)
    print(i, f"{r['energy_mev']:.0f}MeV", "CTV-depth slabs: tissue %.3f lung %.3f all %.3f | tissue by radius <0.6 %.3f 0.6-1.2 %.3f >1.2 %.3f" % tuple(out + rr))
print("median", np.round(np.median(acc, 0), 3))
