"""``ipao export-plan``: a spot file's plans and doses as DICOM RT Ion Plan + RT Dose.

For a spot file made by ``ipao generate`` (its phantom exported by ``ipao export-dicom``) or
by ``ipao import``, written into a new directory::

    RP_<method>.dcm   RT Ion Plan of each stored plan (4dro, ipo, ipro, imported, ...) and of
                      IPAO as delivered in the chosen scenario (its re-optimized weights)
    RD_<method>.dcm   RT Dose: that plan's accumulated dose in the scenario (nominal by
                      default), Gy on the reference phase's grid, DoseSummationType PLAN,
                      referencing RP_<method>.dcm

Every object shares the 4DCT's Study and Frame of Reference and the plans reference its
structure set. Where they come from (:func:`dicom_context`): an import's provenance records
the Study, Frame of Reference and structure-set UIDs it read; a generated phantom's are the
ones ``ipao export-dicom`` derives from the phantom's name and configuration hash. With
``dicom_dir`` (the 4DCT folder) the structure set is looked up there and its patient name and
ID are used.

Doses and IPAO's delivered weights come from the evaluate stage's own code
(:func:`ipao.evaluate.runner.load_context`, :func:`ipao.evaluate.replay.replay`,
:func:`ipao.optimize.ipao.run_ipao`): the nominal scenario is scenario -1, ``scenario i`` is
evaluate's sampled scenario i (same seed). Spots of weight 0 (outside a filtered plan) are
not delivered and not written; a delivered spot below the minimum spot weight of the
experiment config, or an energy outside the beam model's table, is an error.

The directory is written beside the target and renamed into place at the end: a refused or
failed export leaves nothing behind.
"""

from __future__ import annotations

import datetime
import hashlib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..core.errors import IpaoError
from .export import check_new_directory, new_directory
from .rt_plan import DicomContext, IonPlanSpots, build_rt_ion_plan, uid

RT_STRUCTURE_SET_STORAGE = "1.2.840.10008.5.1.4.1.1.481.3"


@dataclass
class ExportedMethod:
    method: str
    plan_file: Path
    dose_file: Path
    n_spots: int
    n_layers: int
    total_mu: float
    dose_max_gy: float
    metrics: dict[str, float]
    plan_uid: str


@dataclass
class PlanExportReport:
    directory: Path
    scenario: int
    methods: list[ExportedMethod] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    frame_uid: str = ""
    rtstruct_uid: str = ""

    def format_report(self) -> str:
        scen = "nominal scenario" if self.scenario < 0 else f"scenario {self.scenario}"
        lines = [f"wrote {self.directory}: {len(self.methods)} RT Ion Plans + RT Doses "
                 f"({scen}), Frame of Reference {self.frame_uid}, structure set "
                 f"{self.rtstruct_uid}"]
        lines += [f"  {m.method:<9} {m.plan_file.name} + {m.dose_file.name}: {m.n_spots} spots, "
                  f"{m.n_layers} layers, {m.total_mu:.2f} MU; CTV D98 {m.metrics['ctv_d98']:.3f} "
                  f"Gy, D2 {m.metrics['ctv_d2']:.3f} Gy, max {m.dose_max_gy:.3f} Gy"
                  for m in self.methods]
        lines += [f"  note: {n}" for n in self.notes]
        return "\n".join(lines)


def _find_structure_set(dicom_dir: Path, sop_uid: str):
    import pydicom

    for p in sorted(dicom_dir.rglob("*")):
        if not p.is_file():
            continue
        try:
            ds = pydicom.dcmread(p, stop_before_pixels=True,
                                 specific_tags=["SOPClassUID", "SOPInstanceUID", "PatientName",
                                                "PatientID", "StudyInstanceUID", "StudyID",
                                                "FrameOfReferenceUID"])
        except Exception:  # noqa: BLE001, S112 - not DICOM: not the structure set
            continue
        if str(getattr(ds, "SOPClassUID", "")) == RT_STRUCTURE_SET_STORAGE \
                and str(getattr(ds, "SOPInstanceUID", "")) == sop_uid:
            return ds
    return None


def dicom_context(meta, dicom_dir: str | Path | None = None) -> tuple[DicomContext, list[str]]:
    """The 4DCT's patient, Study, Frame of Reference and structure set of a spot file (module
    docstring) and notes; IpaoError when they cannot be known."""
    prov = meta.provenance
    stage = prov.get("stage")
    notes = []
    if stage == "import":
        name = str(prov.get("patient", meta.name))
        study = str(prov.get("dicom_study_uid", ""))
        frame = str(prov.get("dicom_frame_of_reference_uid", ""))
        rtstruct = str(prov.get("dicom_rtstruct_sop_uid", ""))
        identity = f"{name}:{prov.get('created_utc', '')}:{prov.get('dicom_rtstruct_sha256', '')}"
        if not (study and frame and rtstruct):
            raise IpaoError(f"{meta.name}: the spot file's provenance lacks the DICOM Study, "
                            "Frame of Reference or structure-set UID; import it again")
    elif stage == "generate":
        name = str(prov.get("phantom", meta.name))
        identity = str(prov.get("phantom_config_hash", ""))
        # the UIDs ipao export-dicom gives this phantom (ipao.dicom.export)
        study, frame, rtstruct = (uid(name, identity, k) for k in ("study", "frame", "rtstruct"))
    else:
        raise IpaoError(f"{meta.name}: made by stage '{stage}'; plans can be exported for spot "
                        "files of ipao generate or ipao import")
    ctx = DicomContext(patient_name=name, patient_id=name, study_uid=study, frame_uid=frame,
                       rtstruct_uid=rtstruct, identity=identity)
    if dicom_dir is not None:
        d = Path(dicom_dir)
        if not d.is_dir():
            raise IpaoError(f"{d}: not a directory")
        rs = _find_structure_set(d, rtstruct)
        if rs is None:
            raise IpaoError(f"{d}: holds no RT Structure Set {rtstruct}: the spot file was "
                            "made from another DICOM set (or the phantom was exported with "
                            "another configuration)")
        if str(getattr(rs, "FrameOfReferenceUID", frame) or frame) != frame:
            raise IpaoError(f"{d}: the structure set's Frame of Reference is not the spot "
                            "file's")
        ctx.patient_name = str(rs.PatientName)
        ctx.patient_id = str(rs.PatientID)
        ctx.study_id = str(getattr(rs, "StudyID", "") or "ipao")
    elif stage == "import":
        notes.append("patient name and ID are the spot file's name (give --dicom with the "
                     "4DCT folder to take the CT's)")
    return ctx, notes


def _range_shifters(meta) -> tuple[np.ndarray, float, list[str]]:
    """Range shifter per field (cm WET) and its distance (cm) of the spot file's plan."""
    prov = meta.provenance
    n = len(meta.field_angles_deg)
    if "range_shifter_wet_cm" in prov:
        txt = str(prov["range_shifter_wet_cm"])
        wet = np.array([float(v) for v in txt.split(",") if v != ""] or [0.0] * n)
        return wet, float(prov.get("range_shifter_distance_cm", 30.0)), []
    from ..core.config import load_phantom_config
    from ..dose.plan_geometry import plan_config
    try:
        pc = plan_config(load_phantom_config(str(prov.get("phantom", meta.name))))
    except IpaoError:
        return np.zeros(n), 30.0, [f"{meta.name}: phantom configuration not found; plans "
                                   "written without range shifters"]
    return (np.array([pc.range_shifter_of(f) for f in range(n)]),
            float(pc.range_shifter_distance_cm), [])


def deliver(spot_file: str | Path, methods: tuple[str, ...], scenario: int = -1,
            config_file: str | Path | None = None, ipao_start: str = "4dro"):
    """``(context, {method: Delivery})``: each method delivered in ``scenario`` (-1: nominal)
    by the evaluate stage's code (fixed plans replayed, IPAO run from ``ipao_start``)."""
    from ..core.config import default_experiment_path, load_experiment_config
    from ..evaluate.replay import replay
    from ..evaluate.runner import RunSpec, load_context
    from ..model.prediction import Predictor
    from ..optimize.ipao import experiment_ipao_settings, run_ipao

    cfg_path = str(config_file) if config_file else str(default_experiment_path())
    seed = load_experiment_config(cfg_path).seeds.evaluation
    spec = RunSpec(str(spot_file), cfg_path, tuple(methods), "study", max(scenario + 1, 1), seed,
                   start_plan=ipao_start)
    ctx = load_context(spec)
    scen = ctx.scenario(int(scenario))
    out = {}
    for m in methods:
        if m == "ipao":
            settings = experiment_ipao_settings(ctx.cfg, Predictor("study", ctx.data.mean_period_s))
            out[m] = run_ipao(ctx.stack, ctx.data.spots, ctx.objset, ctx.plans[m], scen,
                              ctx.cfg.timing, settings, ctx.plan_spots[m])
        else:
            out[m] = replay(ctx.stack, ctx.data.spots, ctx.plans[m], scen, ctx.cfg.timing,
                            ctx.plan_spots[m])
    return ctx, out


def plan_spots_of(meta, weights: np.ndarray, plan_spots, rs_wet, rs_dist) -> IonPlanSpots:
    """The delivered spots (weight > 0, in the file's delivery order) of a weight vector."""
    w = np.asarray(weights, float)
    keep = np.zeros(w.size, bool)
    keep[np.arange(w.size) if plan_spots is None else np.asarray(plan_spots)] = True
    keep &= w > 0
    s = meta.spots
    iso = np.array([float(v) for v in str(meta.provenance["isocentre_cm"]).split(",")])
    return IonPlanSpots(gantry_deg=np.asarray(meta.field_angles_deg, float), isocentre_cm=iso,
                        field=s.field[keep], layer=s.layer[keep], energy_mev=s.energy_mev[keep],
                        y_cm=s.y_cm[keep], z_cm=s.z_cm[keep], mu=w[keep],
                        range_shifter_wet_cm=np.asarray(rs_wet, float),
                        range_shifter_distance_cm=float(rs_dist))


def export_plans(spot_file: str | Path, out_dir: str | Path, methods: tuple[str, ...] | None = None,
                 scenario: int = -1, config_file: str | Path | None = None,
                 dicom_dir: str | Path | None = None, beam_model=None,
                 ipao_start: str = "4dro") -> PlanExportReport:
    """Write RP_/RD_<method>.dcm of ``methods`` (default: every stored plan and IPAO) into the
    new (or empty) directory ``out_dir`` (module docstring)."""
    from ..core.config import load_experiment_config
    from ..core.store import list_plans, read_spot_data
    from ..dose.beam_model import load_default_beam_model
    from ..evaluate.metrics import scenario_metrics
    from .rt_dose import build_rt_dose

    out = Path(out_dir)
    check_new_directory(out)
    if int(scenario) < -1:
        raise IpaoError(f"--scenario must be -1 (nominal) or >= 0, got {scenario}")
    meta = read_spot_data(spot_file, matrices=False)
    if "isocentre_cm" not in meta.provenance:
        raise IpaoError(f"{spot_file}: the provenance lacks the isocentre; generate or import "
                        "it again")
    ctx_dicom, notes = dicom_context(meta, dicom_dir)
    stored = list_plans(spot_file)
    if methods is None:
        methods = tuple(stored) + (("ipao",) if ipao_start in stored else ())
    methods = tuple(dict.fromkeys(methods))
    for m in methods:
        if m == "ipao":
            if ipao_start not in stored:
                raise IpaoError(f"{spot_file}: IPAO starts from the '{ipao_start}' plan, which "
                                "is not stored; run ipao optimize first")
        elif m not in stored:
            raise IpaoError(f"{spot_file}: no stored plan '{m}' (stored: "
                            f"{', '.join(stored) or 'none'})")
    cfg = load_experiment_config(config_file)
    bm = beam_model if beam_model is not None else load_default_beam_model()
    rs_wet, rs_dist, more = _range_shifters(meta)
    notes += more
    ctx, deliveries = deliver(spot_file, methods, scenario, config_file, ipao_start)
    scen_txt = "nominal" if scenario < 0 else f"scenario {scenario}"
    # everything is built (and checked) before a file is written
    objects = []
    now = datetime.datetime.now(datetime.UTC)
    report = PlanExportReport(directory=out, scenario=int(scenario), notes=notes,
                              frame_uid=ctx_dicom.frame_uid, rtstruct_uid=ctx_dicom.rtstruct_uid)
    for m in methods:
        dl = deliveries[m]
        spots = plan_spots_of(meta, dl.weights, ctx.plan_spots[m], rs_wet, rs_dist)
        digest = hashlib.sha256(np.ascontiguousarray(dl.weights).tobytes()).hexdigest()[:16]
        plan_uid = uid(ctx_dicom.identity, "rtplan", m, scenario, digest)
        label = m.upper() if m != "imported" else "imported"
        desc = (f"ipao {m} plan" if m != "ipao"
                else f"ipao IPAO as delivered in the {scen_txt} (start: {ipao_start})")
        rp = build_rt_ion_plan(spots, ctx_dicom, label, bm, cfg.min_spot_weight_mu, plan_uid,
                               uid(ctx_dicom.identity, "rtplan-series", m), desc, now=now)
        full = np.zeros(int(np.prod(meta.grid_shape)))
        full[meta.voxel_index] = dl.dose
        full = full.reshape(meta.grid_shape)
        dose_uid = uid(ctx_dicom.identity, "rtdose", m, scenario, digest)
        rd = build_rt_dose(full, meta.origin_cm, meta.voxel_size_cm, ctx_dicom, plan_uid,
                           dose_uid, uid(ctx_dicom.identity, "rtdose-series", m),
                           f"ipao {m} dose, {scen_txt}", now=now)
        objects.append((m, rp, rd))
        report.methods.append(ExportedMethod(
            method=m, plan_file=out / f"RP_{m}.dcm", dose_file=out / f"RD_{m}.dcm",
            n_spots=spots.n_spots, n_layers=int(np.unique(spots.layer).size),
            total_mu=float(spots.mu.sum()), dose_max_gy=float(full.max()),
            metrics=scenario_metrics(dl.dose, meta.rois, meta.voxel_volume), plan_uid=plan_uid))
    with new_directory(out) as tmp:
        for m, rp, rd in objects:
            rp.save_as(tmp / f"RP_{m}.dcm", enforce_file_format=True)
            rd.save_as(tmp / f"RD_{m}.dcm", enforce_file_format=True)
    return report
