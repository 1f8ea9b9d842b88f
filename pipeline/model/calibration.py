"""The build-time calibration of a thorax phantom to its patient table.

Calibration (``calibrate = true``, the default): at build time two short 1-D solves make the
phantom match its patient table: the motion scale ``S`` by fixed-point iteration
``S <- S * target/measured`` on the motion measure (it is almost linear in ``S``), and the
tumour radius by bisection on the voxel-counted CTV volume of the end-inhale phase (monotone
in the radius). The two are alternated until both are within tolerance. ``S`` is therefore
the diaphragm excursion that makes the tumour move as the patient's did.

:func:`calibrate` works on a :class:`~ipao.model.phantom.Phantom` under construction (called
by :func:`~ipao.model.phantom.build_phantom`) and sets its tumour and deformation.
"""

from __future__ import annotations

import numpy as np

from .deformation import inverse, motion_of
from .geometry import box_indices
from .motion import MAX_INHALE_PHASE, N_PHASES, phase_amplitude


def calibrate(ph, target_volume: float, target_motion: float) -> dict:
    """Choose the motion scale and tumour radius so the phantom matches its patient table."""
    tumour = ph.tumour
    vv = ph.grid.voxel_volume_cm3
    r0 = (3.0 * target_volume / (4.0 * np.pi * float(np.prod(tumour.shape)))) ** (1.0 / 3.0)
    tumour = tumour.with_radius(r0)
    unit = ph.deformation.with_scale(1.0)
    deform = ph.deformation.with_scale(
        target_motion / np.linalg.norm(unit.vector(0.9, False) - unit.vector(0.1, True)))
    history = []
    for _ in range(6):
        reach = (1.3 * tumour.max_extent_cm + 2.0 * ph.grid.voxel_size_cm
                 + 1.5 * float(np.linalg.norm(deform.vector(0.9, False))))
        pts = ph.grid.centres(box_indices(ph.grid, tumour.centre, reach))

        def material(deform, pts=pts):
            Xs = [inverse(deform, pts, *phase_amplitude(s)) for s in range(N_PHASES)]
            return Xs, [ph.tumour_bed(X) for X in Xs]

        def motion(deform, tumour, Xs, pts=pts):
            itv = np.zeros(len(pts), bool)
            for X, bed in zip(*Xs, strict=True):
                itv |= tumour.inside(X) & bed
            return motion_of(deform, pts[itv])

        # motion scale: S <- S * target / measured (the measure is ~linear in S)
        for _ in range(8):
            Xs = material(deform)
            m = motion(deform, tumour, Xs)
            if m <= 0 or abs(m / target_motion - 1.0) < 1e-3:
                break
            deform = deform.with_scale(deform.scale_cm * target_motion / m)
        Xs = material(deform)
        X_inhale, bed_inhale = Xs[0][MAX_INHALE_PHASE], Xs[1][MAX_INHALE_PHASE]

        def vol(radius, tumour=tumour, X_inhale=X_inhale, bed=bed_inhale):
            return float((tumour.with_radius(radius).inside(X_inhale) & bed).sum()) * vv

        # tumour radius: bisection on the voxel-counted end-inhale CTV volume
        lo, hi = 0.6 * tumour.radius_cm, 1.5 * tumour.radius_cm
        for _ in range(50):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if vol(mid) < target_volume else (lo, mid)
            if hi - lo < 1e-5:
                break
        tumour = tumour.with_radius(min((lo, hi), key=lambda r: abs(vol(r) - target_volume)))
        v = vol(tumour.radius_cm)
        m = motion(deform, tumour, Xs)
        history.append((deform.scale_cm, tumour.radius_cm, v, m))
        if abs(v / target_volume - 1) < 5e-3 and abs(m / target_motion - 1) < 5e-3:
            break
    ph.tumour = tumour
    ph.deformation = deform
    ph._cache.clear()
    return {"method": "build-time solve: fixed-point on motion scale, bisection on radius",
            "motion_scale_cm": deform.scale_cm, "tumour_radius_cm": tumour.radius_cm,
            "rounds": len(history), "ctv_volume_cm3": history[-1][2],
            "motion_cm": history[-1][3]}
