"""Spot data from Monte Carlo: ``ipao generate --engine mcsquare --spots-from FILE``.

The dose-influence matrices of a spot file computed by MCsquare (:mod:`.mcsquare`) instead of
ipao's pencil beam, on every phase, in the same HDF5 layout (docs/data-format.md):

* **which spots**: a generated (analytical) spot file whose plan (default 4DRO) is stored gives
  the spot set, the plan's kept spots (the analytical engine filters, MC computes the plan's
  spots); the MC file holds those spots only, in the same delivery order, their energy layers
  renumbered 0.. (a layer all of whose spots were dropped disappears). Its voxel rows, ROIs,
  masks, density and motion are the analytical file's;
* **the beamlets**: one MCsquare run in its beamlet mode (``Beamlet_Mode``, each spot simulated
  on its own with ``Num_Primaries`` primaries, ``Dose_Sparse_Output`` with threshold 0) per
  work unit (phase, field, batch of spots), on phase ``s``'s CT (the file's density of phase
  ``s`` with the stopping-power matched scanner tables of ``ipao validate-dose``,
  :func:`.mcsquare.phantom_ct`);
* **pulled back to the reference phase** as the analytical engine does it
  (:func:`ipao.dose.generate.phase_matrix`): reference-phase row ``i`` takes phase ``s``'s
  dose at ``Phantom.pull_points(s, centre_i)``, the MC grid interpolated trilinearly there
  (:func:`trilinear_matrix`, the rule of :func:`ipao.evaluate.dose_comparison.sample_trilinear`);
  entries below ``rel_cutoff`` (3e-4) of the spot's largest entry are dropped; Gy per MU
  (MCsquare's eV/g per primary times the beam model's protons per MU and 1.602e-16);
* **resume**: each unit's pulled-back matrix is cached on disk by a hash of everything it
  depends on (MCsquare's inputs as :class:`.mcsquare.McsquareEngine` keys them, the pull-back
  points, the cut-off), so a killed run re-runs only the units it had not finished;
* **where**: locally one unit after the other, MCsquare's threads on the local cores
  (``threads``); or through an executor (``ipao generate --scheduler``: the Dask executor of
  ``ipao evaluate``, :class:`ipao.evaluate.dask_executor.DaskExecutor`), each worker running
  MCsquare on its own cores and writing the unit into the shared cache directory;
* **statistics** (provenance ``mc_*``, docs/data-format.md): primaries per spot, the per-voxel
  relative noise above half of a spot's maximum (:func:`noise_estimate`: a sample of spots run
  twice with independent seeds), MCsquare's version and binary, the base seed and every
  unit's seed (:func:`unit_seed`), the MC run time.

The beamlets, their sparse file and the unit cache: :mod:`.mc_beamlets`.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import scipy.sparse as sp

from ..core.errors import IpaoError
from .influence import DEFAULT_REL_CUTOFF
from .mc_beamlets import (
    Unit,
    UnitJob,
    _pull_digest,
    load_unit,
    noise_estimate,
    run_unit,
    run_unit_task,
    trilinear_matrix,
    unit_cache_file,
    unit_key,
    unit_seed,
)

#: the engine name (``ipao generate --engine``) and the file-name suffix it gives
ENGINE = "mcsquare"
#: defaults of ``ipao generate --engine mcsquare``
DEFAULT_PRIMARIES_PER_SPOT = 5000
DEFAULT_BATCH_SPOTS = 128
DEFAULT_SEED = 1
#: spots run twice for the noise estimate
NOISE_SPOTS = 6


# --------------------------------------------------------------------------- the whole file
@dataclass
class McSettings:
    """What ``ipao generate --engine mcsquare`` runs."""

    spots_from: Path
    plan: str = "4dro"
    primaries: int = DEFAULT_PRIMARIES_PER_SPOT
    batch_spots: int = DEFAULT_BATCH_SPOTS
    threads: int = 2
    seed: int = DEFAULT_SEED
    scheduler: str | None = None   # recorded; the caller makes the executor
    cache_dir: Path = Path("data/mc-cache")
    mcsquare_dir: Path | None = None
    noise_spots: int = NOISE_SPOTS
    phases: tuple[int, ...] | None = None   # None: all 10 (tests may restrict nothing else)
    progress: bool = True


@dataclass
class McReport:
    path: Path | None
    n_spots: int = 0
    n_units: int = 0
    units_cached: int = 0
    mc_seconds: float = 0.0
    total_seconds: float = 0.0
    noise: list[float] = field(default_factory=list)
    nnz: list[int] = field(default_factory=list)
    lines: list[str] = field(default_factory=list)


def mc_output_path(spots_from: str | Path, out_dir: str | Path) -> Path:
    """``<out_dir>/<stem>-mcsquare.h5``: the spot file's stem without an analytical engine's
    suffix (``P101.h5``, ``P101-pencil-v2.h5`` -> ``P101-mcsquare.h5``)."""
    from .engine import ENGINES

    stem = Path(spots_from).stem
    for e in sorted(ENGINES, key=len, reverse=True):
        if stem.endswith(f"-{e}"):
            stem = stem[: -len(e) - 1]
            break
    return Path(out_dir) / f"{stem}-{ENGINE}.h5"


def check_numbers(s: McSettings) -> None:
    """One-line errors for MC numbers that cannot run (primaries, batch, threads)."""
    if s.primaries < 10:
        raise IpaoError(f"--primaries-per-spot must be at least 10, got {s.primaries}")
    if s.batch_spots < 1:
        raise IpaoError(f"--batch-spots must be at least 1, got {s.batch_spots}")
    if s.threads < 1:
        raise IpaoError(f"--threads must be at least 1, got {s.threads}")


def check_settings(s: McSettings) -> None:
    """One-line errors for settings that cannot run (before anything is built or run)."""
    from ..core.store import list_plans

    check_numbers(s)
    path = Path(s.spots_from)
    if not path.is_file():
        raise IpaoError(f"--spots-from {path}: spot-data file not found")
    from ..core.store import read_spot_data

    if str(read_spot_data(path, matrices=False).provenance.get("stage", "")) == "import":
        raise IpaoError(f"--spots-from {path}: an imported patient; its pull maps are the "
                        "import's registration, which the file does not keep: run `ipao import "
                        "... --engine mcsquare` (docs/method.md §4.2)")
    if s.plan not in list_plans(path):
        raise IpaoError(f"--spots-from {path}: no plan '{s.plan}' stored, whose spots MC would "
                        f"compute (run `ipao optimize {path} -m {s.plan}` first)")


def _rebuild_phantom(meta, src: Path):
    """The phantom of a generated spot file, rebuilt from its configuration (for the pull
    mapping), checked against the file's voxel rows."""
    from ..core.config import load_phantom_config
    from ..model.phantom import build_phantom
    from .generate import dose_rows

    prov = meta.provenance
    try:
        cfg = load_phantom_config(str(prov.get("phantom", meta.name)))
    except IpaoError:
        raise IpaoError(f"{src}: phantom '{meta.name}' has no configuration to rebuild its "
                        "motion from (MC spot data needs a file made by `ipao generate`)") from None
    texture = prov.get("lung_texture_sd")
    if texture is not None and float(texture) != float(cfg.anatomy.get("lung_texture_sd", 0.0)):
        from ..model.anatomy import with_lung_texture
        cfg = with_lung_texture(cfg, float(texture))
    phantom = build_phantom(cfg, reference_phase=int(meta.reference_phase),
                            motion_factor=float(prov.get("motion_scale_factor", 1.0)))
    voxel_index, _, _ = dose_rows(phantom)
    if not np.array_equal(voxel_index, meta.voxel_index):
        raise IpaoError(f"{src}: its voxel rows differ from phantom '{cfg.name}' rebuilt now "
                        "(another configuration or ipao version); regenerate it first")
    return phantom


def subset_spots(table, index: np.ndarray):
    """The spot table's rows ``index`` (sorted), layers renumbered 0.. in order."""
    from ..core.store import SpotTable

    idx = np.asarray(index, np.int64)
    _, layer = np.unique(table.layer[idx], return_inverse=True)
    return SpotTable(field=table.field[idx].astype(np.int32), layer=layer.astype(np.int32),
                     energy_mev=table.energy_mev[idx].astype(float), y_cm=table.y_cm[idx].astype(float),
                     z_cm=table.z_cm[idx].astype(float))


@dataclass
class McSource:
    """What an MC spot file is computed from (the phantom's spot file, or an import's run):

    ``meta``: the analytical spot data the MC file copies its rows, ROIs, masks, density and
    breathing from (no matrices); ``spots``: the spot table MC computes (delivery order);
    ``cts``: each phase's :class:`.mcsquare.McsquareCT` (or a callable of the phase giving
    it); ``pull_points(s, centres)``: where reference-phase tissue is on phase ``s``;
    ``shifters``: each field's range shifter ``(wet_cm, distance_cm)``; ``provenance``: the
    MC file's provenance before the ``mc_*`` keys; ``label``: what the spots are, for the
    report."""

    meta: object
    spots: object
    cts: object
    pull_points: object
    isocentre_cm: tuple
    shifters: list
    provenance: dict
    label: str
    rel_cutoff: float = DEFAULT_REL_CUTOFF


def generate_mc_spot_data(settings: McSettings, out: str | Path, hu_calibration,
                          beam_model=None, executor=None, on_unit=None) -> McReport:
    """Write the MC spot file ``out`` (module docstring); returns its report.

    ``hu_calibration``: the CT calibration ipao's density is turned into HU with
    (:func:`ipao.dicom.hu_calibration.load_calibration`, as ``ipao validate-dose``).
    ``executor``: an object with ``run(fn, tasks)`` yielding ``(task, result)`` as they finish
    (the Dask executor of ``ipao evaluate``); None runs the units here one after the other.
    ``on_unit(done, total)`` is called after every finished unit (tests interrupt there).
    Nothing is written at ``out`` unless every unit finished (the file is written atomically
    by :func:`ipao.core.store.write_spot_data`); finished units stay in the cache.
    """
    from ..core.store import read_plan, read_spot_data
    from .mcsquare import find_mcsquare, phantom_ct
    from .mcsquare_io import DEFAULT_BANDS, range_shifters_of, read_materials

    s = settings
    t_start = time.perf_counter()
    check_settings(s)
    install = find_mcsquare(s.mcsquare_dir)
    src = Path(s.spots_from)
    meta = read_spot_data(src, matrices=False, extras=True)
    if meta.density is None:
        raise IpaoError(f"--spots-from {src}: no /geometry/density stored (MC needs each "
                        "phase's density)")
    plan = read_plan(src, s.plan, n_spots=meta.n_spots)
    keep = np.asarray(plan.spot_index, np.int64)
    iso = tuple(float(v) for v in str(meta.provenance.get("isocentre_cm", "")).split(",") if v)
    if len(iso) != 3:
        raise IpaoError(f"--spots-from {src}: no isocentre_cm in its provenance (made by "
                        "`ipao generate`?)")
    shifters = range_shifters_of(meta.provenance, len(meta.field_angles_deg), f"--spots-from {src}")
    phantom = _rebuild_phantom(meta, src)
    materials = read_materials(install.materials_dir, ["Water", *(n for n, _ in DEFAULT_BANDS)])
    grid = _grid_of(meta)

    def ct_of(ph):
        return phantom_ct(np.asarray(meta.density[ph], np.float32), grid, hu_calibration,
                          materials)

    prov = {k: v for k, v in meta.provenance.items()
            if k not in ("created_utc", "git_commit", "ipao_version", "source_hash", "stage",
                         "dose_engine_options")}
    prov.update(spots_from=str(src), spots_from_engine=str(meta.provenance.get("dose_engine",
                                                                                "pencil-v1")),
                spots_from_plan=s.plan, spots_from_n_spots=int(meta.n_spots),
                spots_from_identity=str(meta.provenance.get("created_utc", "")),
                mc_scanner="stopping power matched per band (ipao validate-dose, docs/method.md "
                           "§4.3), HU from the file's density by ipao's inverse calibration",
                mc_pullback="trilinear at Phantom.pull_points(s, reference-phase centres)")
    source = McSource(meta=meta, spots=subset_spots(meta.spots, keep), cts=ct_of,
                      pull_points=phantom.pull_points, isocentre_cm=iso, shifters=shifters,
                      provenance=prov, label=f"plan '{s.plan}' of {s.spots_from}",
                      rel_cutoff=float(meta.provenance.get("rel_cutoff", DEFAULT_REL_CUTOFF)))
    return compute_mc_spot_file(source, s, out, install, beam_model, executor, on_unit, t_start)


def _grid_of(meta):
    from ..model.geometry import Grid

    return Grid(tuple(meta.grid_shape), float(meta.voxel_size_cm), tuple(meta.origin_cm))


def compute_mc_spot_file(source: McSource, s: McSettings, out: str | Path, install,
                         beam_model=None, executor=None, on_unit=None,
                         t_start: float | None = None) -> McReport:
    """The MC spot file of ``source`` (:class:`McSource`): the units (phase, field, batch of
    spots), run (unless cached) here or through ``executor``, gathered from the cache and
    written atomically at ``out``, with the ``mc_*`` statistics in its provenance (module
    docstring). Shared by the phantom's path (:func:`generate_mc_spot_data`) and the import's
    (:func:`ipao.dicom.spot_import.import_dicom` with ``mc``)."""
    from ..core.progress import progress_bar
    from ..core.provenance import provenance
    from ..core.store import SpotData, write_spot_data
    from ..dose import load_default_beam_model

    t_start = time.perf_counter() if t_start is None else t_start
    meta, spots = source.meta, source.spots
    bm = beam_model if beam_model is not None else load_default_beam_model()
    grid = _grid_of(meta)
    n_phases = meta.density.shape[0]
    phases = tuple(range(n_phases)) if s.phases is None else tuple(s.phases)
    angles = np.asarray(meta.field_angles_deg, float)
    iso = tuple(source.isocentre_cm)
    rel_cutoff = float(source.rel_cutoff)
    cache_dir = Path(s.cache_dir)

    def ct_of(ph):
        return source.cts(ph) if callable(source.cts) else source.cts[ph]

    # -- the units: (phase, field, batch of the field's spots)
    cts, pulls, digests = {}, {}, {}
    jobs: list[tuple[UnitJob, str]] = []
    for ph in phases:
        cts[ph] = ct_of(ph)
        pulls[ph] = trilinear_matrix(grid, source.pull_points(ph, grid.centres(meta.voxel_index)))
        digests[ph] = _pull_digest(pulls[ph])
        for f in range(len(angles)):
            sel = np.flatnonzero(spots.field == f)
            for b, start in enumerate(range(0, sel.size, s.batch_spots)):
                idx = sel[start:start + s.batch_spots]
                unit = Unit(ph, f, b, idx, unit_seed(s.seed, ph, f, b))
                job = _job(unit, s, install, bm, cts[ph], grid, angles[f], iso, spots,
                           pulls[ph], rel_cutoff, cache_dir, source.shifters[f])
                jobs.append((job, unit_key(job, digests[ph])))
    # the noise estimate: a few spots of the reference phase run twice on the grid
    ref = int(meta.reference_phase)
    rng = np.random.default_rng(int(s.seed))
    n_noise = min(int(s.noise_spots), len(spots))
    noise_idx = np.sort(rng.choice(len(spots), n_noise, replace=False)) if n_noise else np.zeros(0, int)
    noise_jobs = []
    if n_noise and ref in cts:
        for f in np.unique(spots.field[noise_idx]):
            idx = noise_idx[spots.field[noise_idx] == f]
            for kind in (1, 2):
                unit = Unit(ref, int(f), 0, idx, unit_seed(s.seed, ref, int(f), 0, kind), kind)
                job = _job(unit, s, install, bm, cts[ref], grid, angles[f], iso, spots, None,
                           rel_cutoff, cache_dir, source.shifters[int(f)])
                noise_jobs.append((job, unit_key(job, "grid")))
    all_jobs = jobs + noise_jobs
    report = McReport(path=None, n_spots=len(spots), n_units=len(jobs))
    todo = [(j, k) for j, k in all_jobs if not unit_cache_file(cache_dir, k).is_file()]
    report.units_cached = len(all_jobs) - len(todo)
    bar = progress_bar(total=len(all_jobs), initial=report.units_cached,
                       desc=f"MCsquare beamlets {meta.name}", unit="unit", disable=not s.progress)
    done = report.units_cached
    try:
        for info in _execute(todo, executor):
            done += 1
            bar.set_postfix(phase=info["phase"], field=info["field"], batch=info["batch"])
            bar.update(1)
            if on_unit is not None:
                on_unit(done, len(all_jobs))
    finally:
        bar.close()

    # -- gather: every unit from the cache
    def unit_matrix(job, key):
        hit = load_unit(unit_cache_file(cache_dir, key))
        if hit is None:
            raise IpaoError(f"MC unit phase {job.unit.phase} field {job.unit.field} batch "
                            f"{job.unit.batch} is missing from the cache {cache_dir}")
        return hit[0]

    noise_mats = [unit_matrix(j, k) for j, k in noise_jobs]
    report.noise = [v for a, b in zip(noise_mats[0::2], noise_mats[1::2], strict=True)
                    for v in noise_estimate(a, b)]
    by_phase: dict[int, list] = {ph: [] for ph in phases}
    for job, key in jobs:
        by_phase[job.unit.phase].append((job, key))

    def phase_mats():
        for ph in phases:
            blocks = []
            for job, key in by_phase[ph]:
                m = unit_matrix(job, key)
                blocks.append((job.unit.spots, m))
            order = np.concatenate([ix for ix, _ in blocks])
            mat = sp.hstack([m for _, m in blocks], format="csc")
            mat = sp.csc_array(mat[:, np.argsort(order)], dtype=np.float32)
            mat.sort_indices()
            report.nnz.append(int(mat.nnz))
            yield mat

    prov = dict(source.provenance)
    prov.update(_provenance(s, install, report, source.shifters))
    prov["stage"] = source.provenance.get("stage", "generate")
    data = SpotData(
        name=meta.name, grid_shape=tuple(meta.grid_shape), voxel_size_cm=float(meta.voxel_size_cm),
        origin_cm=tuple(meta.origin_cm), voxel_index=meta.voxel_index,
        voxel_volume=meta.voxel_volume, rois=meta.rois, spots=spots, dose_influence=[],
        reference_phase=int(meta.reference_phase), mean_period_s=float(meta.mean_period_s),
        sd_period_s=float(meta.sd_period_s), field_angles_deg=angles, roi_masks=meta.roi_masks,
        density=meta.density, provenance=provenance(**prov))
    if s.phases is not None and len(phases) != n_phases:
        raise IpaoError("a spot file needs all phases; --phases is for the noise estimate only")
    # per-unit statistics need the metas: read them first (cheap: the cache's json)
    unit_meta = [load_unit(unit_cache_file(cache_dir, k))[1] for _, k in jobs]
    data.provenance.update(_unit_provenance(unit_meta))
    path = write_spot_data(out, data, phases=phase_mats())
    report.path = Path(path)
    report.mc_seconds = float(sum(m.get("seconds", 0.0) for m in unit_meta))
    report.total_seconds = time.perf_counter() - t_start
    report.lines = _report_lines(report, source.label, s, data)
    return report


def _job(unit: Unit, s: McSettings, install, bm, ct, grid, angle, iso, spots, pull, rel_cutoff,
         cache_dir, shifter=(0.0, 30.0)) -> UnitJob:
    idx = unit.spots
    wet, dist = shifter
    return UnitJob(unit=unit, mcsquare_dir=str(install.root), beam_model=bm, hu=ct.hu,
                   calibration=ct.calibration, grid=grid, gantry_deg=float(angle),
                   isocentre_cm=tuple(iso), energy_mev=spots.energy_mev[idx],
                   y_cm=spots.y_cm[idx], z_cm=spots.z_cm[idx], primaries=int(s.primaries),
                   threads=int(s.threads), pull=pull, rel_cutoff=float(rel_cutoff),
                   cache_dir=str(cache_dir), range_shifter_wet_cm=float(wet),
                   range_shifter_distance_cm=float(dist))


def _execute(todo: list, executor=None):
    """Run the units: one after the other here, or through ``executor``."""
    if not todo:
        return
    if executor is not None:
        for _, info in executor.run(run_unit_task, todo):
            yield info
        return
    for job, key in todo:
        yield run_unit(job, key)


def _provenance(s: McSettings, install, report: McReport, shifters) -> dict:
    rs = any(w > 0 for w, _ in shifters)
    return {"stage": "generate", "dose_engine": ENGINE,
            "dose_engine_options": (f"primaries_per_spot={int(s.primaries)},"
                                    f"batch_spots={int(s.batch_spots)},beamlet_mode=1"),
            "mc_range_shifter": ("MCsquare's own slab per field: Water at 1 g/cm3, the file's "
                                 "range_shifter_wet_cm at range_shifter_distance_cm "
                                 "(docs/method.md §4.3)") if rs else None,
            "mc_engine": "MCsquare", "mc_version": install.version,
            "mc_binary": install.binary.name, "mc_primaries_per_spot": int(s.primaries),
            "mc_seed": int(s.seed),
            "mc_seed_rule": "unit_seed(seed, phase, field, batch, kind) = 1 + (seed*1000003 + "
                            "7919*(((phase*16+field)*4096+batch)*4+kind)) mod 2147483645",
            "mc_threads": int(s.threads), "mc_batch_spots": int(s.batch_spots),
            "mc_executor": f"dask {s.scheduler}" if s.scheduler else "local, one unit at a time",
            "mc_noise_spots": int(len(report.noise)),
            "mc_noise_rel_half_max": float(np.nanmedian(report.noise)) if report.noise else None,
            "mc_noise_rel_half_max_by_spot": ",".join(f"{v:.4f}" for v in report.noise) or None,
            "mc_noise_method": "median over spots of std(a - b) / sqrt(2) / mean over the voxels "
                               "at or above half the spot's maximum, two runs of independent "
                               "seeds (kinds 1, 2) on the reference phase's grid"}


def _unit_provenance(unit_meta: list[dict]) -> dict:
    secs = [float(m.get("seconds", 0.0)) for m in unit_meta]
    return {"mc_units": len(unit_meta), "mc_seconds": float(sum(secs)),
            "mc_unit_seeds": ",".join(str(int(m["seed"])) for m in unit_meta),
            "mc_primaries_total": int(sum(int(m["primaries"]) * int(m["n_spots"])
                                          for m in unit_meta))}


def _report_lines(report: McReport, label: str, s: McSettings, data) -> list[str]:
    noise = np.asarray(report.noise, float)
    lines = [f"MC spot data {data.name}: {report.n_spots} spots ({label}), "
             f"{report.n_units} units ({report.units_cached} from the cache), "
             f"{s.primaries} primaries per spot",
             f"  MCsquare time {report.mc_seconds:.0f} s (sum over units), total "
             f"{report.total_seconds:.0f} s"]
    if noise.size:
        lines.append(f"  per-voxel relative noise above half max (median of {noise.size} spots, "
                     f"two seeds): {100 * np.nanmedian(noise):.1f} %")
    for ph, nnz in enumerate(report.nnz):
        lines.append(f"  phase {ph}: nnz {nnz:>11,d}")
    if report.path is not None:
        lines.append(f"  wrote {report.path}")
    return lines


