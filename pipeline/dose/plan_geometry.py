"""Plan geometry: fields, lateral spot grid and energy layers for a moving lung target.

Per field (coplanar gantry angle from the ``[plan]`` table):

* the scanning target is the ITV (union of the CTV over the 10 phases) expanded isotropically
  by ``target_margin_cm`` and clipped to the body;
* spots sit on a regular beam's-eye-view grid of pitch ``spot_spacing_cm`` anchored at the
  isocentre (the reference-phase CTV centroid); each grid node's central axis is sampled every
  half voxel and a ray exists where a sample falls in a target voxel (nearest voxel);
* each ray's water-equivalent depth range is the minimum and maximum WEPL of its in-target
  samples over all 10 phases (RSP of each phase, :func:`ipao.dose.wepl_at_points`);
* energy layers are spaced ``layer_spacing_cm`` in water-equivalent depth, from the deepest
  depth of the field up; a layer keeps the rays whose depth range, widened by half a layer
  spacing each side, contains the layer depth (so every ray gets at least one spot);
* the layer depth is the CSDA range, i.e. the distal 80 % point of the Bragg peak; the energy
  is :func:`ipao.dose.energy_from_range` of it (of the depth plus the range shifter's
  thickness when the field has one);
* range shifter (:mod:`ipao.dose.range_shifter`): ``range_shifter_wet_cm`` gives one per field
  (0: none) at ``range_shifter_distance_cm`` from the isocentre; with ``auto_range_shifter``
  (the import) a field whose shallowest layer lies above the lowest energy's range gets the
  thinnest slab in steps of :data:`ipao.dose.range_shifter.AUTO_STEP_CM` that brings it in.
  A layer deeper than the highest energy's range is refused either way.

Spots are put in delivery order by :func:`ipao.delivery.delivery_order` (field by field, energy
high -> low, serpentine rows along y) and numbered with a global layer index.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ..core.config import PhantomConfig, build, check
from ..core.errors import ConfigError
from ..model.delivery import delivery_order
from ..model.geometry import beam_direction, beam_lateral_axes
from ..model.motion import N_PHASES
from ..model.phantom import Phantom, expand_mask


@dataclass(frozen=True)
class PlanConfig:
    """The ``[plan]`` table of a phantom file. Angles degrees, lengths cm (water-equivalent
    cm for depths)."""

    gantry_deg: tuple[float, ...] = field(default=(180.0, 225.0, 270.0), metadata=check(0.0, 360.0))
    spot_spacing_cm: float = field(default=0.5, metadata=check(0.1, 2.0))
    layer_spacing_cm: float = field(default=0.5, metadata=check(0.1, 2.0))
    target_margin_cm: float = field(default=0.5, metadata=check(0.0, 3.0))
    # per field, water-equivalent cm (0: no range shifter); empty: none on any field
    range_shifter_wet_cm: tuple[float, ...] = field(default=(), metadata=check(0.0, 30.0))
    # from the range shifter's downstream face to the isocentre, cm
    range_shifter_distance_cm: float = field(default=30.0, metadata=check(0.0, 300.0))

    def validate(self) -> str | None:
        if not self.gantry_deg:
            return "gantry_deg: at least one field is required"
        if len(set(self.gantry_deg)) != len(self.gantry_deg):
            return "gantry_deg: field angles must be distinct"
        if self.range_shifter_wet_cm and len(self.range_shifter_wet_cm) != len(self.gantry_deg):
            return (f"range_shifter_wet_cm: one value per field ({len(self.gantry_deg)}), 0 for "
                    "none")
        return None

    def range_shifter_of(self, f: int) -> float:
        """Range-shifter thickness (cm WET) the config asks for on field ``f`` (0: none)."""
        return float(self.range_shifter_wet_cm[f]) if self.range_shifter_wet_cm else 0.0


def plan_config(cfg: PhantomConfig) -> PlanConfig:
    """Validate the ``[plan]`` table of a phantom configuration."""
    return build(PlanConfig, dict(cfg.plan), cfg.source or cfg.name, "plan.")


@dataclass
class PlanGeometry:
    """Spot list of a plan, in delivery order.

    Attributes
    ----------
    gantry_deg : (n_fields,) float64
    isocentre_cm : (3,) float64
        Reference-phase CTV centroid.
    field, layer : (n,) int32
        Field index and global energy-layer index (non-decreasing, delivery order).
    energy_mev, y_cm, z_cm : (n,) float64
        Energy and BEV position relative to the isocentre.
    depth_cm : (n,) float64
        Water-equivalent depth in the patient (CSDA range after any range shifter) of each
        spot's layer.
    config : PlanConfig
    range_shifter_wet_cm : (n_fields,) float64
        Range-shifter thickness per field, cm WET (0: none).
    """

    gantry_deg: np.ndarray
    isocentre_cm: np.ndarray
    field: np.ndarray
    layer: np.ndarray
    energy_mev: np.ndarray
    y_cm: np.ndarray
    z_cm: np.ndarray
    depth_cm: np.ndarray
    config: PlanConfig
    range_shifter_wet_cm: np.ndarray | None = None

    def field_beam_model(self, f: int, beam_model):
        """``beam_model`` with field ``f``'s range shifter in the beam (as is without one)."""
        wet = 0.0 if self.range_shifter_wet_cm is None else float(self.range_shifter_wet_cm[f])
        if wet <= 0.0:
            return beam_model
        from .range_shifter import RangeShifter
        return beam_model.with_range_shifter(
            RangeShifter(wet, float(self.config.range_shifter_distance_cm)))

    @property
    def n_spots(self) -> int:
        return int(self.field.size)

    @property
    def n_layers(self) -> int:
        return int(self.layer.max()) + 1 if self.layer.size else 0

    def field_slice(self, f: int) -> slice:
        idx = np.flatnonzero(self.field == f)
        return slice(int(idx[0]), int(idx[-1]) + 1) if idx.size else slice(0, 0)

    def spot_table(self):
        """The spots as an :class:`ipao.store.SpotTable`."""
        from ..core.store import SpotTable
        return SpotTable(field=self.field.astype(np.int32), layer=self.layer.astype(np.int32),
                         energy_mev=self.energy_mev.astype(np.float64),
                         y_cm=self.y_cm.astype(np.float64), z_cm=self.z_cm.astype(np.float64))


def target_mask(phantom: Phantom, margin_cm: float) -> np.ndarray:
    """ITV expanded by ``margin_cm``, clipped to the body."""
    body = phantom.roi_masks(phantom.reference_phase, include_itv=False)["body"]
    return expand_mask(phantom.itv_mask(), margin_cm, phantom.grid.voxel_size_cm) & body


def _field_rays(grid, iso, tmask, angle: float, dy: float, rsp_phases):
    """Ray nodes (n, 2) of one field over the target and each ray's minimum and maximum WEPL
    over the 10 phases (module docstring)."""
    from ..dose import wepl_at_points

    pts = grid.centres(np.flatnonzero(tmask.ravel()))
    h = grid.voxel_size_cm
    step = 0.5 * h
    u, w = beam_lateral_axes(angle)
    d = beam_direction(angle)
    rel = pts - iso
    # candidate nodes: every grid node over the target's BEV projection (+1 node)
    pu, pw, pt = rel @ u, rel @ w, rel @ d
    iu = np.arange(np.floor(pu.min() / dy) - 1, np.ceil(pu.max() / dy) + 2)
    iw = np.arange(np.floor(pw.min() / dy) - 1, np.ceil(pw.max() / dy) + 2)
    nodes = np.stack(np.meshgrid(iu, iw, indexing="ij"), axis=-1).reshape(-1, 2)
    # sample each node's central axis across the target (nearest-voxel membership)
    ts = np.arange(pt.min() - h, pt.max() + h + step, step)
    samples = (iso[None, None, :] + dy * nodes[:, 0, None, None] * u
               + dy * nodes[:, 1, None, None] * w + ts[None, :, None] * d)
    ijk = np.rint(grid.to_index_coords(samples.reshape(-1, 3))).astype(np.int64)
    ok = np.all((ijk >= 0) & (ijk < np.asarray(grid.shape)), axis=1)
    inside = np.zeros(len(ijk), bool)
    inside[ok] = tmask[ijk[ok, 0], ijk[ok, 1], ijk[ok, 2]]
    inside = inside.reshape(len(nodes), len(ts))
    has = inside.any(axis=1)
    rays = nodes[has].astype(np.int64)
    node_of, t_of = np.nonzero(inside[has])
    spts = samples[has][node_of, t_of]
    wet = np.stack([wepl_at_points(rsp_phases[s], grid, angle, spts) for s in range(N_PHASES)])
    dmin = np.full(len(rays), np.inf)
    dmax = np.full(len(rays), -np.inf)
    np.minimum.at(dmin, node_of, wet.min(axis=0))
    np.maximum.at(dmax, node_of, wet.max(axis=0))
    return rays, dmin, dmax


def _layer_depths(dmin: np.ndarray, dmax: np.ndarray, dl: float) -> np.ndarray:
    """Layer depths of a field, deepest first, ``dl`` apart (module docstring)."""
    top = float(dmax.max())
    n_layers = int(np.floor((top - float(dmin.min())) / dl + 1e-9)) + 1
    return top - dl * np.arange(n_layers)


def field_range_shifter(where: str, f: int, angle: float, depths: np.ndarray, pc: PlanConfig,
                        beam_model, auto: bool) -> float:
    """Range-shifter thickness (cm WET, 0: none) field ``f`` gets for layers at ``depths``
    (cm in the patient): the config's, else with ``auto`` the thinnest that brings the
    shallowest layer into the machine's range, else 0. ConfigError (one line) when the layers
    do not fit the machine's range with it."""
    from ..dose import csda_range_cm
    from .range_shifter import auto_thickness_cm

    e_lo, e_hi = beam_model.energy_range_mev
    d_lo, d_hi = float(csda_range_cm(e_lo)), float(csda_range_cm(e_hi))
    lo, hi = float(depths.min()), float(depths.max())
    field_txt = f"{where}: plan: field {f} (gantry {angle:g})"
    if hi > d_hi + 1e-9:
        raise ConfigError(f"{field_txt} needs water-equivalent depths up to {hi:.2f} cm, deeper "
                          f"than the highest energy's range ({d_hi:.2f} cm, {e_hi:g} MeV); "
                          "choose a field angle with less tissue in front of the target")
    wet = pc.range_shifter_of(f)
    if wet == 0.0 and lo < d_lo - 1e-9:
        if not auto:
            raise ConfigError(
                f"{field_txt} needs water-equivalent depths from {lo:.2f} cm, shallower than "
                f"the lowest energy's range ({d_lo:.2f} cm, {e_lo:g} MeV); give the field a "
                "range shifter ([plan] range_shifter_wet_cm, one value per field), move the "
                "tumour or change the field angles")
        wet = auto_thickness_cm(lo, d_lo)
    if wet > 0.0 and (lo + wet < d_lo - 1e-9 or hi + wet > d_hi + 1e-9):
        raise ConfigError(
            f"{field_txt}: with a range shifter of {wet:g} cm WET its depths "
            f"{lo:.2f}-{hi:.2f} cm need ranges {lo + wet:.2f}-{hi + wet:.2f} cm, outside the "
            f"beam model's {d_lo:.2f}-{d_hi:.2f} cm ({e_lo:g}-{e_hi:g} MeV)")
    return float(wet)


def field_depths(phantom, pc: PlanConfig, rsp_phases, target: np.ndarray) -> list[np.ndarray]:
    """Per field the layer depths (cm WET in the patient, deepest first) a plan over the
    scanning target ``target`` (a mask on the phantom's grid) would have: what
    :func:`build_plan_geometry` checks against the machine, for a check before the ITV is
    known (the import checks the CTV before its registration)."""
    iso = phantom.ctv_centroid_cm(phantom.reference_phase)
    out = []
    for angle in pc.gantry_deg:
        _, dmin, dmax = _field_rays(phantom.grid, iso, target, angle, pc.spot_spacing_cm,
                                    rsp_phases)
        out.append(_layer_depths(dmin, dmax, pc.layer_spacing_cm))
    return out


def build_plan_geometry(phantom: Phantom, cfg: PhantomConfig | PlanConfig,
                        rsp_phases: list[np.ndarray] | None = None,
                        beam_model=None, auto_range_shifter: bool = False) -> PlanGeometry:
    """Fields, spots and energy layers of a phantom's plan (see the module docstring).

    Parameters
    ----------
    phantom : Phantom
    cfg : PhantomConfig or PlanConfig
        The phantom's configuration (its ``[plan]`` table is validated) or a ready PlanConfig.
    rsp_phases : list of 10 arrays, optional
        RSP grid of every phase (computed from :meth:`Phantom.density` when omitted).
    beam_model : ipao.dose.BeamModel, optional
        Machine whose energy range the spots must lie in (default machine when omitted).
    auto_range_shifter : bool
        Give a field whose shallowest layer is above the lowest energy's range a range shifter
        (:func:`field_range_shifter`) instead of refusing it.
    """
    from ..dose import energy_from_range, load_default_beam_model, rsp_from_density

    pc = cfg if isinstance(cfg, PlanConfig) else plan_config(cfg)
    where = cfg.source if isinstance(cfg, PhantomConfig) else phantom.name
    bm = beam_model if beam_model is not None else load_default_beam_model()
    if rsp_phases is None:
        rsp_phases = [rsp_from_density(phantom.density(s)) for s in range(N_PHASES)]

    grid = phantom.grid
    iso = phantom.ctv_centroid_cm(phantom.reference_phase)
    tmask = target_mask(phantom, pc.target_margin_cm)
    dy = pc.spot_spacing_cm
    dl = pc.layer_spacing_cm
    cols: dict[str, list[np.ndarray]] = {k: [] for k in ("field", "energy", "y", "z", "depth")}
    shifters = np.zeros(len(pc.gantry_deg))
    for f, angle in enumerate(pc.gantry_deg):
        rays, dmin, dmax = _field_rays(grid, iso, tmask, angle, dy, rsp_phases)
        depths = _layer_depths(dmin, dmax, dl)
        shifters[f] = field_range_shifter(where, f, angle, depths, pc, bm, auto_range_shifter)
        # ray r gets layer j if dmin_r - dl/2 <= depth_j < dmax_r + dl/2
        keep = ((depths[None, :] >= dmin[:, None] - 0.5 * dl)
                & (depths[None, :] < dmax[:, None] + 0.5 * dl))
        r_idx, l_idx = np.nonzero(keep)
        cols["field"].append(np.full(r_idx.size, f, np.int32))
        cols["depth"].append(depths[l_idx])
        # the nominal energy reaches the layer's depth after the range shifter's thickness
        cols["energy"].append(np.asarray(energy_from_range(depths + shifters[f]), float)[l_idx])
        cols["y"].append(rays[r_idx, 0] * dy)
        cols["z"].append(rays[r_idx, 1] * dy)
    fld = np.concatenate(cols["field"])
    energy = np.concatenate(cols["energy"])
    y = np.concatenate(cols["y"]).astype(float)
    z = np.concatenate(cols["z"]).astype(float)
    depth = np.concatenate(cols["depth"])
    order = delivery_order(fld, energy, y, z)
    fld, energy, y, z, depth = fld[order], energy[order], y[order], z[order], depth[order]
    new_layer = np.r_[True, (np.diff(fld) != 0) | (np.abs(np.diff(energy)) > 1e-9)]
    layer = (np.cumsum(new_layer) - 1).astype(np.int32)
    return PlanGeometry(gantry_deg=np.asarray(pc.gantry_deg, float), isocentre_cm=iso,
                        field=fld.astype(np.int32), layer=layer, energy_mev=energy,
                        y_cm=y, z_cm=z, depth_cm=depth, config=pc,
                        range_shifter_wet_cm=shifters)


def is_delivery_ordered(plan: PlanGeometry, tol_cm: float = 1e-6) -> bool:
    """True if the spots are field by field, energy high -> low, serpentine rows along y."""
    f, e, y, z, lay = plan.field, plan.energy_mev, plan.y_cm, plan.z_cm, plan.layer
    if np.any(np.diff(f) < 0) or np.any(np.diff(lay) < 0):
        return False
    same_field = np.diff(f) == 0
    if np.any(same_field & (np.diff(e) > 1e-9)):
        return False
    for L in np.unique(lay):
        idx = np.flatnonzero(lay == L)
        if np.ptp(e[idx]) > 1e-9 or np.ptp(f[idx]) > 0:
            return False
        zl, yl = z[idx], y[idx]
        if np.any(np.diff(zl) < -tol_cm):
            return False
        rows = np.r_[0, np.cumsum(np.diff(zl) > tol_cm)]
        for r in np.unique(rows):
            yr = yl[rows == r]
            d = np.diff(yr)
            if (r % 2 == 0 and np.any(d <= 0)) or (r % 2 == 1 and np.any(d >= 0)):
                return False
    return True
