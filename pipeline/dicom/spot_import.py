"""The ``ipao import`` stage: DICOM 4DCT + RT Structure Set + plan TOML -> spot data on disk.

1. :func:`ipao.dicom.read.read_4dct` reads and checks the 10 phase series and the
   structure set (one-line errors, nothing written);
2. :func:`ipao.dicom.anatomy.prepare_imported_patient` maps and fills the ROIs, finds the
   tumour's lung and reads the CT numbers through the HU calibration; the plan's depths are
   checked against the machine on the CTV (range shifters chosen); then
   :func:`ipao.dicom.anatomy.register_imported_patient` registers the reference phase to every
   phase (the pull maps);
3. the plan geometry (fields, spot grid, energy layers) and the dose matrices are built as for
   a phantom (:func:`ipao.dose.plan_geometry.build_plan_geometry`,
   :func:`ipao.dose.generate.phase_matrix`), the rows being the reference-phase voxels of the
   ROIs, each phase's dose pulled back through its registration;
4. :func:`ipao.core.store.write_spot_data` writes the file atomically, with provenance: the
   Study, Series and SOP Instance UIDs, a SHA-256 per series and of the structure set, the
   calibration, the registration's parameters and quality, and no patient name or id;
5. with ``mc`` (``ipao import --engine mcsquare``), MCsquare's beamlets of the same spots on
   every phase into ``<name>-mcsquare.h5`` (:func:`ipao.dose.mc_spot_data.compute_mc_spot_file`,
   the phantom path's units, cache and statistics): each phase's CT is the import's own CT
   numbers on the dose grid with the stopping-power matched tables of its HU calibration
   (:func:`ipao.dose.mcsquare.hu_ct`), the pull-back is this run's registration, each field's
   range shifter is MCsquare's own slab. It runs here because the registration exists only in
   this run (the spot file does not keep the pull maps).

The patient TOML (``data/patients/example.toml``, each key commented): ``name`` (the
output's stem), ``[patient]`` with ``mean_period_s`` and ``sd_period_s`` (the breathing
statistics the study samples cycles from) and ``[plan]``
(:class:`ipao.dose.plan_geometry.PlanConfig`: field angles, spot and layer spacing, margin,
range shifters). A phantom file (``data/phantoms/*.toml``) serves too: its phantom-only keys
(:data:`PHANTOM_ONLY_KEYS`: the ``[anatomy]`` table, the patient table's ``motion_cm``,
``ctv_volume_cm3`` and ``target_spots``, which an import measures or does not use) are left
out with one line naming them.

Order: every check that needs no registration (the DICOM, the ROIs, the tumour's lung, the
plan's depths against the machine on the CTV, range shifters) runs before it, so that bad
input is refused in seconds, not after minutes of registration.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..core.config import (
    MIN_PERIOD_S,
    build,
    check,
    check_phantom_name,
    config_hash,
    data_file,
    read_toml,
)
from ..core.errors import ConfigError
from ..dose.plan_geometry import PlanConfig
from .anatomy import (
    MAPPED_ROIS,
    GridConfig,
    ImportedPatient,
    map_rois,
)
from .registration import RegistrationConfig

DEFAULT_IMPORT_CONFIG = "dicom_import.toml"
N_PHASES = 10


#: Keys of a phantom TOML an import does not use: table -> keys (None: the whole table).
PHANTOM_ONLY_KEYS = {"anatomy": None, "patient": ("motion_cm", "ctv_volume_cm3", "target_spots")}


@dataclass(frozen=True)
class Breathing:
    """``[patient]`` of the patient TOML: breathing statistics, s."""

    mean_period_s: float = field(metadata=check(0.0, 60.0, lo_open=True))
    sd_period_s: float = field(metadata=check(0.0, 60.0))

    def validate(self) -> str | None:
        if self.mean_period_s - 2.0 * self.sd_period_s < MIN_PERIOD_S:
            return f"sd_period_s: mean_period_s - 2*sd_period_s must be >= {MIN_PERIOD_S} s"
        return None


@dataclass
class ImportSettings:
    name: str
    breathing: Breathing
    plan: PlanConfig
    grid: GridConfig
    registration: RegistrationConfig
    synonyms: dict[str, list[str]]
    phases: dict[str, int]
    sources: list[str]
    notes: list[str] = field(default_factory=list)   # keys left out, one line


def load_import_settings(patient_toml: str | Path, import_toml: str | Path | None = None
                         ) -> ImportSettings:
    """The patient TOML and the import TOML (default ``dicom_import.toml``; a user's file
    replaces the default's keys table by table), validated with one-line errors."""
    p = Path(patient_toml)
    table = read_toml(p)
    src = str(p)
    for key in table:
        if key not in ("name", "patient", "anatomy", "plan"):
            raise ConfigError(f"{src}: unknown key '{key}' (allowed: anatomy, name, patient, plan)")
    if not isinstance(table.get("name"), str):
        raise ConfigError(f"{src}: missing required key 'name' (a string)")
    name = check_phantom_name(table["name"], f"{src}: name")
    if not isinstance(table.get("patient"), dict):
        raise ConfigError(f"{src}: missing required table 'patient' (mean_period_s, sd_period_s)")
    patient_table = dict(table["patient"])
    ignored = ["[anatomy]"] if "anatomy" in table else []
    for key in PHANTOM_ONLY_KEYS["patient"]:
        if key in patient_table:
            patient_table.pop(key)
            ignored.append(f"patient.{key}")
    notes = []
    if ignored:
        notes.append(f"{src}: left out the phantom-only {', '.join(ignored)} (an import measures "
                     "the motion and the CTV and plans every spot the target needs; "
                     "data/patients/example.toml lists the keys it uses)")
    breathing = build(Breathing, patient_table, src, "patient.")
    if not isinstance(table.get("plan", {}), dict):
        raise ConfigError(f"{src}: plan: expected a table")
    plan = build(PlanConfig, table.get("plan", {}), src, "plan.")

    default = data_file(DEFAULT_IMPORT_CONFIG)
    merged = read_toml(default)
    sources = [src, str(default)]
    if import_toml is not None:
        user = read_toml(import_toml)
        usrc = str(import_toml)
        for key, value in user.items():
            if key not in ("grid", "roi_names", "phases", "registration"):
                raise ConfigError(f"{usrc}: unknown table '{key}' (allowed: grid, phases, "
                                  "registration, roi_names)")
            if not isinstance(value, dict):
                raise ConfigError(f"{usrc}: {key}: expected a table")
            merged.setdefault(key, {}).update(value)
        sources.append(usrc)
    isrc = str(import_toml or default)
    grid = build(GridConfig, merged.get("grid", {}), isrc, "grid.")
    reg = build(RegistrationConfig, merged.get("registration", {}), isrc, "registration.")
    synonyms = {}
    for roi, names in merged.get("roi_names", {}).items():
        if roi not in MAPPED_ROIS:
            raise ConfigError(f"{isrc}: roi_names: unknown ipao ROI '{roi}' (allowed: "
                              f"{', '.join(MAPPED_ROIS)})")
        if not isinstance(names, list) or not all(isinstance(n, str) for n in names):
            raise ConfigError(f"{isrc}: roi_names.{roi}: expected an array of strings")
        synonyms[roi] = names
    phases = {}
    for key, value in merged.get("phases", {}).items():
        if not isinstance(value, int) or isinstance(value, bool) or not 0 <= value < N_PHASES:
            raise ConfigError(f"{isrc}: phases.'{key}': expected a phase 0..9")
        phases[key] = value
    return ImportSettings(name=name, breathing=breathing, plan=plan, grid=grid,
                          registration=reg, synonyms=synonyms, phases=phases, sources=sources,
                          notes=notes)


@dataclass
class ImportReport:
    name: str
    path: Path | None = None
    grid_shape: tuple = ()
    voxel_size_cm: float = 0.0
    roi_volumes_cm3: dict = field(default_factory=dict)
    roi_sources: dict = field(default_factory=dict)
    tumour_lung: str = ""
    itv_source: str = ""
    quality: list = field(default_factory=list)
    motion_cm: float = 0.0
    range_shifter_wet_cm: tuple = ()
    n_rows: int = 0
    n_spots: int = 0
    n_layers: int = 0
    field_angles_deg: tuple = ()
    seconds: dict = field(default_factory=dict)
    file_bytes: int = 0
    patient: ImportedPatient | None = None   # the anatomy and registration, for tests
    mc_path: Path | None = None              # the MC spot file (--engine mcsquare)
    mc_lines: list = field(default_factory=list)

    def format_report(self, registration: bool = True) -> str:
        """The final report; ``registration``: with the per-phase registration lines (leave
        them out when the progress log has printed them)."""
        shape = "x".join(map(str, self.grid_shape))
        lines = [f"patient {self.name}: grid {shape} of {10 * self.voxel_size_cm:g} mm, "
                 f"{self.n_rows} voxel rows, {self.n_spots} spots in {self.n_layers} energy "
                 f"layers, fields {list(self.field_angles_deg)} deg"]
        for roi, v in self.roi_volumes_cm3.items():
            src = self.roi_sources.get(roi, "derived")
            lines.append(f"  {roi:<14} {v:10.2f} cm3  ({src})")
        lines.append(f"  tumour lung: {self.tumour_lung}; ITV from the {self.itv_source}")
        lines.append(f"  motion (ITV, phase 5 -> 0): {self.motion_cm:.3f} cm measured")
        if any(self.range_shifter_wet_cm):
            lines.append("  range shifter (cm WET) per field: "
                         + ", ".join(f"{w:g}" for w in self.range_shifter_wet_cm))
        if registration:
            lines.extend(f"  registration {q.line()}" for q in self.quality
                         if q.phase is not None)
        if self.path is not None:
            lines.append(f"  wrote {self.path} ({self.file_bytes / 1e6:.1f} MB) in "
                         + ", ".join(f"{k} {v:.1f} s" for k, v in self.seconds.items()))
        lines.extend(self.mc_lines)
        return "\n".join(lines)


def import_dose_rows(patient: ImportedPatient) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Flat voxel indices of the matrix rows (union of the required ROIs and the tumour's
    lung) and each ROI's row indices (the ITV too when it lies within the rows)."""
    from ..core.store import REQUIRED_ROIS

    masks = patient.masks
    names = (*REQUIRED_ROIS, patient.tumour_lung)
    union = np.zeros(patient.grid.shape, bool)
    for n in names:
        union |= masks[n]
    voxel_index = np.flatnonzero(union.ravel()).astype(np.int64)
    rois = {}
    for n in (*names, "ITV"):
        flat = np.flatnonzero(masks[n].ravel())
        rows = np.searchsorted(voxel_index, flat)
        if n == "ITV" and not np.all(voxel_index[np.minimum(rows, len(voxel_index) - 1)] == flat):
            continue
        rois[n] = rows.astype(np.int64)
    return voxel_index, rois


def import_dicom(dicom_dir: str | Path, patient_toml: str | Path, out_dir: str | Path,
                 import_toml: str | Path | None = None, calibration: str | Path | None = None,
                 beam_model=None, progress=None, warn=None,
                 rt_plan: str | Path | None = None, errors=(), mc=None,
                 mc_executor=None) -> tuple[Path, ImportReport]:
    """Read, check, register, plan and compute; write ``<out_dir>/<name>.h5`` (module
    docstring). ``rt_plan``: an RT Ion Plan file (``"auto"``: the one in ``dicom_dir``) whose
    spots become the file's and whose MU its start plan ``imported``
    (:mod:`ipao.dicom.plan_import`), instead of ipao's spot grid. ``progress``: called with a line of text as the stages advance; ``warn``:
    called with each line about input left out or chosen for the user (degenerate contours,
    phase-less series, phantom-only keys, range shifters; default: ``progress``). ``errors``:
    setup / range error scenarios (:mod:`ipao.dose.uncertainty`) whose perturbed dose is
    computed with this run's registration and stored beside the file (docs/data-format.md).
    ``mc``: :class:`ipao.dose.mc_spot_data.McSettings` (its ``spots_from`` and ``plan`` unused)
    to also write ``<out_dir>/<name>-mcsquare.h5``, MCsquare's beamlets of every spot on every
    phase (module docstring, step 5; ``mc_executor`` as for
    :func:`ipao.dose.mc_spot_data.compute_mc_spot_file`); MCsquare's presence, the MC numbers
    and both outputs are checked before anything is read."""
    from ..core.atomic import check_output_path
    from ..core.provenance import provenance
    from ..core.store import SpotData, write_spot_data
    from ..dose.beam_model import load_default_beam_model
    from ..dose.generate import phase_matrix
    from ..dose.influence import DEFAULT_REL_CUTOFF
    from ..dose.plan_geometry import build_plan_geometry, field_depths, field_range_shifter
    from ..dose.plan_geometry import target_mask as plan_target
    from .anatomy import prepare_imported_patient, register_imported_patient
    from .hu_calibration import load_calibration
    from .plan_import import find_ion_plan, plan_geometry, read_import_plan, store_imported_plan
    from .read import read_4dct

    say = progress or (lambda _line: None)
    note = warn or say
    t0 = time.perf_counter()
    settings = load_import_settings(patient_toml, import_toml)
    cal = load_calibration(calibration)
    bm = beam_model if beam_model is not None else load_default_beam_model()
    out = Path(out_dir) / f"{settings.name}.h5"
    check_output_path(out, inputs=[patient_toml, import_toml, calibration], what="spot-data file")
    mc_install = mc_out = None
    if mc is not None:
        from ..dose.mc_spot_data import ENGINE, check_numbers
        from ..dose.mcsquare import find_mcsquare

        check_numbers(mc)
        mc_install = find_mcsquare(mc.mcsquare_dir)   # one line when absent, before any reading
        mc_out = Path(out_dir) / f"{settings.name}-{ENGINE}.h5"
        check_output_path(mc_out, inputs=[patient_toml, import_toml, calibration, out],
                          what="MC spot-data file")
    ct = read_4dct(dicom_dir, settings.phases)
    # said once the checks have passed: a refusal stays one line
    pending = settings.notes + ct.notes
    say(f"read 10 phases of {'x'.join(map(str, ct.shape))} voxels and "
        f"{len(ct.structure_set.rois)} ROIs")
    patient = prepare_imported_patient(settings.name, ct, cal, settings.synonyms, settings.grid,
                                       warn=pending.append)
    # the plan's depths against the machine on the target known now (the structure set's ITV,
    # else the CTV), before minutes of registration
    pc = settings.plan
    ion, plan_path = None, None
    if rt_plan is not None:
        plan_path = find_ion_plan(dicom_dir, None if str(rt_plan) == "auto" else rt_plan)
        ion = read_import_plan(plan_path, ct, bm)
        pending += ion.notes + [f"plan: {plan_path} ('{ion.label}'): {ion.n_spots} spots, "
                                f"{ion.mu.sum():.2f} MU, fields "
                                f"{[float(g) for g in ion.gantry_deg]} deg"]
    pre = [] if ion is not None else field_depths(patient, pc, patient.rsps,
                                                  plan_target(patient, pc.target_margin_cm))
    for f, (angle, depths) in enumerate(zip(pc.gantry_deg if ion is None else (), pre,
                                            strict=True)):
        if field_range_shifter(str(patient_toml), f, angle, depths, pc, bm, auto=True) > 0:
            if pc.range_shifter_of(f) == 0:
                pending.append(f"field {f} (gantry {angle:g}): the target reaches "
                               f"{float(depths.min()):.2f} cm WET, above the lowest energy's "
                               "range: a range shifter will be chosen after the registration")
    for line in pending:
        note(line)
    t_read = time.perf_counter()
    hu_phases = patient.hu   # the CT numbers on the dose grid (the registration drops them)
    say("registering the reference phase to every phase")
    register_imported_patient(patient, settings.registration,
                              progress=lambda q: say(f"  registration {q.line()}"))
    t_reg = time.perf_counter()
    rsp = patient.rsps
    plan = (plan_geometry(ion, pc, bm) if ion is not None else
            build_plan_geometry(patient, pc, rsp_phases=rsp, beam_model=bm,
                                auto_range_shifter=True))
    e_lo = bm.energy_range_mev[0]
    for f, wet in enumerate(plan.range_shifter_wet_cm if ion is None else ()):
        if wet > 0 and pc.range_shifter_of(f) == 0:
            depth = float(plan.depth_cm[plan.field == f].min())
            note(f"field {f} (gantry {plan.gantry_deg[f]:g}): shallowest layer at {depth:.2f} cm "
                 f"WET, above the lowest energy's range ({e_lo:g} MeV); a range shifter of "
                 f"{wet:g} cm WET at {pc.range_shifter_distance_cm:g} cm from the isocentre "
                 "is used (set [plan] range_shifter_wet_cm to choose another)")
    voxel_index, rois = import_dose_rows(patient)
    report = ImportReport(name=settings.name, grid_shape=patient.grid.shape,
                          voxel_size_cm=patient.grid.voxel_size_cm,
                          tumour_lung=patient.tumour_lung, itv_source=patient.itv_source,
                          quality=patient.quality, motion_cm=patient.motion_measure_cm(),
                          range_shifter_wet_cm=tuple(float(w) for w in plan.range_shifter_wet_cm),
                          n_rows=int(voxel_index.size), n_spots=plan.n_spots,
                          n_layers=plan.n_layers,
                          field_angles_deg=tuple(float(a) for a in plan.gantry_deg))
    mapped = {roi: c.name for roi, c in map_rois(ct.structure_set.rois, settings.synonyms,
                                                  str(ct.structure_set.path)).items()}
    vv = patient.grid.voxel_volume_cm3
    for roi in ("CTV", "ITV", "CTV+1cm", "heart", "esophagus", patient.tumour_lung,
                "healthy lung", "body"):
        report.roi_volumes_cm3[roi] = float(patient.masks[roi].sum()) * vv
        if roi in mapped:
            report.roi_sources[roi] = f"structure set '{mapped[roi]}'"
    if "body" not in mapped:
        report.roi_sources["body"] = "CT threshold"
    if patient.itv_source == "registration":
        report.roi_sources["ITV"] = "registration"

    prov = {"stage": "import", "patient": settings.name, "patient_config": str(patient_toml),
            "import_config": ";".join(settings.sources[1:]),
            "import_config_hash": config_hash(settings.registration) + config_hash(settings.grid),
            "hu_calibration": cal.name, "hu_calibration_source": cal.source,
            "beam_model": str(bm.name), "rel_cutoff": float(DEFAULT_REL_CUTOFF),
            "range_shifter_wet_cm": ",".join(f"{w:g}" for w in plan.range_shifter_wet_cm),
            "range_shifter_distance_cm": float(plan.config.range_shifter_distance_cm),
            "isocentre_cm": ",".join(f"{v:.6f}" for v in plan.isocentre_cm),
            "dicom_study_uid": ct.series[0].study_uid,
            "dicom_frame_of_reference_uid": ct.series[0].frame_uid,
            "dicom_rtstruct_sop_uid": ct.structure_set.sop_uid,
            "dicom_rtstruct_sha256": ct.structure_set.sha256,
            "registration_method": settings.registration.method,
            "tumour_lung": patient.tumour_lung, "itv_source": patient.itv_source,
            "motion_measured_cm": report.motion_cm,
            "roi_names": ";".join(f"{k}={v}" for k, v in mapped.items())}
    if ct.notes:
        prov["dicom_left_out"] = "; ".join(ct.notes)
    if ion is not None:
        prov.update(spots_from="RT Ion Plan", rt_plan_file=str(plan_path),
                    rt_plan_sop_uid=ion.sop_uid, rt_plan_label=ion.label)
    for s in ct.series:
        prov[f"dicom_phase_{s.phase:02d}_series_uid"] = s.series_uid
        prov[f"dicom_phase_{s.phase:02d}_sha256"] = s.sha256
    for q in patient.quality:
        where = (f"; p95 {q.inverse_consistency_p95_mm:.3f} mm, "
                 f"{100 * q.inverse_consistency_p95_share:.0f} % of the voxels >= p95 in "
                 f"{q.inverse_consistency_p95_region}" if q.inverse_consistency_p95_region else "")
        prov[f"registration_phase_{q.phase:02d}"] = (
            f"residual {q.residual_before_hu:.2f}->{q.residual_after_hu:.2f} HU; inverse "
            f"consistency {q.inverse_consistency_mean_mm:.3f}/{q.inverse_consistency_max_mm:.3f} "
            f"mm{where}; det J {q.jacobian_min:.4f}..{q.jacobian_max:.4f}; on {q.voxel_mm:.3f} "
            f"mm voxels, {q.box_voxels} voxels of the import grid")
    # the parameters of the method used only (no B-spline parameters for a demons run)
    for k, v in settings.registration.used_parameters().items():
        prov[f"registration_{k}"] = ",".join(map(str, v)) if isinstance(v, tuple) else v
    grid = patient.grid
    data = SpotData(
        name=settings.name, grid_shape=tuple(int(n) for n in grid.shape),
        voxel_size_cm=float(grid.voxel_size_cm), origin_cm=tuple(float(o) for o in grid.origin_cm),
        voxel_index=voxel_index, voxel_volume=np.full(voxel_index.size, grid.voxel_volume_cm3),
        rois=rois, spots=plan.spot_table(), dose_influence=[],
        reference_phase=int(patient.reference_phase),
        mean_period_s=float(settings.breathing.mean_period_s),
        sd_period_s=float(settings.breathing.sd_period_s),
        field_angles_deg=np.asarray(plan.gantry_deg, float),
        roi_masks={k: np.asarray(v, bool) for k, v in patient.masks.items()},
        density=np.stack(patient.densities).astype(np.float32),
        provenance=provenance(**prov))

    def phases():
        for s in range(N_PHASES):
            ts = time.perf_counter()
            mat = phase_matrix(patient, plan, s, voxel_index, bm, rsp=rsp[s])
            say(f"  dose phase {s}: nnz {mat.nnz:,d} ({time.perf_counter() - ts:.1f} s)")
            yield mat

    path = write_spot_data(out, data, phases=phases())
    if ion is not None:
        store_imported_plan(path, ion, plan_path)
    if errors:
        from ..dose.perturbed import write_perturbed
        say(f"perturbed dose: {len(errors)} scenarios")
        for r in write_perturbed(path, settings.name, patient, plan, voxel_index, bm, rsp,
                                 DEFAULT_REL_CUTOFF, None, list(errors), progress=False):
            say(r.line())
    report.path = Path(path)
    report.patient = patient
    report.file_bytes = Path(path).stat().st_size
    t_end = time.perf_counter()
    report.seconds = {"read + checks": t_read - t0, "registration": t_reg - t_read,
                      "plan + dose": t_end - t_reg}
    if mc is not None:
        say(f"MCsquare: {len(data.spots.field)} spots x {N_PHASES} phases, {mc.primaries} "
            f"primaries per spot -> {mc_out}")
        mc_report = _import_mc(mc, mc_install, mc_out, data, Path(path), patient, plan, hu_phases,
                               cal, bm, ion is not None, mc_executor)
        report.mc_path = mc_report.path
        report.mc_lines = mc_report.lines
        report.seconds["Monte Carlo"] = time.perf_counter() - t_end
    return Path(path), report


def _import_mc(mc, install, mc_out: Path, data, path: Path, patient, plan, hu_phases, cal, bm,
               from_rt_plan: bool, executor=None):
    """MCsquare's beamlets of the import's spots on every phase (module docstring, step 5)."""
    from ..dose.mc_spot_data import McSource, compute_mc_spot_file
    from ..dose.mcsquare import hu_ct
    from ..dose.mcsquare_io import DEFAULT_BANDS, read_materials

    materials = read_materials(install.materials_dir, ["Water", *(n for n, _ in DEFAULT_BANDS)])
    grid = patient.grid

    def ct_of(s):
        return hu_ct(hu_phases[s], grid, cal, materials, name=f"phase{s}")

    wets = plan.range_shifter_wet_cm if plan.range_shifter_wet_cm is not None \
        else np.zeros(len(plan.gantry_deg))
    dist = float(plan.config.range_shifter_distance_cm)
    prov = {k: v for k, v in data.provenance.items()
            if k not in ("created_utc", "git_commit", "ipao_version", "source_hash",
                         "dose_engine", "dose_engine_options")}
    prov.update(spots_from=str(path), spots_from_engine="the import's analytical engine",
                spots_from_plan="imported" if from_rt_plan else "all spots of the import",
                spots_from_n_spots=int(len(data.spots.field)),
                spots_from_identity=str(data.provenance.get("created_utc", "")),
                mc_scanner=f"stopping power matched per band on the import's own CT numbers "
                           f"(its HU calibration '{cal.name}', docs/method.md §4.3)",
                mc_pullback="trilinear at the import's registration pull points")
    source = McSource(meta=data, spots=data.spots, cts=ct_of, pull_points=patient.pull_points,
                      isocentre_cm=tuple(float(v) for v in plan.isocentre_cm),
                      shifters=[(float(w), dist) for w in wets], provenance=prov,
                      label=("the imported plan's" if from_rt_plan else "every spot of the "
                             "import") + f", {path.name}",
                      rel_cutoff=float(data.provenance.get("rel_cutoff", 3e-4)))
    return compute_mc_spot_file(source, mc, mc_out, install, bm, executor)
