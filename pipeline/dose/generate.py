"""The ``generate`` stage: phantom + plan geometry + dose engine -> spot data on disk.

For every phase ``s`` and field, the dose-influence matrix is computed at the reference-phase
voxel rows with the pull mapping: the rows are the voxels of the ROIs CTV, CTV+1cm, heart,
esophagus, healthy lung and right lung in the reference phase; the dose of phase ``s`` is
evaluated at ``Phantom.pull_points(s, centres of those voxels)`` (where those material points
sit in phase ``s``) through the RSP of phase ``s``. No registration is involved. One CSC
float32 matrix (rows x spots, Gy/MU) per phase goes to :func:`ipao.store.write_spot_data`.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import scipy.sparse as sp

from ..core.config import PhantomConfig, config_hash, load_phantom_config
from ..model.anatomy import with_lung_texture
from ..model.motion import N_PHASES
from ..model.phantom import DOSE_ROIS, Phantom, build_phantom
from .influence import DEFAULT_REL_CUTOFF
from .plan_geometry import PlanGeometry, build_plan_geometry


@dataclass
class Match:
    """One matching number of a phantom against its patient table."""

    name: str
    value: float
    target: float
    tolerance: float | None  # allowed relative error; None: shown, not checked here
    note: str = "checked after 4DRO's spot filtering (ipao optimize)"  # why, when not checked

    @property
    def rel_error(self) -> float:
        return (self.value - self.target) / self.target if self.target else float("nan")

    @property
    def ok(self) -> bool:
        return self.tolerance is None or abs(self.rel_error) <= self.tolerance


@dataclass
class GenerateReport:
    """What ``generate`` produced and how well the phantom matches its patient."""

    name: str
    path: Path | None
    matches: list[Match]
    n_rows: int = 0
    n_spots: int = 0
    n_layers: int = 0
    field_angles_deg: tuple[float, ...] = ()
    nnz: list[int] = field(default_factory=list)
    phase_seconds: list[float] = field(default_factory=list)
    build_seconds: float = 0.0
    total_seconds: float = 0.0
    file_bytes: int = 0
    calibration: dict = field(default_factory=dict)
    oar_d2_percent: dict = field(default_factory=dict)
    motion_factor: float = 1.0

    def format_report(self) -> str:
        lines = [f"phantom {self.name}: {self.n_rows} voxel rows, {self.n_spots} spots in "
                 f"{self.n_layers} energy layers, fields {list(self.field_angles_deg)} deg"]
        for m in self.matches:
            allowed = m.note if m.tolerance is None else f"allowed +-{100 * m.tolerance:.0f}%"
            lines.append(f"  {m.name:<18} {m.value:10.3f}  target {m.target:10.3f}  "
                         f"error {100 * m.rel_error:+6.2f}% ({allowed})"
                         f"{'' if m.ok else '  OUT OF TOLERANCE'}")
        if self.calibration:
            c = self.calibration
            lines.append(f"  calibration: motion scale {c.get('motion_scale_cm', 0):.4f} cm, "
                         f"tumour radius {c.get('tumour_radius_cm', 0):.4f} cm "
                         f"({c.get('rounds', 0)} rounds), min det grad phi "
                         f"{c.get('min_jacobian', float('nan')):.3f}")
        if self.motion_factor != 1.0:
            lines.append(f"  motion scaled by {self.motion_factor:g} (ablation; motion target "
                         "scaled with it)")
        if self.oar_d2_percent:
            o = self.oar_d2_percent
            lines.append("  uniform-start plan, nominal scenario: D2 heart "
                         f"{o['heart']:.1f} %, esophagus {o['esophagus']:.1f} %, CTV "
                         f"{o['CTV']:.1f} % of the prescription")
        for s, (nnz, t) in enumerate(zip(self.nnz, self.phase_seconds, strict=False)):
            lines.append(f"  phase {s}: nnz {nnz:>11,d}  {t:7.1f} s")
        if self.path is not None:
            lines.append(f"  wrote {self.path} ({self.file_bytes / 1e6:.1f} MB) in "
                         f"{self.total_seconds:.1f} s (phantom + plan {self.build_seconds:.1f} s)")
        return "\n".join(lines)


def matching_numbers(phantom: Phantom, plan: PlanGeometry, cfg: PhantomConfig,
                     motion_factor: float = 1.0) -> list[Match]:
    """CTV volume (end-inhale), motion measure and spot count against the patient table (the
    motion target times ``motion_factor`` for a motion-scaled phantom)."""
    p = cfg.patient
    # a motion-scaled phantom keeps the calibrated tumour, which deforms with the lung: its
    # end-inhale volume follows the scaled motion and is shown, not held to the table
    ctv_tol, ctv_note = (0.02, "") if motion_factor == 1.0 else (
        None, "motion-scaled: the tumour deforms with the scaled lung motion; not matched")
    return [Match("CTV volume (cm3)", phantom.ctv_volume_cm3(0), p.ctv_volume_cm3, ctv_tol,
                  ctv_note),
            Match("motion (cm)", phantom.motion_measure_cm(), p.motion_cm * motion_factor, 0.05),
            # the table counts the filtered plan (docs/method.md §2.1): the grid is larger on
            # purpose, and only the filtered count is compared with the table
            Match("grid spots", float(plan.n_spots), float(p.target_spots), None)]


def d2_gy(dose: np.ndarray, volume: np.ndarray) -> float:
    """Volume-weighted D2: the lowest dose received by the hottest 2 % of the volume, Gy."""
    if dose.size == 0:
        return 0.0
    order = np.argsort(dose)[::-1]
    cum = np.cumsum(volume[order])
    k = int(np.searchsorted(cum, 0.02 * cum[-1] - 1e-12))
    return float(dose[order][min(k, dose.size - 1)])


class NominalDose:
    """Heart, esophagus and CTV D2 of a plan in the nominal scenario (generate's OAR check),
    its dose summed one phase matrix at a time.

    ``weights`` default: the uniform start (every spot the same MU, scaled so the volume-
    weighted mean CTV dose of the reference phase equals the prescription). The nominal
    scenario (A = 1, n = 2, tau = mu_tau, docs/method.md §3.6) gives each spot its phase from
    its start time; the dose is the phase-mixed sum (docs/method.md §4.1).

    ``generate`` computes the phases one after the other and writes each before the next
    (P114: one 0.4 GB phase in memory instead of all ten, 4.1 GB), adding each here as it
    comes. The uniform start's weight needs the reference phase's matrix first
    (``reference_matrix``), because the spots' delivery times, hence their phases, depend on
    the weights.
    """

    def __init__(self, spots, rois: dict[str, np.ndarray], voxel_volume: np.ndarray,
                 mean_period_s: float, reference_matrix, experiment=None,
                 weights: np.ndarray | None = None):
        from ..core.config import load_experiment_config
        from ..model.delivery import field_durations_ms, spot_start_times
        from ..model.motion import nominal_scenario
        from .products import PhaseStack

        cfg = experiment if experiment is not None else load_experiment_config()
        self.cfg, self.rois, self.voxel_volume = cfg, rois, np.asarray(voxel_volume, float)
        n = len(spots)
        if weights is None:
            ctv = rois["CTV"]
            d1 = PhaseStack([reference_matrix]).dose(0, np.ones(n))
            v = self.voxel_volume[ctv]
            mean = float(np.dot(v, d1[ctv]) / v.sum())
            weights = np.full(n, max(cfg.prescription_gy / mean, cfg.min_spot_weight_mu))
        self.x = np.asarray(weights, float)
        sp_ = spots
        need = field_durations_ms(self.x, sp_.field, sp_.layer, sp_.y_cm, sp_.z_cm, cfg.timing)
        cover = 1.5 * need + 4000.0 * mean_period_s
        sc = nominal_scenario(mean_period_s, cover, cfg.breathing)
        t = spot_start_times(self.x, sp_.field, sp_.layer, sp_.y_cm, sp_.z_cm, cfg.timing)
        self.phases = sc.phase_at(sp_.field, t).astype(np.int64)
        self.dose = np.zeros(self.voxel_volume.size)

    def add(self, phase: int, matrix) -> None:
        """Add the dose of the spots delivered in ``phase`` (its (rows, spots) matrix, Gy/MU)."""
        from .products import PhaseStack

        spots = np.flatnonzero(self.phases == phase)
        PhaseStack([matrix]).dose(0, self.x[spots], spots, out=self.dose)

    def d2_percent(self) -> dict[str, float]:
        """Heart, esophagus and CTV D2 of the summed dose, % of the prescription."""
        out = {}
        for roi in ("heart", "esophagus", "CTV"):
            rows = self.rois[roi]
            out[roi] = 100.0 * d2_gy(self.dose[rows], self.voxel_volume[rows]) / self.cfg.prescription_gy
        return out


def dose_rows(phantom: Phantom) -> tuple[np.ndarray, dict[str, np.ndarray], dict[str, np.ndarray]]:
    """Flat voxel indices of the dose-matrix rows, ROI row indices and reference-phase masks."""
    masks = phantom.roi_masks(phantom.reference_phase)
    union = np.zeros(phantom.grid.shape, bool)
    for name in DOSE_ROIS:
        union |= masks[name]
    voxel_index = np.flatnonzero(union.ravel()).astype(np.int64)
    rois = {}
    for name in (*DOSE_ROIS, "ITV"):
        flat = np.flatnonzero(masks[name].ravel())
        rows = np.searchsorted(voxel_index, flat)
        if name == "ITV" and not np.all(voxel_index[np.minimum(rows, len(voxel_index) - 1)] == flat):
            continue  # ITV reaches outside the rows: keep it as a mask only
        rois[name] = rows.astype(np.int64)
    return voxel_index, rois, masks


def phase_matrix(phantom: Phantom, plan: PlanGeometry, s: int, voxel_index: np.ndarray,
                 beam_model, rsp: np.ndarray | None = None,
                 rel_cutoff: float = DEFAULT_REL_CUTOFF, engine=None,
                 error=None) -> sp.csc_array:
    """Dose-influence matrix of phase ``s`` mapped to the reference phase (rows x spots), with
    the dose engine ``engine`` (:func:`ipao.dose.engine.engine_options`; default pencil-v2).

    ``error``: an :class:`ipao.dose.uncertainty.ErrorScenario` (setup shift and range error) the
    same spots and rows are computed under; None or the nominal scenario: the nominal matrix,
    bit for bit."""
    from ..dose import field_dose_influence, rsp_from_density

    grid = phantom.grid
    if rsp is None:
        rsp = rsp_from_density(phantom.density(s))
    pts = phantom.pull_points(s, grid.centres(voxel_index))
    iso, scale = plan.isocentre_cm, 1.0
    if error is not None and not error.is_nominal:
        # the patient shifted by d relative to the beams = the beams shifted by -d in the
        # patient's coordinates, where the rows (the tissue) stay put
        iso, scale = error.isocentre_cm(plan.isocentre_cm), error.rsp_scale
    blocks = []
    for f, angle in enumerate(plan.gantry_deg):
        sl = plan.field_slice(f)
        blocks.append(field_dose_influence(
            rsp, grid, float(angle), iso, plan.y_cm[sl], plan.z_cm[sl],
            plan.energy_mev[sl], pts, plan.field_beam_model(f, beam_model),
            rel_cutoff=rel_cutoff, engine=engine, rsp_scale=scale))
    mat = sp.hstack(blocks, format="csc") if len(blocks) > 1 else sp.csc_array(blocks[0])
    mat = sp.csc_array(mat, dtype=np.float32)
    mat.sort_indices()
    return mat


def stem_suffix(motion_factor: float = 1.0, lung_texture_sd: float | None = None,
                engine: str | None = None) -> str:
    """File-name suffix of a data-ablation phantom: ``-m<factor>`` for scaled motion,
    ``-t<sd>`` for an overridden lung texture, ``-<engine>`` for a dose engine other than the
    default (:data:`ipao.dose.engine.DEFAULT_ENGINE`), empty for the study phantom."""
    from .engine import DEFAULT_ENGINE

    out = "" if float(motion_factor) == 1.0 else f"-m{float(motion_factor):g}"
    out = out if lung_texture_sd is None else f"{out}-t{float(lung_texture_sd):g}"
    return out if engine is None or engine == DEFAULT_ENGINE else f"{out}-{engine}"


def generate_phantom(name_or_cfg: str | Path | PhantomConfig, out_dir: str | Path,
                     progress: bool = True, figure_path: str | Path | None = None,
                     reference_phase: int | None = None, beam_model=None,
                     rel_cutoff: float | None = None, motion_factor: float = 1.0,
                     oar_check: bool = True,
                     extra_amplitudes: tuple[float, ...] = (),
                     lung_texture_sd: float | None = None,
                     engine: str | None = None) -> tuple[Path, GenerateReport]:
    """Build a phantom and its plan, compute the 10 per-phase dose-influence matrices and write
    ``<out_dir>/<name>.h5``.

    Parameters
    ----------
    name_or_cfg : phantom name (``"P101"``), TOML path or PhantomConfig
    out_dir : directory of the output file (must exist)
    progress : show a tqdm progress bar over phases x fields
    figure_path : also draw the phantom picture there (PNG), optional
    reference_phase : overrides the phantom's reference phase
    beam_model : ipao.dose.BeamModel (default machine when omitted)
    rel_cutoff : relative dose cut-off of the sparse matrices (default: the dose engine's,
        3e-4 of each spot's maximum, which keeps >= 99.9 % of every spot's integral dose)
    motion_factor : scales the calibrated breathing motion (ablation on interplay strength);
        the output is ``<name>-m<factor>.h5`` when it is not 1
    oar_check : compute heart and esophagus D2 of the uniform-start plan in the nominal
        scenario (docs/method.md §2.4), shown in the report
    extra_amplitudes : amplitudes beyond phase 0 (> 0.9, increasing) of extra phases: the
        phantom deformed to each (falling half), its dose matrix stored in ``/dose_extra``
        (docs/method.md §3.7); the 10 phases are computed exactly as without them
    lung_texture_sd : overrides ``anatomy.lung_texture_sd`` (relative sd of the lung density,
        a data ablation, docs/method.md §2.3); the output is ``<name>-t<sd>.h5`` when given
    engine : dose engine, ``"pencil-v2"`` (default, the published results) or ``"pencil-v1"``
        (:mod:`ipao.dose.engine`, docs/method.md §4.2); recorded in the provenance
        (``dose_engine``); the output is ``<name>-<engine>.h5`` for a non-default engine

    Returns
    -------
    (path, report)
    """
    from ..core.progress import progress_bar as tqdm
    from ..core.provenance import provenance
    from ..core.store import SpotData, write_spot_data
    from ..dose import load_default_beam_model, rsp_from_density
    from .engine import engine_options

    t0 = time.perf_counter()
    eng = engine_options(engine)
    extra_amplitudes = check_extra_amplitudes(extra_amplitudes)
    rel_cutoff = DEFAULT_REL_CUTOFF if rel_cutoff is None else float(rel_cutoff)
    cfg = name_or_cfg if isinstance(name_or_cfg, PhantomConfig) else load_phantom_config(name_or_cfg)
    if lung_texture_sd is not None:
        cfg = with_lung_texture(cfg, lung_texture_sd)
    bm = beam_model if beam_model is not None else load_default_beam_model()
    factor = float(motion_factor)
    phantom = build_phantom(cfg, reference_phase=reference_phase, motion_factor=factor)
    rsp = [rsp_from_density(phantom.density(s)) for s in range(N_PHASES)]
    plan = build_plan_geometry(phantom, cfg, rsp_phases=rsp, beam_model=bm)
    voxel_index, rois, masks = dose_rows(phantom)
    report = GenerateReport(name=cfg.name, path=None,
                            matches=matching_numbers(phantom, plan, cfg, factor),
                            n_rows=int(voxel_index.size), n_spots=plan.n_spots,
                            n_layers=plan.n_layers,
                            field_angles_deg=tuple(float(a) for a in plan.gantry_deg),
                            calibration=dict(phantom.calibration), motion_factor=factor)
    report.build_seconds = time.perf_counter() - t0

    extra = _extra_phase_matrices(phantom, plan, voxel_index, bm, rel_cutoff, extra_amplitudes,
                                  engine=eng)

    prov = {"stage": "generate", "phantom": cfg.name, "phantom_config": str(cfg.source),
            "phantom_config_hash": config_hash(cfg), "beam_model": str(bm.name),
            "beam_model_source": str(bm.source), "rel_cutoff": float(rel_cutoff),
            "isocentre_cm": ",".join(f"{v:.6f}" for v in plan.isocentre_cm),
            "motion_scale_factor": factor,
            "lung_texture_sd": float(phantom.anatomy.lung_texture_sd), **eng.provenance()}
    if plan.range_shifter_wet_cm is not None and np.any(plan.range_shifter_wet_cm > 0):
        # only when asked for ([plan] range_shifter_wet_cm): the study's files stay as they were
        prov["range_shifter_wet_cm"] = ",".join(f"{w:g}" for w in plan.range_shifter_wet_cm)
        prov["range_shifter_distance_cm"] = float(plan.config.range_shifter_distance_cm)
    if phantom.lung_texture is not None:
        prov["lung_texture_length_cm"] = float(phantom.anatomy.lung_texture_length_cm)
        prov["lung_texture_seed"] = int(phantom.anatomy.lung_texture_seed)
    for k, v in phantom.calibration.items():
        prov[f"calibration_{k}"] = v if isinstance(v, str | int) else float(v)
    for m in report.matches:
        prov[f"match_{m.name.split(' ')[0].lower()}"] = float(m.value)
    if extra_amplitudes:
        prov["extra_amplitudes"] = ",".join(f"{a:g}" for a in extra_amplitudes)
    data = SpotData(
        name=cfg.name, grid_shape=tuple(int(n) for n in phantom.grid.shape),
        voxel_size_cm=float(phantom.grid.voxel_size_cm),
        origin_cm=tuple(float(o) for o in phantom.grid.origin_cm),
        voxel_index=voxel_index,
        voxel_volume=np.full(voxel_index.size, phantom.grid.voxel_volume_cm3),
        rois=rois, spots=plan.spot_table(), dose_influence=[],
        reference_phase=int(phantom.reference_phase),
        mean_period_s=float(cfg.patient.mean_period_s), sd_period_s=float(cfg.patient.sd_period_s),
        field_angles_deg=np.asarray(plan.gantry_deg, float),
        roi_masks={k: np.asarray(v, bool) for k, v in masks.items()},
        density=np.stack([phantom.density(s) for s in range(N_PHASES)]).astype(np.float32),
        provenance=provenance(**prov))

    report.nnz = [0] * N_PHASES
    report.phase_seconds = [0.0] * N_PHASES
    bar = tqdm(total=N_PHASES, desc=f"generate {cfg.name}", unit="phase", disable=not progress)

    def compute(s: int):
        ts = time.perf_counter()
        mat = phase_matrix(phantom, plan, s, voxel_index, bm, rsp=rsp[s], rel_cutoff=rel_cutoff,
                           engine=eng)
        report.nnz[s] = int(mat.nnz)
        report.phase_seconds[s] = time.perf_counter() - ts
        bar.set_postfix(nnz=f"{mat.nnz:,d}")
        bar.update(1)
        return mat

    def phases():
        # one phase in memory at a time (plus the reference phase, which the OAR check's
        # uniform start needs first); each is written before the next is computed
        ref = data.reference_phase
        ref_mat = compute(ref)
        oar = NominalDose(data.spots, rois, data.voxel_volume, data.mean_period_s, ref_mat) \
            if oar_check else None
        for s in range(N_PHASES):
            mat = ref_mat if s == ref else compute(s)
            if s == ref:
                ref_mat = None
            if oar is not None:
                oar.add(s, mat)
            yield mat
            del mat
        bar.close()
        if oar is not None:
            report.oar_d2_percent = oar.d2_percent()
            for k, v in report.oar_d2_percent.items():
                data.provenance[f"uniform_start_nominal_d2_percent_{k.lower()}"] = float(v)

    out = Path(out_dir) / f"{cfg.name}{stem_suffix(factor, lung_texture_sd, eng.name)}.h5"
    path = write_spot_data(out, data, extra_dose=(extra_amplitudes, extra) if extra_amplitudes else None,
                           phases=phases())
    report.path = Path(path)
    report.file_bytes = Path(path).stat().st_size
    if figure_path is not None:
        from ..model.phantom_figure import plot_phantom
        plot_phantom(phantom, plan, figure_path)
    report.total_seconds = time.perf_counter() - t0
    return Path(path), report


def check_extra_amplitudes(values) -> tuple[float, ...]:
    """Extra amplitudes as a sorted tuple; one-line :class:`IpaoError` unless every value is
    finite, above phase 0's 0.9 and at most 3, without repeats, at most
    :data:`ipao.core.store.MAX_EXTRA_AMPLITUDES` of them."""
    from ..core.errors import IpaoError
    from ..core.store import MAX_EXTRA_AMPLITUDES

    amps = tuple(sorted(float(v) for v in values))
    if len(amps) > MAX_EXTRA_AMPLITUDES:
        raise IpaoError(f"--extra-amplitudes: at most {MAX_EXTRA_AMPLITUDES} values, got {len(amps)}")
    for a in amps:
        if not np.isfinite(a) or a <= 0.9 or a > 3.0:
            raise IpaoError(f"--extra-amplitudes: {a:g} is not in (0.9, 3] (beyond phase 0's "
                            "amplitude 0.9, end-inhale)")
    if len(set(amps)) != len(amps):
        raise IpaoError("--extra-amplitudes: a value is given twice")
    return amps


def _extra_phase_matrices(phantom: Phantom, plan: PlanGeometry, voxel_index: np.ndarray,
                          beam_model, rel_cutoff: float, amplitudes: tuple[float, ...],
                          engine=None) -> list:
    """Dose matrices (mapped to the reference phase) of the phantom deformed to each extra
    amplitude (docs/method.md §3.7). A copy of the phantom holds the amplitudes, so the 10
    phases of ``phantom`` stay exactly as they are; the deformation must stay invertible."""
    from ..core.errors import IpaoError
    from ..dose import rsp_from_density

    if not amplitudes:
        return []
    extended = dataclasses.replace(phantom, extra_amplitudes=tuple(amplitudes), _cache={})
    x = extended.grid.centres(extended._base()["support"])
    out = []
    for j, a in enumerate(amplitudes):
        det = float(extended.deformation.jacobian(x, a, False).min(initial=1.0))
        if det <= 0.05:
            raise IpaoError(f"--extra-amplitudes: at amplitude {a:g} the deformation folds the "
                            f"anatomy (smallest det grad phi {det:.3f} <= 0.05); use a smaller amplitude")
        s = N_PHASES + j
        out.append(phase_matrix(extended, plan, s, voxel_index, beam_model,
                                rsp=rsp_from_density(extended.density(s)), rel_cutoff=rel_cutoff,
                                engine=engine))
    return out


def extend_spot_file(spot_file: str | Path, extra_amplitudes, beam_model=None,
                     progress: bool = True) -> Path:
    """Add extra-amplitude phases (docs/method.md §3.7) to an existing spot-data file of one of
    ipao's phantoms, keeping everything else of it, its plans included.

    The phantom and its plan geometry are rebuilt from the phantom configuration named in the
    file (with its motion scale and dose cut-off); the file's spot table and voxel rows must be
    the rebuilt ones exactly, else a one-line :class:`IpaoError` (the file was made otherwise).
    """
    from ..core.store import add_extra_dose

    amps = check_extra_amplitudes(extra_amplitudes)
    if not amps:
        from ..core.errors import IpaoError
        raise IpaoError("--extend needs --extra-amplitudes")
    rb = rebuild_for(spot_file, beam_model)
    if progress:
        print(f"extend {rb.name}: {len(amps)} extra phases", flush=True)
    mats = _extra_phase_matrices(rb.phantom, rb.plan, rb.voxel_index, rb.beam_model,
                                 rb.rel_cutoff, amps, engine=rb.engine)
    return add_extra_dose(spot_file, amps, mats)


@dataclass
class Rebuilt:
    """A spot file's phantom and plan geometry rebuilt from its configuration (what adding
    phases or error scenarios to an existing file computes with)."""

    name: str
    phantom: Phantom
    plan: PlanGeometry
    voxel_index: np.ndarray
    beam_model: object
    rel_cutoff: float
    engine: str
    rsp: list


def rebuild_for(spot_file: str | Path, beam_model=None) -> Rebuilt:
    """Rebuild the phantom, plan geometry and voxel rows of a spot file made by ``ipao
    generate``, from the phantom configuration named in the file (with its motion scale,
    lung texture, dose cut-off and engine). The file's spot table and voxel rows must be the
    rebuilt ones exactly, else a one-line :class:`IpaoError` (the file was made otherwise)."""
    from ..core.errors import IpaoError
    from ..core.store import read_spot_data
    from ..dose import load_default_beam_model, rsp_from_density

    meta = read_spot_data(spot_file, matrices=False)
    prov = meta.provenance
    if prov.get("stage") == "import":
        raise IpaoError(f"{spot_file}: an imported patient is rebuilt from its DICOM, not from a "
                        "phantom configuration (compute its error scenarios with `ipao import "
                        "... --uncertainty NAMES`)")
    try:
        cfg = load_phantom_config(str(prov.get("phantom", meta.name)))
    except IpaoError:
        raise IpaoError(f"{spot_file}: phantom '{meta.name}' has no configuration to rebuild it "
                        "from (only files made by `ipao generate` can be extended)") from None
    if str(prov.get("dose_engine", "")) == "mcsquare":
        raise IpaoError(f"{spot_file}: a Monte Carlo spot file cannot be extended (its spots "
                        "come from another file); extend the analytical one")
    factor = float(prov.get("motion_scale_factor", 1.0))
    rel_cutoff = float(prov.get("rel_cutoff", DEFAULT_REL_CUTOFF))
    engine = str(prov.get("dose_engine", "pencil-v1"))  # files before the switch: v1
    if "lung_texture_sd" in prov:  # a data-ablation file overrides the configuration's
        cfg = with_lung_texture(cfg, float(prov["lung_texture_sd"]))
    bm = beam_model if beam_model is not None else load_default_beam_model()
    phantom = build_phantom(cfg, reference_phase=int(meta.reference_phase), motion_factor=factor)
    rsp = [rsp_from_density(phantom.density(s)) for s in range(N_PHASES)]
    plan = build_plan_geometry(phantom, cfg, rsp_phases=rsp, beam_model=bm)
    voxel_index, _, _ = dose_rows(phantom)
    table = plan.spot_table()
    same = (np.array_equal(voxel_index, meta.voxel_index)
            and all(np.array_equal(getattr(table, k), getattr(meta.spots, k))
                    for k in ("field", "layer", "energy_mev", "y_cm", "z_cm")))
    if not same:
        raise IpaoError(f"{spot_file}: its spots or voxel rows differ from phantom '{cfg.name}' "
                        "rebuilt now (another configuration or ipao version); regenerate it "
                        "instead")
    return Rebuilt(cfg.name, phantom, plan, voxel_index, bm, rel_cutoff, engine, rsp)
