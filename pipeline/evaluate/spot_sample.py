"""Where each spot's central axis stops, and a stated sample of spots by that place.

For ``ipao validate-dose`` (docs/method.md §4.3). A spot's central axis is sampled every half
voxel from the grid's upstream corner plane; its water-equivalent depth is the dose engine's own
ray tracing (:func:`ipao.dose.wepl_at_points`) through the RSP of the compared phase, and the
axis *stops* where that depth reaches the spot's CSDA range in water (PSTAR). The place it
stops in:

==================  ============================================================================
class               the stopping point is ...
==================  ============================================================================
ctv                 in the CTV
lung-beyond         in lung (0.05 <= density < 0.6 g/cm³), the axis having crossed the CTV
lung-before         in lung, the CTV lying further along the axis
lung-beside         in lung, the axis missing the CTV
tissue-after-lung   in denser tissue outside the CTV after at least 10 cm of lung on the axis
other               anywhere else, or beyond the grid (not sampled)
==================  ============================================================================

The sample takes, per field, a quota of spots of each class (:data:`REFERENCE_QUOTA`, the
reference measurement's 5, 4, 3, 3, 1 of 16, scaled to the number asked by largest
remainders), drawn without replacement by ``numpy.random.default_rng(seed)`` among the field's
spots of that class in spot order; a class with fewer spots gives what it has.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..dose import csda_range_cm, wepl_at_points
from ..model.geometry import Grid, beam_direction
from .dose_comparison import axis_origins

CLASSES = ("ctv", "lung-beyond", "lung-before", "lung-beside", "tissue-after-lung")
#: spots per class per field of the reference measurement (16 per field)
REFERENCE_QUOTA = {"ctv": 5, "lung-beyond": 4, "lung-before": 3, "lung-beside": 3,
                   "tissue-after-lung": 1}
LUNG_DENSITY = 0.6        # g/cm³: below it (and above air) a voxel counts as lung
AIR_DENSITY = 0.05        # g/cm³: below it a voxel is outside the body
LONG_LUNG_CM = 10.0       # geometric lung path before a tissue stop that counts as long


@dataclass(frozen=True)
class SpotStop:
    """Where one spot's central axis stops: its class, the stopping depth (geometric cm from
    the grid's upstream corner plane, and water-equivalent cm), the geometric lung path before
    it (cm)."""

    spot: int
    klass: str
    depth_cm: float
    wepl_cm: float
    lung_path_cm: float


def classify_field(grid: Grid, rsp: np.ndarray, density: np.ndarray, ctv: np.ndarray,
                   gantry_deg: float, isocentre_cm, spots, y_cm, z_cm,
                   energy_mev) -> list[SpotStop]:
    """The class (module docstring) of each of one field's spots (indices ``spots``)."""
    h = float(grid.voxel_size_cm)
    origins = axis_origins(grid, gantry_deg, isocentre_cm, y_cm, z_cm)
    diag = h * float(np.linalg.norm(grid.shape))
    t = np.arange(0.25 * h, diag, 0.5 * h)
    d = beam_direction(gantry_deg)
    pts = origins[:, None, :] + t[None, :, None] * d            # (spots, samples, 3)
    idx = np.rint(grid.to_index_coords(pts.reshape(-1, 3))).astype(np.int64)
    inside = np.all((idx >= 0) & (idx < np.asarray(grid.shape)), axis=1)
    wepl = np.full(idx.shape[0], np.inf)
    if inside.any():
        wepl[inside] = wepl_at_points(rsp, grid, float(gantry_deg), pts.reshape(-1, 3)[inside])
    ci = np.clip(idx, 0, np.asarray(grid.shape) - 1)
    rho = np.where(inside, density[ci[:, 0], ci[:, 1], ci[:, 2]], 0.0)
    in_ctv = inside & ctv[ci[:, 0], ci[:, 1], ci[:, 2]]
    n = len(t)
    wepl, rho, in_ctv = (a.reshape(-1, n) for a in (wepl, rho, in_ctv))
    inside = inside.reshape(-1, n)
    lung = (rho < LUNG_DENSITY) & (rho >= AIR_DENSITY) & ~in_ctv
    reach = np.asarray(csda_range_cm(np.asarray(energy_mev, float)), float).reshape(-1)
    out = []
    for s in range(len(spots)):
        entered = np.flatnonzero(inside[s])
        w = np.where(inside[s], wepl[s], -np.inf)
        k = int(np.argmax(w >= reach[s])) if np.any(w >= reach[s]) else -1
        if entered.size == 0 or k < 0 or not inside[s, k]:
            out.append(SpotStop(int(spots[s]), "other", np.nan, np.nan,
                                float(lung[s].sum() * 0.5 * h)))
            continue
        lung_path = float(np.count_nonzero(lung[s, :k]) * 0.5 * h)
        before, after = bool(in_ctv[s, :k].any()), bool(in_ctv[s, k + 1:].any())
        if in_ctv[s, k]:
            klass = "ctv"
        elif lung[s, k]:
            klass = "lung-beyond" if before else ("lung-before" if after else "lung-beside")
        elif rho[s, k] >= LUNG_DENSITY and lung_path >= LONG_LUNG_CM:
            klass = "tissue-after-lung"
        else:
            klass = "other"
        out.append(SpotStop(int(spots[s]), klass, float(t[k]), float(wepl[s, k]), lung_path))
    return out


def quotas(n_per_field: int, reference=REFERENCE_QUOTA) -> dict[str, int]:
    """The reference quota scaled to ``n_per_field`` spots (largest remainders, ties in the
    order of :data:`CLASSES`)."""
    total = sum(reference.values())
    exact = {c: n_per_field * reference[c] / total for c in CLASSES}
    out = {c: int(np.floor(v)) for c, v in exact.items()}
    rest = n_per_field - sum(out.values())
    for c in sorted(CLASSES, key=lambda c: (-(exact[c] - out[c]), CLASSES.index(c)))[:rest]:
        out[c] += 1
    return out


def sample_spots(stops: list[SpotStop], field_of: np.ndarray, fields, n_per_field: int,
                 seed: int) -> list[SpotStop]:
    """The sample: per field of ``fields`` (in that order), :func:`quotas` spots of each class
    drawn by ``numpy.random.default_rng(seed)`` among that field's spots (in spot order);
    returned field by field, class by class, spot index increasing."""
    rng = np.random.default_rng(int(seed))
    q = quotas(int(n_per_field))
    out = []
    for f in fields:
        mine = [s for s in stops if int(field_of[s.spot]) == int(f)]
        for c in CLASSES:
            cand = [s for s in mine if s.klass == c]
            take = min(q[c], len(cand))
            if take:
                pick = rng.choice(len(cand), size=take, replace=False)
                out += sorted((cand[i] for i in pick), key=lambda s: s.spot)
    return out
