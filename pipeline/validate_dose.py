"""``ipao validate-dose``: ipao's dose engine measured against Monte Carlo (MCsquare).

The reference measurement of issue 35 (docs/method.md §4.3) as a command, on any spot file
that stores its density: at the reference phase,

1. a sample of spots per field by where the central axis stops
   (:mod:`ipao.evaluate.spot_sample`), each computed by ipao's engine (its own per-field
   influence function, :func:`ipao.dose.field_dose_influence`, on the full grid, so a changed
   engine is measured without regenerating the file) and by MCsquare, in the phantom and in a
   water box of the same grid; per spot: R80 of the laterally integrated and of the
   central-axis depth dose (geometric and water-equivalent), sigma at the peak, the peak
   height, entrance and integral of the laterally integrated depth dose, gamma 3 %/3 mm and
   2 %/2 mm (MC the reference), the CTV integral dose;
   A field with a range shifter (the file's provenance ``range_shifter_wet_cm``) has it on
   both sides: ipao's engine through its beam model
   (:meth:`ipao.dose.BeamModel.with_range_shifter`), MCsquare as its own water slab at the
   same distance (:class:`ipao.dose.mcsquare_io.RangeShifterSlab`);
2. a stored plan (default 4DRO) per field and in sum: CTV D98 / D50 / D2 / mean
   (:mod:`ipao.evaluate.metrics`), the MC/ipao dose ratio by depth inside the CTV surface,
   gamma; with ``plan_in_water`` the plan in the water box too (its high-dose ratio, gamma).

MC doses are cached by a hash of their inputs (:class:`ipao.dose.mcsquare.McsquareEngine`):
re-running with a changed analytical engine runs no Monte Carlo. Every random number comes
from ``seed``: the spot sample's generator and each MCsquare run's ``RNG_Seed``
(:func:`run_seed`).

Outputs (``out_dir``, default ``results/mc``): ``<name>_spots.csv``, ``<name>_plan.csv``,
``<name>_plan_depth.csv``, ``<name>_mc.json`` (MC statistics, matching residuals,
provenance), ``<name>_summary.md`` and ``<name>_mc.png``. Columns: docs/results-format.md.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from .core.errors import IpaoError

ENGINES = ("mcsquare",)
#: the reference measurement's settings
DEFAULT_SPOTS_PER_FIELD = 16
DEFAULT_PRIMARIES = 200_000
DEFAULT_PLAN_PRIMARIES = 12_000_000


@dataclass
class ValidateSettings:
    """What ``ipao validate-dose`` runs (defaults: the reference measurement's)."""

    engine: str = "mcsquare"
    spots_per_field: int = DEFAULT_SPOTS_PER_FIELD
    spot_fields: tuple[float, ...] | None = None   # None: the fields along a grid axis
    primaries: int = DEFAULT_PRIMARIES
    plan: str | None = "4dro"
    plan_primaries: int = DEFAULT_PLAN_PRIMARIES
    plan_in_water: bool = False
    threads: int = 2
    seed: int = 1
    out_dir: Path = Path("results/mc")
    cache_dir: Path | None = Path("data/mc-cache")
    mcsquare_dir: Path | None = None
    ipao_engine: str | None = None
    beam_model: Path | None = None
    progress: bool = True


@dataclass
class ValidateReport:
    name: str
    outputs: list[Path] = field(default_factory=list)
    lines: list[str] = field(default_factory=list)


def run_seed(seed: int, kind: str, index: int) -> int:
    """MCsquare's ``RNG_Seed`` of one run: a fixed function of the command's seed, the run's
    kind (``spot-phantom``, ``spot-water``, ``plan-phantom``, ``plan-water``) and its index (the
    spot's index in the file, the field's), in 1 .. 2^31 - 2 (0 would seed from the clock)."""
    k = ("spot-phantom", "spot-water", "plan-phantom", "plan-water").index(kind)
    return 1 + (int(seed) * 1_000_003 + 4 * int(index) + k) % 2_147_483_645


def _isocentre(data) -> np.ndarray:
    raw = data.provenance.get("isocentre_cm")
    try:
        iso = np.array([float(v) for v in str(raw).split(",")])
    except ValueError:
        iso = np.zeros(0)
    if iso.shape != (3,):
        raise IpaoError(f"{data.name}: the spot file records no isocentre_cm (made by ipao "
                        "generate or import); validate-dose needs it to aim the spots")
    return iso


def _engine_call(ipao_engine: str | None):
    """The analytical engine: :func:`ipao.dose.field_dose_influence`, with ``engine=`` when a
    variant is named (a one-line error when this ipao's engine has no such choice)."""
    from .dose import field_dose_influence

    if ipao_engine is None:
        return field_dose_influence

    def call(*args, **kwargs):
        try:
            return field_dose_influence(*args, engine=ipao_engine, **kwargs)
        except TypeError as exc:
            if "engine" in str(exc):
                raise IpaoError(f"--ipao-engine {ipao_engine}: this ipao's dose engine has no "
                                "engine choice") from None
            raise
        except ValueError as exc:
            raise IpaoError(f"--ipao-engine {ipao_engine}: {exc}") from None
    return call


def validate_dose(path: str | Path, settings: ValidateSettings, observe=None) -> ValidateReport:
    """Run the comparison on spot file ``path`` (module docstring); one-line
    :class:`IpaoError` for an unknown engine, a missing file, a missing plan, a file without
    density, or a missing MCsquare."""
    from .core.progress import progress_bar
    from .core.store import list_plans, read_plan, read_spot_data
    from .dicom.hu_calibration import load_calibration
    from .dose import BeamModel, load_default_beam_model, rsp_from_density
    from .dose.mcsquare import McsquareEngine, find_mcsquare, phantom_ct, water_ct
    from .dose.mcsquare_io import DEFAULT_BANDS, range_shifters_of, read_materials
    from .model.geometry import Grid

    s = settings
    if s.engine not in ENGINES:
        raise IpaoError(f"--engine {s.engine}: unknown reference engine (known: {', '.join(ENGINES)})")
    path = Path(path)
    if not path.is_file():
        raise IpaoError(f"{path}: spot-data file not found")
    for what, v in (("--primaries", s.primaries), ("--plan-primaries", s.plan_primaries),
                    ("--threads", s.threads)):
        if v < 1:
            raise IpaoError(f"{what} must be at least 1, got {v}")
    if s.plan is not None and s.plan not in list_plans(path):
        raise IpaoError(f"{path}: no plan '{s.plan}' stored (run `ipao optimize {path} -m "
                        f"{s.plan}`, or give --no-plan)")
    install = find_mcsquare(s.mcsquare_dir)
    t_start = time.perf_counter()
    data = read_spot_data(path, matrices=True, extras=True)
    if data.density is None:
        raise IpaoError(f"{path}: no /geometry/density stored; validate-dose needs the density")
    ref = int(data.reference_phase)
    grid = Grid(tuple(data.grid_shape), float(data.voxel_size_cm), tuple(data.origin_cm))
    density = np.asarray(data.density[ref], np.float32)
    rsp = rsp_from_density(density)
    ctv = _ctv_mask(data, grid)
    iso = _isocentre(data)
    bm = BeamModel.from_toml(s.beam_model) if s.beam_model is not None else _file_beam_model(
        data, load_default_beam_model)
    rel_cutoff = float(data.provenance.get("rel_cutoff", 3e-4))
    influence = _engine_call(s.ipao_engine)
    materials = read_materials(install.materials_dir, ["Water", *(n for n, _ in DEFAULT_BANDS)])
    hu_cal = load_calibration()
    cts = {"phantom": phantom_ct(density, grid, hu_cal, materials),
           "water": water_ct(grid, materials)}
    rsps = {"phantom": rsp, "water": np.ones(grid.shape, np.float32)}
    angles = np.asarray(data.field_angles_deg, float)
    shifters = range_shifters_of(data.provenance, len(angles), str(path))
    spot_fields = _spot_fields(angles, s.spot_fields)
    report = ValidateReport(name=data.name)
    cache = None if s.cache_dir is None else Path(s.cache_dir)

    from .evaluate.spot_sample import classify_field, sample_spots

    stops = []
    for f in spot_fields:
        sel = np.flatnonzero(data.spots.field == f)
        stops += classify_field(grid, rsp, density, ctv, angles[f], iso, sel, data.spots.y_cm[sel],
                                data.spots.z_cm[sel], data.spots.energy_mev[sel])
    sample = sample_spots(stops, data.spots.field, spot_fields, s.spots_per_field, s.seed) \
        if s.spots_per_field > 0 else []
    plan = read_plan(path, s.plan) if s.plan is not None else None
    n_plan_fields = len(angles) if plan is not None else 0
    n_runs = 2 * len(sample) + n_plan_fields * (2 if s.plan_in_water else 1)
    bar = progress_bar(total=n_runs, desc=f"MCsquare {data.name}", unit="run",
                       disable=not s.progress)
    from .evaluate.engine_comparison import compare_plan, compare_spots

    with McsquareEngine(install, bm, s.threads, cache) as mc:
        spot_rows, examples, spot_check = compare_spots(
            data, grid, angles, iso, sample, cts, rsps, ctv, bm, rel_cutoff, influence, mc, s,
            bar, run_seed, shifters, observe)
        plan_rows, depth_rows, plan_extra = [], [], {}
        if plan is not None:
            plan_rows, depth_rows, plan_extra = compare_plan(
                data, grid, angles, iso, plan, cts, rsps, ctv, bm, rel_cutoff, influence, mc,
                s, bar, run_seed, shifters)
        bar.close()
        runs = [r.stats() for r in mc.runs]
    report.outputs = _write_outputs(data, s, spot_rows, plan_rows, depth_rows, examples,
                                    plan_extra, runs, install, materials, hu_cal, cts,
                                    spot_check, time.perf_counter() - t_start)
    report.lines = _summary_lines(data.name, spot_rows, plan_rows, depth_rows, runs, spot_check,
                                  plan_extra)
    return report


def _ctv_mask(data, grid) -> np.ndarray:
    masks = data.roi_masks or {}
    if "CTV" in masks:
        return np.asarray(masks["CTV"], bool)
    m = np.zeros(grid.n_voxels, bool)
    m[data.voxel_index[data.rois["CTV"]]] = True
    return m.reshape(grid.shape)


def _file_beam_model(data, default):
    from .dose import BeamModel

    src = data.provenance.get("beam_model_source")
    if src and Path(str(src)).is_file():
        try:
            return BeamModel.from_toml(str(src))
        except IpaoError:
            pass
    return default()


def _spot_fields(angles: np.ndarray, chosen) -> list[int]:
    """Field indices of the spot sample: the given angles, else the fields along a grid axis
    (a multiple of 90 degrees), else all."""
    if chosen:
        out = []
        for a in chosen:
            hit = np.flatnonzero(np.isclose(angles, float(a)))
            if hit.size == 0:
                raise IpaoError(f"--spot-fields: no field at {a:g} degrees (fields: "
                                f"{', '.join(f'{v:g}' for v in angles)})")
            out.append(int(hit[0]))
        return out
    axial = [f for f, a in enumerate(angles) if np.isclose(a % 90.0, 0.0) or np.isclose(a % 90.0, 90.0)]
    return axial or list(range(len(angles)))


def _engine_label(engine) -> str:
    """How the analytical engine is recorded: its name, or for options given in code (the
    halo's commissioning) the name with the options."""
    if engine is None:
        return "default"
    if isinstance(engine, str):
        return engine
    return f"{engine.name} ({engine.provenance()['dose_engine_options']})"


def _write_outputs(data, s: ValidateSettings, spot_rows, plan_rows, depth_rows, examples,
                   plan_extra, runs, install, materials, hu_cal, cts, spot_check,
                   seconds) -> list[Path]:
    import pandas as pd

    from .core.atomic import atomic_output, write_frame_atomic
    from .core.provenance import provenance
    from .dose.mcsquare_io import stopping_power_residuals

    out = Path(s.out_dir)
    name = data.name
    prov = provenance(stage="validate-dose", spot_file=str(data.name), engine=s.engine,
                      ipao_engine=_engine_label(s.ipao_engine), seed=int(s.seed))
    if data.provenance.get("range_shifter_wet_cm"):
        prov["range_shifter_wet_cm"] = str(data.provenance["range_shifter_wet_cm"])
        prov["range_shifter_distance_cm"] = float(data.provenance.get(
            "range_shifter_distance_cm", 30.0))
        prov["range_shifter_mc"] = "MCsquare's own slab: Water at 1 g/cm3, WET and distance as ipao's"
    header = " ".join(f"{k}={v}" for k, v in prov.items() if k in ("ipao_version", "source_hash",
                                                                    "git_commit", "seed"))
    written = []
    for rows, stem in ((spot_rows, "spots"), (plan_rows, "plan"), (depth_rows, "plan_depth")):
        if rows:
            p = out / f"{name}_{stem}.csv"
            write_frame_atomic(p, pd.DataFrame(rows), header_comment=header)
            written.append(p)
    cal = cts["phantom"].calibration
    hu = {"Air": -1000.0, "Lung": float(hu_cal.hu_of_density(0.26)),
          "Muscle_Skeletal": float(hu_cal.hu_of_density(1.04)),
          "Bone_Cortical": float(hu_cal.hu_of_density(1.75))}
    residuals = stopping_power_residuals(cal, materials, hu_cal.rsp, hu)
    density_match = [{"material": n, "hu": h, "ipao_density": float(hu_cal.density(h)),
                      "mcsquare_density": float(cal.density(h)),
                      "residual": float(cal.density(h) / hu_cal.density(h) - 1.0)}
                     for n, h in hu.items()]
    mc_runs = [r for r in runs if not r["cached"]]
    stats = {
        "provenance": prov,
        "mcsquare": {"version": install.version, "binary": install.binary.name,
                     "threads": s.threads, "wheel": "opentps-core==2.0.0",
                     "dose_to_water": "OnlineSPR", "stopping_power_table": "G4_Stop_Pow.dat"},
        "settings": {**{k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(s).items()
                        if k not in ("progress",)}, "ipao_engine": _engine_label(s.ipao_engine)},
        "runs": runs,
        "spot_runs": _run_summary([r for r in runs if r["label"].startswith("spot")]),
        "plan_runs": _run_summary([r for r in runs if r["label"].startswith("plan")]),
        "mc_seconds_this_call": float(sum(r["seconds"] for r in mc_runs)),
        "wall_seconds": float(seconds),
        "stored_columns_check": spot_check,
        "plan_check": plan_extra.get("check", {}),
        "stopping_power_residuals": residuals,
        "density_match": density_match,
        "scanner_bands": [{"material": n, "lowest_hu": h} for n, h in
                          zip(cal.band_name, cal.band_hu, strict=True)],
    }
    p = out / f"{name}_mc.json"
    with atomic_output(p) as fh:
        json.dump(stats, fh, indent=1, default=float)
    written.append(p)
    p = out / f"{name}_summary.md"
    with atomic_output(p) as fh:
        fh.write(_summary_markdown(name, spot_rows, plan_rows, depth_rows, stats, header))
    written.append(p)
    if examples or depth_rows:
        from .report.mc_figure import plot_mc_comparison

        p = out / f"{name}_mc.png"
        plot_mc_comparison(examples, depth_rows, p, title=f"{name}: ipao against MCsquare "
                           f"({header})")
        written.append(p)
    return written


def _run_summary(runs: list[dict]) -> dict:
    if not runs:
        return {}
    unc = np.array([r["uncertainty_percent"] for r in runs], float)
    sec = np.array([r["seconds"] for r in runs], float)
    return {"n": len(runs), "primaries": sorted({int(r["primaries"]) for r in runs}),
            "uncertainty_percent_min": float(np.nanmin(unc)),
            "uncertainty_percent_max": float(np.nanmax(unc)),
            "uncertainty_percent_median": float(np.nanmedian(unc)),
            "seconds_total": float(sec.sum()), "seconds_median": float(np.median(sec)),
            "cached": int(sum(r["cached"] for r in runs))}


def _fmt_range(v, signed: bool = True) -> str:
    v = np.asarray([x for x in v if x is not None and np.isfinite(x)], float)
    if v.size == 0:
        return "-"
    f = "{:+.3g}" if signed else "{:.3g}"
    return (f"median {f.format(np.median(v))} ({f.format(v.min())} to {f.format(v.max())}; "
            f"n={v.size})")


def _pct(ratio) -> str:
    return f"{100 * (ratio - 1):+.1f} %" if ratio is not None and np.isfinite(ratio) else "-"


def _num(v, fmt: str = "{:.2f}") -> str:
    return fmt.format(v) if v is not None and np.isfinite(v) else "-"


def _medium(rows, medium):
    return [r for r in rows if r["medium"] == medium]


def _summary_lines(name, spot_rows, plan_rows, depth_rows, runs, spot_check, plan_extra):
    lines = [f"{name}: {len(_medium(spot_rows, 'phantom'))} spots, "
             f"{sum(1 for r in runs if not r['cached'])} MC runs "
             f"({sum(1 for r in runs if r['cached'])} from the cache)"]
    for medium in ("water", "phantom"):
        rows = _medium(spot_rows, medium)
        if rows:
            lines.append(f"  {medium:<7} R80 (IDD, WE) ipao-MC mm {_fmt_range([r['r80_idd_we_diff_mm'] for r in rows])}")
            lines.append(f"  {medium:<7} sigma at peak ipao/MC {_fmt_range([r['sigma_ratio'] for r in rows], False)}")
            lines.append(f"  {medium:<7} peak height ipao/MC-1 {_fmt_range([r['peak_ratio'] - 1 for r in rows])}")
    for r in plan_rows:
        if r["medium"] == "phantom" and r["field"] == "sum":
            lines.append(f"  plan {r['plan']}: CTV D98 ipao/MC-1 {_pct(r['d98_ratio'])}, "
                         f"D50 {_pct(r['d50_ratio'])}, D2 {_pct(r['d2_ratio'])}, "
                         f"mean {_pct(r['mean_ratio'])}")
    if depth_rows:
        lines.append("  MC/ipao by depth inside the CTV: " + ", ".join(
            f"{r['depth_lo_mm']:g}-{r['depth_hi_mm']:g} mm {r['ratio']:.3f}" for r in depth_rows))
    if spot_check:
        lines.append(f"  ipao's engine now against the stored phase columns: max |diff| "
                     f"{spot_check.get('max_rel_diff', float('nan')):.1e} of each column's maximum")
    return lines


def _summary_markdown(name, spot_rows, plan_rows, depth_rows, stats, header) -> str:
    out = [f"# {name}: ipao's pencil beam against MCsquare", "", f"`{header}`", "",
           "Written by `ipao validate-dose` (docs/method.md §4.3); columns in "
           "docs/results-format.md. ipao minus or over MC.", "",
           "| figure | water | phantom |", "|---|---|---|"]
    w, p = _medium(spot_rows, "water"), _medium(spot_rows, "phantom")

    def both(key, f=lambda v: v, signed=True):
        return (f"| {_fmt_range([f(r[key]) for r in w], signed)} | "
                f"{_fmt_range([f(r[key]) for r in p], signed)} |")

    out.append("| R80 of the laterally integrated depth dose, water-equivalent (mm) " + both("r80_idd_we_diff_mm"))
    out.append("| R80 of the laterally integrated depth dose, geometric (mm) " + both("r80_idd_diff_mm"))
    out.append("| central-axis R80, water-equivalent (mm) " + both("r80_cax_we_diff_mm"))
    out.append("| sigma at the Bragg peak (ratio) " + both("sigma_ratio", signed=False))
    out.append("| laterally integrated peak height (ratio - 1) " + both("peak_ratio", lambda v: v - 1))
    out.append("| entrance, WE 1-3 cm (ratio - 1) " + both("entrance_ratio", lambda v: v - 1))
    out.append("| integral (ratio - 1) " + both("integral_ratio", lambda v: v - 1))
    out.append("| gamma 3 %/3 mm (%) " + both("gamma_3_3", signed=False))
    out.append("| gamma 2 %/2 mm (%) " + both("gamma_2_2", signed=False))
    out.append("| CTV integral dose (ratio) " + both("ctv_integral_ratio", signed=False))
    into = [r["ctv_integral_ratio"] for r in p if r["class"] in ("ctv", "lung-beyond")]
    out.append(f"| CTV integral dose (ratio), spots stopping in or beyond the CTV | - | "
               f"{_fmt_range(into, False)} |")
    if p:
        out += ["", "Phantom spots by where the central axis stops:", "",
                "| class | spots | lung path (cm) | sigma at the peak (ratio) | R80 IDD, WE (mm) "
                "| central-axis R80, WE (mm) | gamma 2 %/2 mm (%) |", "|---|---|---|---|---|---|---|"]
        for c in dict.fromkeys(r["class"] for r in p):
            rows = [r for r in p if r["class"] == c]
            lung = [r["lung_path_cm"] for r in rows]
            out.append(f"| {c} | {len(rows)} | {min(lung):.1f}-{max(lung):.1f} | "
                       f"{_fmt_range([r['sigma_ratio'] for r in rows], False)} | "
                       f"{_fmt_range([r['r80_idd_we_diff_mm'] for r in rows])} | "
                       f"{_fmt_range([r['r80_cax_we_diff_mm'] for r in rows])} | "
                       f"{_fmt_range([r['gamma_2_2'] for r in rows], False)} |")
    for what, a, b in (("laterally integrated", "double_peak_ipao", "double_peak_mc"),
                       ("central-axis", "double_peak_cax_ipao", "double_peak_cax_mc")):
        flagged = [r["spot"] for r in p if r.get(a) or r.get(b)]
        if flagged:
            out.append("")
            out.append(f"Spots whose {what} depth dose has two separate parts above 80 % (R80 "
                       f"ill-defined) in the phantom: {flagged}.")
    if plan_rows:
        out += ["", "| plan, field | medium | D98 | D50 | D2 | mean | high-dose ratio | gamma 3/3 (CTV) | gamma 2/2 (CTV) |",
                "|---|---|---|---|---|---|---|---|---|"]
        for r in plan_rows:
            out.append(f"| {r['plan']} {r['field']} | {r['medium']} | "
                       + " | ".join(_pct(r[k]) for k in
                                    ("d98_ratio", "d50_ratio", "d2_ratio", "mean_ratio"))
                       + f" | {_num(r['high_dose_ratio'], '{:.3f}')} | {_num(r['gamma_3_3'])} "
                       f"({_num(r['gamma_3_3_ctv'])}) | {_num(r['gamma_2_2'])} "
                       f"({_num(r['gamma_2_2_ctv'])}) |")
    if depth_rows:
        out += ["", "MC/ipao by depth inside the CTV surface: " + ", ".join(
            f"{r['depth_lo_mm']:g}-{r['depth_hi_mm']:g} mm {r['ratio']:.3f}" for r in depth_rows)]
    sr, pr = stats["spot_runs"], stats["plan_runs"]
    out += ["", "## Monte Carlo", "",
            f"MCsquare {stats['mcsquare']['version']} ({stats['mcsquare']['binary']}, "
            f"{stats['mcsquare']['threads']} threads, dose to water by OnlineSPR)."]
    for what, r in (("spots", sr), ("plan fields", pr)):
        if r:
            out.append(f"- {what}: {r['n']} runs of {', '.join(f'{p:.3g}' for p in r['primaries'])} "
                       f"primaries; MCsquare's noise (mean relative sd above half the maximum) "
                       f"{r['uncertainty_percent_min']:.2f}-{r['uncertainty_percent_max']:.2f} % "
                       f"(median {r['uncertainty_percent_median']:.2f} %); "
                       f"{r['seconds_total']:.0f} s of MC ({r['cached']} runs from the cache)")
    return "\n".join(out) + "\n"
