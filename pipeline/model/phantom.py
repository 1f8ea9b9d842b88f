"""Synthetic 4D thorax phantoms: a voxel grid, the anatomy on it in every breathing phase.

The phantom (:class:`Phantom`, built by :func:`build_phantom`) joins three rooms: the analytic
anatomy in the undeformed configuration (:mod:`.anatomy`: the ``[anatomy]`` table, the organ
shapes, the tumour), the breathing deformation that moves it (:mod:`.deformation`: the mobility
field, ``x = X + u(X, a, rising)`` and its exact inverse) and the build-time calibration to the
patient table (:mod:`.calibration`). Here: the regions, densities and ROI masks of every phase
on the grid, and the build with its checks (invertible deformation, a right-lung tumour in every
phase).

Density follows the deformation: lung is compressible (air), so the lung density of a phase
is ``density_lung / det grad phi`` at the material point (mass conservation, the continuity
equation); tumour, soft tissue, liver, heart, esophagus and bone are incompressible and keep
their nominal densities (their Jacobian is 1 wherever they move rigidly; in the thin shear
layers at the footprint edges it deviates by at most ``ap_ratio * S * 1.5 / transition_cm``).
Two simplifications follow: the tumour stretches with the lung around it (its volume changes
by up to ~8 % between end-exhale and end-inhale on the study phantoms), and lung just above
the heart is compressed on inhalation where it is pushed onto the less mobile heart (real lung
slides along the pericardium instead); both are listed in docs/method.md §12.

Units: cm, g/cm^3. Axes as in docs/architecture.md (x: right -> left, y: posterior ->
anterior, z: inferior -> superior; patient right = -x).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy import ndimage

from ..core.config import PhantomConfig
from ..core.errors import ConfigError
from ..core.schema import REQUIRED_ROIS
from .anatomy import (
    AnatomyConfig,
    LungTexture,
    Tumour,
    anatomy_config,
    cylinder_rho,
    ellipsoid_rho,
)
from .calibration import calibrate
from .deformation import forward, inverse, make_deformation, motion_of
from .geometry import Grid, box_indices
from .motion import (  # the phase table lives with the breathing model
    AMPLITUDE_BINS,
    MAX_INHALE_PHASE,
    N_PHASES,
    phase_amplitude,
)

#: The ROIs a phantom provides to the dose data: the objectives' (the HDF5 contract's) and the lung.
DOSE_ROIS = (*REQUIRED_ROIS, "right lung")


# --------------------------------------------------------------------------------------------
# The phantom
# --------------------------------------------------------------------------------------------

@dataclass
class Phantom:
    """A 4D voxel thorax phantom.

    Attributes
    ----------
    name : str
    grid : Grid
    anatomy : AnatomyConfig
    tumour : Tumour
    deformation : BreathingDeformation | RigidDeformation
    reference_phase : int
    calibration : dict
        What the build-time solves chose and reached (motion scale, tumour radius,
        measured CTV volume and motion, iterations).
    extra_amplitudes : tuple of float
        Amplitudes beyond phase 0's (end-inhale, 0.9) of the extra phases N_PHASES,
        N_PHASES + 1, ... (``ipao generate --extra-amplitudes``, docs/method.md §3.7); each is
        the phantom deformed to that amplitude on the falling half, as phase 0.
    lung_texture : LungTexture or None
        The lung parenchyma's relative density as a function of the material point
        (``anatomy.lung_texture_sd > 0``), or None for the smooth lung.
    """

    name: str
    grid: Grid
    anatomy: AnatomyConfig
    tumour: Tumour
    deformation: Any
    reference_phase: int = 0
    calibration: dict = field(default_factory=dict)
    extra_amplitudes: tuple = ()
    lung_texture: LungTexture | None = None
    _cache: dict = field(default_factory=dict, repr=False)

    def phase_state(self, s: int) -> tuple[float, bool]:
        """``(a, rising)`` of phase ``s``: :func:`phase_amplitude` for the 10 phases, the extra
        amplitudes (falling half) after them."""
        if s >= N_PHASES and s - N_PHASES < len(self.extra_amplitudes):
            return float(self.extra_amplitudes[s - N_PHASES]), False
        return phase_amplitude(s)

    # ---- analytic anatomy in the undeformed configuration ----------------------------------
    def lung_footprints(self) -> list[tuple[np.ndarray, np.ndarray, float, float, float]]:
        """Per lung (right, left): footprint centre (x, y), semi-axes (x, y), apex-cap centre z,
        apex-cap semi-axis z, dome top z (end-exhale), cm."""
        A = self.anatomy
        c = np.asarray(A.lung_centre_cm, float)
        semi = np.asarray(A.lung_semi_axes_cm, float)
        right = (c[:2], semi[:2], float(c[2]), float(semi[2]), float(A.diaphragm_dome_cm))
        left = (c[:2] * np.array([-1.0, 1.0]), semi[:2], float(c[2]), float(semi[2]),
                float(A.diaphragm_dome_cm - A.diaphragm_left_offset_cm))
        return [right, left]

    def dome_z(self, X: np.ndarray, side: int = 0) -> np.ndarray:
        """z of the diaphragm dome of lung ``side`` (0 right, 1 left) above (x, y) of ``X``,
        end-exhale (undeformed), cm: top - depth * rho_xy^2 (a paraboloid over the footprint)."""
        cxy, sxy, _, _, top = self.lung_footprints()[side]
        rho = cylinder_rho(np.asarray(X, float), cxy, sxy)
        return top - self.anatomy.diaphragm_depth_cm * rho ** 2

    def regions(self, X: np.ndarray) -> dict[str, np.ndarray]:
        """Membership of undeformed positions ``X`` (n, 3) in each anatomical region.

        Regions are made mutually consistent: lungs and liver exclude heart, spine and
        esophagus; every region lies inside the body. The CTV takes precedence over lung and
        soft tissue but never over an organ at risk, the liver, the spine or the other lung (a
        central tumour may reach into the mediastinal soft tissue; it is clipped, not allowed
        to overlap an organ).
        """
        A = self.anatomy
        body = cylinder_rho(X, (0.0, 0.0), A.body_semi_axes_cm) <= 1.0
        spine = cylinder_rho(X, A.spine_centre_cm, (A.spine_radius_cm,) * 2) <= 1.0
        eso = cylinder_rho(X, A.esophagus_centre_cm, (A.esophagus_radius_cm,) * 2) <= 1.0
        heart = ellipsoid_rho(X, A.heart_centre_cm, A.heart_semi_axes_cm) <= 1.0
        heart &= body & ~spine & ~eso
        spine &= body
        eso &= body & ~spine
        other = heart | spine | eso | ~body
        lungs, liver = [], None
        for side, (cxy, sxy, cz, az, _) in enumerate(self.lung_footprints()):
            rho_xy = cylinder_rho(X, cxy, sxy)
            cap = (X[:, 2] <= cz) | (ellipsoid_rho(X, (*cxy, cz), (*sxy, az)) < 1.0)
            above = X[:, 2] > self.dome_z(X, side)
            lungs.append((rho_xy < 1.0) & cap & above & ~other)
            if side == 0:
                liver = (rho_xy < 1.0) & ~above & ~other
        lung_r, lung_l = lungs
        lung_l &= ~lung_r & ~liver
        ctv = self.tumour.inside(X) & ~other & ~liver & ~lung_l
        return {"body": body, "right lung": lung_r, "left lung": lung_l, "liver": liver,
                "heart": heart, "esophagus": eso, "spine": spine, "CTV": ctv}

    def tumour_bed(self, X: np.ndarray) -> np.ndarray:
        """Where the tumour may lie (the CTV is the tumour clipped to this): inside the body,
        outside the organs at risk, spine, liver and left lung."""
        r = self.regions(X)
        return r["body"] & ~(r["heart"] | r["spine"] | r["esophagus"] | r["liver"]
                             | r["left lung"])

    def density_at(self, X: np.ndarray, regions: dict | None = None,
                   jacobian: np.ndarray | None = None) -> np.ndarray:
        """Density (g/cm^3) at material points ``X`` (n, 3) (``regions``: of ``X``).

        ``jacobian``: det grad phi at ``X`` for a deformed phase; the lung density is divided by
        it (lung is compressible, its mass is conserved); other tissues are incompressible.
        """
        A = self.anatomy
        r = self.regions(X) if regions is None else regions
        d = np.full(len(X), A.density_air)
        d[r["body"]] = A.density_soft_tissue
        lung = r["right lung"] | r["left lung"]
        rho = A.density_lung
        if self.lung_texture is not None:
            rho = rho * self.lung_texture(X[lung])
        d[lung] = rho if jacobian is None else rho / jacobian[lung]
        d[r["liver"]] = A.density_liver
        d[r["heart"]] = A.density_heart
        d[r["esophagus"]] = A.density_esophagus
        d[r["spine"]] = A.density_bone
        d[r["CTV"]] = A.density_tumour
        return d

    # ---- deformation ---------------------------------------------------------------------
    def displacement(self, X: np.ndarray, a: float, rising: bool) -> np.ndarray:
        """u(X, a, rising), cm, shape (n, 3)."""
        return self.deformation.u(np.asarray(X, float), a, rising)

    def to_phase(self, X: np.ndarray, s: int) -> np.ndarray:
        """Positions in phase ``s`` of undeformed material points ``X``."""
        a, rising = self.phase_state(s)
        return forward(self.deformation, X, a, rising)

    def from_phase(self, x: np.ndarray, s: int) -> np.ndarray:
        """Undeformed material points that sit at positions ``x`` in phase ``s``."""
        a, rising = self.phase_state(s)
        return inverse(self.deformation, x, a, rising)

    def pull_points(self, s: int, ref_points_cm: np.ndarray) -> np.ndarray:
        """Positions in phase ``s`` of the material points at ``ref_points_cm`` in the
        reference phase (the pull mapping of the dose to the reference phase), (n, 3) cm."""
        p = np.asarray(ref_points_cm, float).reshape(-1, 3)
        if s == self.reference_phase:
            return p.copy()
        return self.to_phase(self.from_phase(p, self.reference_phase), s)

    # ---- per-phase images -----------------------------------------------------------------
    def _base(self) -> dict:
        """Undeformed regions and density on the grid, and the voxels the deformation can move."""
        if "base" not in self._cache:
            x = self.grid.centres()
            reg = self.regions(x)
            reach = max(float(np.linalg.norm(self.deformation.vector(a, r)))
                        for a in (*AMPLITUDE_BINS, *self.extra_amplitudes) for r in (False, True))
            sup = (self.deformation.mobility.support(x, reach + 1e-6)
                   if self.deformation.kind == "breathing" else np.ones(len(x), bool))
            self._cache["base"] = {
                "regions": reg, "density": self.density_at(x, reg),
                "support": np.flatnonzero(sup)}
        return self._cache["base"]

    def _material_support(self, s: int) -> tuple[np.ndarray, np.ndarray, dict]:
        """Flat indices of the movable voxels, their undeformed material points in phase s and
        the regions those points belong to."""
        key = ("Xsup", s)
        if key not in self._cache:
            idx = self._base()["support"]
            X = self.from_phase(self.grid.centres(idx), s)
            self._cache[key] = (idx, X, self.regions(X))
        return self._cache[key]

    def density(self, s: int) -> np.ndarray:
        """Density (g/cm^3) of phase ``s`` on the grid, float32 (nx, ny, nz): the undeformed
        density pulled through the inverse map (evaluated analytically at the material point
        of every voxel centre)."""
        key = ("density", s)
        if key not in self._cache:
            d = self._base()["density"].copy()
            idx, X, reg = self._material_support(s)
            a, rising = self.phase_state(s)
            d[idx] = self.density_at(X, reg, self.deformation.jacobian(X, a, rising))
            self._cache[key] = d.reshape(self.grid.shape).astype(np.float32)
        return self._cache[key]

    def _tumour_box(self) -> np.ndarray:
        """Flat indices of a box holding the CTV in every phase."""
        if "box" not in self._cache:
            reach = (self.tumour.max_extent_cm + 2.0 * self.grid.voxel_size_cm
                     + max(float(np.linalg.norm(self.deformation.vector(a, r)))
                           for a in (*AMPLITUDE_BINS, *self.extra_amplitudes)
                           for r in (False, True)))
            self._cache["box"] = box_indices(self.grid, self.tumour.centre, reach)
        return self._cache["box"]

    def _ctv(self, s: int) -> np.ndarray:
        key = ("ctv", s)
        if key not in self._cache:
            if ("rois", s) in self._cache:
                return self._cache[("rois", s)]["CTV"]
            idx = self._tumour_box()
            X = self.from_phase(self.grid.centres(idx), s)
            m = np.zeros(self.grid.n_voxels, bool)
            m[idx] = self.regions(X)["CTV"]
            self._cache[key] = m.reshape(self.grid.shape)
        return self._cache[key]

    def itv_mask(self) -> np.ndarray:
        """Union of the CTV masks of the 10 phases."""
        if "itv" not in self._cache:
            itv = np.zeros(self.grid.shape, bool)
            for s in range(N_PHASES):
                itv |= self._ctv(s)
            self._cache["itv"] = itv
        return self._cache["itv"]

    def roi_masks(self, s: int, include_itv: bool = True) -> dict[str, np.ndarray]:
        """Boolean masks (nx, ny, nz) of phase ``s``.

        Names: body, CTV, CTV+1cm (isotropic 1 cm expansion including the CTV, clipped to the
        body), heart, esophagus, right lung, healthy lung (right lung minus CTV), left lung,
        spine, and ITV (union of the CTV over the 10 phases; the same for every ``s``).
        """
        key = ("rois", s)
        if key not in self._cache:
            shape = self.grid.shape
            base = self._base()["regions"]
            idx, _, moved = self._material_support(s)
            masks = {}
            for name, flat in base.items():
                m = flat.copy()
                m[idx] = moved[name]
                masks[name] = m.reshape(shape)
            masks["CTV+1cm"] = expand_mask(masks["CTV"], 1.0, self.grid.voxel_size_cm) & masks["body"]
            masks["healthy lung"] = masks["right lung"] & ~masks["CTV"]
            self._cache[key] = masks
        out = dict(self._cache[key])
        if include_itv:
            out["ITV"] = self.itv_mask()
        return out

    # ---- matching numbers ------------------------------------------------------------------
    def ctv_volume_cm3(self, s: int = MAX_INHALE_PHASE) -> float:
        return float(self._ctv(s).sum()) * self.grid.voxel_volume_cm3

    def motion_measure_cm(self) -> float:
        """Mean length of the displacement vectors inside the ITV from maximum exhale
        (phase 5) to maximum inhale (phase 0): for each ITV voxel centre p of phase 5,
        |phi_0(phi_5^-1(p)) - p|."""
        p = self.grid.centres(np.flatnonzero(self.itv_mask().ravel()))
        return motion_of(self.deformation, p)

    def ctv_centroid_cm(self, s: int | None = None) -> np.ndarray:
        s = self.reference_phase if s is None else s
        return self.grid.centres(np.flatnonzero(self._ctv(s).ravel())).mean(axis=0)


def expand_mask(mask: np.ndarray, margin_cm: float, voxel_size_cm: float) -> np.ndarray:
    """Isotropic expansion: voxels whose centre is within ``margin_cm`` of a mask voxel centre
    (the mask itself included)."""
    if not mask.any():
        return mask.copy()
    r = int(np.ceil(margin_cm / voxel_size_cm)) + 1
    idx = np.argwhere(mask)
    lo = np.maximum(idx.min(axis=0) - r, 0)
    hi = np.minimum(idx.max(axis=0) + r + 1, mask.shape)
    sub = mask[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]]
    dist = ndimage.distance_transform_edt(~sub, sampling=voxel_size_cm)
    out = np.zeros_like(mask)
    out[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]] = dist <= margin_cm + 1e-9
    return out


# --------------------------------------------------------------------------------------------
# Build (the calibration to the patient table is :mod:`.calibration`)
# --------------------------------------------------------------------------------------------

def _make_grid(A: AnatomyConfig) -> Grid:
    h = A.voxel_size_cm
    shape = tuple(max(1, int(round(L / h))) for L in A.grid_size_cm)
    origin = tuple(-0.5 * (n - 1) * h for n in shape)
    return Grid(shape=shape, voxel_size_cm=h, origin_cm=origin)


def _lung_texture(A: AnatomyConfig, grid: Grid) -> LungTexture | None:
    """The lung texture of ``[anatomy]``, on a lattice covering the grid and 1 cm around it
    (material points of the grid's voxels lie outside it only near its faces, far from lung)."""
    if A.lung_texture_sd <= 0.0:
        return None
    h = grid.voxel_size_cm
    lo = np.asarray(grid.origin_cm, float) - 1.0
    hi = lo + 2.0 + h * (np.asarray(grid.shape, float) - 1.0)
    return LungTexture(A.lung_texture_sd, A.lung_texture_length_cm, A.lung_texture_seed,
                       lo, hi, 0.5 * h)


def min_jacobian(ph: Phantom) -> float:
    """Smallest det grad phi over the grid's movable voxels (as material points) and the 10
    phases; the deformation is invertible iff it is positive."""
    x = ph.grid.centres(ph._base()["support"])
    return min(float(ph.deformation.jacobian(x, *phase_amplitude(s)).min(initial=1.0))
               for s in range(N_PHASES))


def build_phantom(cfg: PhantomConfig, reference_phase: int | None = None,
                  motion_factor: float = 1.0) -> Phantom:
    """Build (and, if configured, calibrate) the phantom of a phantom configuration.

    Parameters
    ----------
    cfg : PhantomConfig
    reference_phase : int, optional
        Overrides ``anatomy.reference_phase`` (e.g. from the experiment configuration).
    motion_factor : float
        Multiplies the (calibrated) motion scale, for ablations on interplay strength; the
        tumour keeps its calibrated radius.
    """
    A = anatomy_config(cfg)
    where = cfg.source or cfg.name
    grid = _make_grid(A)
    tumour = Tumour(A.tumour_centre_cm, A.tumour_radius_cm, A.tumour_shape,
                    A.tumour_irregularity, A.tumour_seed)
    deform = make_deformation(A, A.motion_scale_cm)
    ref = A.reference_phase if reference_phase is None else int(reference_phase)
    ph = Phantom(name=cfg.name, grid=grid, anatomy=A, tumour=tumour, deformation=deform,
                 reference_phase=ref, lung_texture=_lung_texture(A, grid))
    if A.calibrate:
        ph.calibration = calibrate(ph, cfg.patient.ctv_volume_cm3, cfg.patient.motion_cm)
    else:
        ph.calibration = {"motion_scale_cm": getattr(ph.deformation, "scale_cm", 0.0),
                          "tumour_radius_cm": ph.tumour.radius_cm, "rounds": 0}
    factor = float(motion_factor)
    if not factor >= 0.0:
        raise ConfigError(f"{where}: motion scale factor must be >= 0, got {motion_factor}")
    if factor != 1.0 and ph.deformation.kind == "breathing":
        # ablation on interplay strength: the calibrated motion scaled, nothing else changed
        ph.deformation = ph.deformation.with_scale(ph.deformation.scale_cm * factor)
        ph._cache.clear()
    ph.calibration["motion_scale_factor"] = factor
    jmin = min_jacobian(ph)
    if jmin <= 0.05:
        raise ConfigError(f"{where}: anatomy: breathing deformation not invertible (min det grad "
                          f"phi {jmin:.3f} <= 0.05); raise anatomy.transition_cm or "
                          "heart_transition_cm")
    ph.calibration["min_jacobian"] = jmin
    # the tumour is a right-lung tumour in every phase: inside the body, mostly in the right
    # lung (a central one may reach into the mediastinal soft tissue, clipped at the organs)
    idx = ph._tumour_box()
    for s in range(N_PHASES):
        X = ph.from_phase(grid.centres(idx), s)
        reg = ph.regions(X)
        ctv = reg["CTV"]
        if not ctv.any():
            raise ConfigError(f"{where}: anatomy: the tumour covers no voxel in phase {s}")
        in_lung = float(reg["right lung"][ctv].mean())
        if in_lung < 0.5:
            raise ConfigError(f"{where}: anatomy: only {100 * in_lung:.0f} % of the tumour lies "
                              f"in the right lung in phase {s}; move tumour_centre_cm")
    return ph
