"""``ipao import --plan``: a planning system's RT Ion Plan as the spot file's spots and a start plan.

:func:`find_ion_plan` finds the plan (the file given, else the one RT Ion Plan in the DICOM
folder); :func:`read_import_plan` reads and checks it against the imported 4DCT (its Frame of
Reference, its structure set, the beam model; :mod:`ipao.dicom.rt_plan_read`) before any
registration; :func:`plan_geometry` turns its spots into the :class:`ipao.dose.plan_geometry.PlanGeometry`
the import computes every phase's dose matrix of, in the plan's own order, with no spot grid
of ipao's and no filtering; :func:`store_imported_plan` stores the plan's MU as the start
plan :data:`IMPORTED` (``<stem>.plans/imported.h5``), which ``ipao evaluate -m imported``
replays and ``ipao evaluate --ipao-start imported`` starts IPAO from.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..core.errors import IpaoError
from .rt_plan import RT_ION_PLAN_STORAGE, IonPlanSpots

#: Name of the stored start plan of an imported RT Ion Plan.
IMPORTED = "imported"


def find_ion_plan(dicom_dir: str | Path, plan: str | Path | None = None) -> Path:
    """The RT Ion Plan to import: ``plan`` when given, else the one RT Ion Plan found under
    ``dicom_dir`` (IpaoError if there is none or more than one)."""
    import pydicom

    if plan is not None:
        p = Path(plan)
        if not p.is_file():
            raise IpaoError(f"{p}: RT Ion Plan file not found")
        return p
    found = []
    for p in sorted(Path(dicom_dir).rglob("*")):
        if not p.is_file():
            continue
        try:
            ds = pydicom.dcmread(p, stop_before_pixels=True, specific_tags=["SOPClassUID"])
        except Exception:  # noqa: BLE001, S112 - not DICOM: not a plan
            continue
        if str(getattr(ds, "SOPClassUID", "")) == RT_ION_PLAN_STORAGE:
            found.append(p)
    if not found:
        raise IpaoError(f"{dicom_dir}: holds no RT Ion Plan; give one with --plan")
    if len(found) > 1:
        raise IpaoError(f"{dicom_dir}: holds {len(found)} RT Ion Plans ("
                        f"{', '.join(p.name for p in found[:4])}); choose one with --plan")
    return found[0]


def read_import_plan(path: str | Path, ct, beam_model) -> IonPlanSpots:
    """The plan at ``path`` checked against the read 4DCT ``ct`` (:func:`ipao.dicom.read.read_4dct`:
    its Frame of Reference and structure set) and the beam model; one-line IpaoError."""
    from .rt_plan_read import read_rt_ion_plan

    return read_rt_ion_plan(path, beam_model, frame_uid=str(ct.series[0].frame_uid),
                            rtstruct_uid=str(ct.structure_set.sop_uid))


def plan_geometry(spots: IonPlanSpots, plan_config, beam_model):
    """The :class:`~ipao.dose.plan_geometry.PlanGeometry` of an imported plan: its fields
    (gantry angles), isocentre, spots in its order, range shifters (distance from the plan;
    ``plan_config``'s other keys are not used). IpaoError when a layer's range does not fit
    the beam model with the field's range shifter."""
    import dataclasses

    from ..dose import csda_range_cm
    from ..dose.plan_geometry import PlanGeometry

    wet = np.asarray(spots.range_shifter_wet_cm, float)
    depth = np.asarray(csda_range_cm(spots.energy_mev), float) - wet[spots.field]
    if np.any(depth <= 0):
        k = int(np.flatnonzero(depth <= 0)[0])
        raise IpaoError(f"plan: field {int(spots.field[k])}: {spots.energy_mev[k]:g} MeV does "
                        f"not pass its {wet[spots.field[k]]:g} cm WET range shifter")
    pc = dataclasses.replace(plan_config, gantry_deg=tuple(float(g) for g in spots.gantry_deg),
                             range_shifter_wet_cm=tuple(float(w) for w in wet),
                             range_shifter_distance_cm=float(spots.range_shifter_distance_cm))
    return PlanGeometry(gantry_deg=np.asarray(spots.gantry_deg, float),
                        isocentre_cm=np.asarray(spots.isocentre_cm, float),
                        field=spots.field.astype(np.int32), layer=spots.layer.astype(np.int32),
                        energy_mev=spots.energy_mev.astype(np.float64),
                        y_cm=spots.y_cm.astype(np.float64), z_cm=spots.z_cm.astype(np.float64),
                        depth_cm=depth, config=pc, range_shifter_wet_cm=wet)


def store_imported_plan(spot_file: str | Path, spots: IonPlanSpots, source: str | Path) -> Path:
    """Store the plan's MU as the start plan :data:`IMPORTED` of ``spot_file`` (whose spot
    table is the plan's spots, in order)."""
    from ..core.provenance import provenance
    from ..core.store import Plan, write_plan

    attrs = provenance(method=IMPORTED, source=str(source), rt_plan_label=spots.label,
                       rt_plan_sop_uid=spots.sop_uid, n_plan_spots=int(spots.n_spots),
                       total_mu=float(spots.mu.sum()),
                       start="the imported RT Ion Plan's MU, as the planning system wrote them")
    return write_plan(spot_file, Plan(IMPORTED, np.asarray(spots.mu, np.float64), attrs=attrs))
