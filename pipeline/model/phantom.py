"""Synthetic 4D thorax phantoms: anatomy, ROI masks and the breathing deformation.

The anatomy is analytic, defined in the undeformed configuration (amplitude 0 = end-exhale):
an elliptic-cylinder body; two lungs, each an elliptic "footprint" column with an
ellipsoidal apex above ``lung_centre_cm[2]`` and a paraboloid diaphragm dome as its base (the
right dome higher than the left, as the liver lifts it); the liver under the right dome; the
heart (ellipsoid, resting on the left dome), the esophagus and the spine (cylinders); and a
tumour with a smooth irregular surface (docs/method.md §2.2). A breathing phase ``s`` has
amplitude ``a`` and half-cycle (``rising`` = inhalation) from :func:`phase_amplitude`; its
anatomy is the image of the undeformed one under ``x = X + u(X, a, rising)``.

Breathing displacement (``deformation = "breathing"``, docs/method.md §2.3)::

    u(X, a, rising) = M(X) * S * (0, ap_ratio*a + sign*hysteresis*sin(pi*a), -a)

``sign = +1`` on the rising half and ``-1`` on the falling half (the trajectory is a loop),
``S`` the motion scale (cm): the superior-inferior excursion of the diaphragm dome at
amplitude 1. ``M(X)`` in [0, 1] is the mobility of tissue at ``X``:

* lungs: ``M = w_fp(x, y) * g(z) * (1 - w_heart)``; ``g`` rises smoothly from 0 at the lung
  apex to 1 at the dome top (lung motion grows from apex to base, driven by the diaphragm),
  ``w_fp`` falls from 1 to 0 over ``transition_cm`` at the footprint's edge (a shear layer
  standing in for pleural sliding, so the chest wall, mediastinum and spine stay still);
* diaphragm and liver: ``g = 1`` below the dome top, so the dome and the liver under it move
  by exactly ``S`` superior-inferior at amplitude 1 (deep in the footprint);
* heart: ``M = heart_motion_fraction`` inside the heart (it rests on the central tendon and
  moves a fraction of the diaphragm), fading to 0 over ``heart_transition_cm`` outside it;
  ``M`` is the larger of the lung and the heart mobility.

Because ``u = M(X) V`` with a fixed vector ``V = S v(a)``, ``grad u = V (grad M)^T`` is rank
one and ``det grad phi = 1 + V . grad M`` exactly. The map is invertible iff this is positive,
which the build checks on every voxel and phase (``min_jacobian``). The inverse is exact to
1e-9 of ``|V|``: the material point of ``x`` is ``X = x - t V`` with ``t`` the unique root of
``t = M(x - t V)`` in [0, 1] (monotone because the Jacobian is positive), found by bisection.

Density follows the deformation: lung is compressible (air), so the lung density of a phase
is ``density_lung / det grad phi`` at the material point (mass conservation, the continuity
equation); tumour, soft tissue, liver, heart, esophagus and bone are incompressible and keep
their nominal densities (their Jacobian is 1 wherever they move rigidly; in the thin shear
layers at the footprint edges it deviates by at most ``ap_ratio * S * 1.5 / transition_cm``).
Two simplifications follow: the tumour stretches with the lung around it (its volume changes
by up to ~8 % between end-exhale and end-inhale on the study phantoms), and lung just above
the heart is compressed on inhalation where it is pushed onto the less mobile heart (real lung
slides along the pericardium instead); both are listed in docs/method.md §12.

Calibration (``calibrate = true``, the default): at build time two short 1-D solves make the
phantom match its patient table: the motion scale ``S`` by fixed-point iteration
``S <- S * target/measured`` on the motion measure (it is almost linear in ``S``), and the
tumour radius by bisection on the voxel-counted CTV volume of the end-inhale phase (monotone
in the radius). The two are alternated until both are within tolerance. ``S`` is therefore
the diaphragm excursion that makes the tumour move as the patient's did.

Units: cm, g/cm^3. Axes as in docs/architecture.md (x: right -> left, y: posterior ->
anterior, z: inferior -> superior; patient right = -x).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy import ndimage

from ..core.config import PhantomConfig, build, check
from ..core.errors import ConfigError
from ..core.store import REQUIRED_ROIS
from .geometry import Grid
from .motion import (  # the phase table lives with the breathing model
    AMPLITUDE_BINS,
    MAX_EXHALE_PHASE,
    MAX_INHALE_PHASE,
    N_PHASES,
    phase_amplitude,
)

#: The ROIs a phantom provides to the dose data: the objectives' (the HDF5 contract's) and the lung.
DOSE_ROIS = (*REQUIRED_ROIS, "right lung")


# --------------------------------------------------------------------------------------------
# Configuration of the [anatomy] table
# --------------------------------------------------------------------------------------------

def _vec(n: int, lo: float | None = None, hi: float | None = None) -> dict:
    """Range metadata of an ``n``-vector field (the length is checked in ``validate``)."""
    return check(lo, hi, doc=f"{n} numbers")


@dataclass(frozen=True)
class AnatomyConfig:
    """The ``[anatomy]`` table of a phantom file. Lengths cm, densities g/cm^3."""

    voxel_size_cm: float = field(default=0.3, metadata=check(0.05, 2.0))
    grid_size_cm: tuple[float, ...] = field(default=(36.0, 26.0, 28.0), metadata=_vec(3, 1.0, 200.0))
    # body outline: elliptic cylinder along z, centred on x = y = 0; semi-axes (x, y)
    body_semi_axes_cm: tuple[float, ...] = field(default=(17.0, 11.5), metadata=_vec(2, 1.0, 100.0))
    # right lung (patient right = -x); the left lung is its mirror image in x. Footprint:
    # ellipse of centre (x, y) and semi-axes (x, y); apex: the upper half of the ellipsoid of
    # centre lung_centre_cm and semi-axes lung_semi_axes_cm; base: the diaphragm dome
    lung_centre_cm: tuple[float, ...] = field(default=(-8.0, 0.5, 3.0), metadata=_vec(3, -100.0, 100.0))
    lung_semi_axes_cm: tuple[float, ...] = field(default=(6.0, 7.5, 9.0), metadata=_vec(3, 0.5, 100.0))
    # diaphragm: paraboloid dome over each lung's footprint, z = top - depth * rho_xy^2, at
    # end-exhale; the left dome lies left_offset lower (the liver lifts the right one)
    diaphragm_dome_cm: float = field(default=-4.5, metadata=check(-100.0, 100.0))
    diaphragm_depth_cm: float = field(default=3.0, metadata=check(0.0, 20.0))
    diaphragm_left_offset_cm: float = field(default=1.5, metadata=check(0.0, 10.0))
    heart_centre_cm: tuple[float, ...] = field(default=(3.5, 3.0, -3.0), metadata=_vec(3, -100.0, 100.0))
    heart_semi_axes_cm: tuple[float, ...] = field(default=(4.5, 4.0, 5.5), metadata=_vec(3, 0.5, 100.0))
    # esophagus and spine (vertebral bodies): cylinders along z; centre (x, y)
    esophagus_centre_cm: tuple[float, ...] = field(default=(0.0, -4.0), metadata=_vec(2, -100.0, 100.0))
    esophagus_radius_cm: float = field(default=0.9, metadata=check(0.1, 10.0))
    spine_centre_cm: tuple[float, ...] = field(default=(0.0, -7.5), metadata=_vec(2, -100.0, 100.0))
    spine_radius_cm: float = field(default=2.0, metadata=check(0.1, 10.0))
    # tumour (CTV): radius * shape = semi-axes (x, y, z) of an ellipsoid whose radius is
    # modulated by a smooth random function of direction, relative amplitude `irregularity`
    tumour_centre_cm: tuple[float, ...] = field(default=(-6.5, -1.0, 0.0), metadata=_vec(3, -100.0, 100.0))
    tumour_radius_cm: float = field(default=2.0, metadata=check(0.1, 20.0))
    tumour_shape: tuple[float, ...] = field(default=(1.0, 0.9, 1.15), metadata=_vec(3, 0.2, 5.0))
    tumour_irregularity: float = field(default=0.08, metadata=check(0.0, 0.3))
    tumour_seed: int = field(default=1, metadata=check(0, 2**31 - 1))
    # densities, g/cm^3
    density_air: float = field(default=0.001, metadata=check(0.0, 0.1))
    density_soft_tissue: float = field(default=1.04, metadata=check(0.5, 1.5))
    density_lung: float = field(default=0.26, metadata=check(0.05, 1.0))
    density_heart: float = field(default=1.05, metadata=check(0.5, 1.5))
    density_esophagus: float = field(default=1.04, metadata=check(0.5, 1.5))
    density_bone: float = field(default=1.75, metadata=check(1.1, 2.5))
    density_tumour: float = field(default=1.03, metadata=check(0.5, 1.5))
    density_liver: float = field(default=1.06, metadata=check(0.5, 1.5))
    # breathing deformation
    deformation: str = field(default="breathing", metadata=check(choices=("breathing", "rigid")))
    motion_scale_cm: float = field(default=1.0, metadata=check(0.0, 10.0))
    ap_ratio: float = field(default=0.3, metadata=check(0.0, 1.0))
    hysteresis: float = field(default=0.12, metadata=check(0.0, 0.5))
    transition_cm: float = field(default=1.5, metadata=check(0.3, 20.0))
    heart_motion_fraction: float = field(default=0.3, metadata=check(0.0, 1.0))
    heart_transition_cm: float = field(default=3.0, metadata=check(0.3, 20.0))
    # "rigid" (tests): u = a * rigid_shift_cm everywhere
    rigid_shift_cm: tuple[float, ...] = field(default=(0.0, 0.0, 1.0), metadata=_vec(3, -10.0, 10.0))
    calibrate: bool = True
    reference_phase: int = field(default=0, metadata=check(0, N_PHASES - 1))

    def validate(self) -> str | None:
        lengths = {"grid_size_cm": 3, "body_semi_axes_cm": 2, "lung_centre_cm": 3,
                   "lung_semi_axes_cm": 3, "heart_centre_cm": 3, "heart_semi_axes_cm": 3,
                   "esophagus_centre_cm": 2, "spine_centre_cm": 2, "tumour_centre_cm": 3,
                   "tumour_shape": 3, "rigid_shift_cm": 3}
        for name, n in lengths.items():
            if len(getattr(self, name)) != n:
                return f"{name}: expected {n} numbers, got {len(getattr(self, name))}"
        if self.calibrate and self.deformation == "rigid":
            return "calibrate: must be false with deformation = 'rigid'"
        return None


def anatomy_config(cfg: PhantomConfig) -> AnatomyConfig:
    """Validate the ``[anatomy]`` table of a phantom configuration."""
    return build(AnatomyConfig, dict(cfg.anatomy), cfg.source or cfg.name, "anatomy.")


# --------------------------------------------------------------------------------------------
# Shapes
# --------------------------------------------------------------------------------------------

def _ellipsoid_rho(x: np.ndarray, centre, semi) -> np.ndarray:
    """Normalised ellipsoidal radius |D^-1 (x - c)| (1 on the surface)."""
    v = (x - np.asarray(centre, float)) / np.asarray(semi, float)
    return np.sqrt(np.einsum("ij,ij->i", v, v))


def _cylinder_rho(x: np.ndarray, centre_xy, semi_xy) -> np.ndarray:
    v = (x[:, :2] - np.asarray(centre_xy, float)) / np.asarray(semi_xy, float)
    return np.sqrt(np.einsum("ij,ij->i", v, v))


class Tumour:
    """Ellipsoid with a smooth, irregular radius: inside iff |v| <= 1 + eps * h(v/|v|)."""

    def __init__(self, centre, radius_cm: float, shape, irregularity: float, seed: int):
        self.centre = np.asarray(centre, float)
        self.radius_cm = float(radius_cm)
        self.shape = np.asarray(shape, float)
        self.irregularity = float(irregularity)
        rng = np.random.default_rng(seed)
        n_terms = 6
        d = rng.normal(size=(n_terms, 3))
        self._dirs = d / np.linalg.norm(d, axis=1, keepdims=True)
        self._freq = rng.uniform(1.5, 3.0, n_terms)
        self._phase = rng.uniform(0.0, 2 * np.pi, n_terms)
        amp = rng.uniform(0.5, 1.0, n_terms)
        self._amp = amp / amp.sum()  # |h| <= 1

    def with_radius(self, radius_cm: float) -> Tumour:
        t = object.__new__(Tumour)
        t.__dict__.update(self.__dict__)
        t.radius_cm = float(radius_cm)
        return t

    @property
    def max_extent_cm(self) -> float:
        return self.radius_cm * float(self.shape.max()) * (1.0 + self.irregularity)

    def inside(self, x: np.ndarray) -> np.ndarray:
        v = (x - self.centre) / (self.radius_cm * self.shape)
        r = np.sqrt(np.einsum("ij,ij->i", v, v))
        n = v / np.maximum(r, 1e-12)[:, None]
        h = np.cos(self._freq[None, :] * (n @ self._dirs.T) * np.pi + self._phase) @ self._amp
        return r <= 1.0 + self.irregularity * h


# --------------------------------------------------------------------------------------------
# Deformations
# --------------------------------------------------------------------------------------------

def _smoothstep(t: np.ndarray) -> np.ndarray:
    t = np.clip(t, 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


class Mobility:
    """The mobility field M(X) in [0, 1] of the breathing displacement (module docstring).

    Parameters
    ----------
    footprints : list of (centre_xy, semi_xy, apex_z, dome_top_z)
        Per lung: footprint ellipse (cm), the z of its apex top and of its dome top (cm).
    transition_cm : float
        Width of the shear layer at the footprint edges.
    heart : (centre, semi_axes) or None
    heart_fraction, heart_transition_cm : float
    """

    def __init__(self, footprints, transition_cm: float, heart=None, heart_fraction: float = 0.0,
                 heart_transition_cm: float = 3.0):
        self.footprints = [(np.asarray(c, float), np.asarray(a, float), float(zt), float(zd))
                           for c, a, zt, zd in footprints]
        self.transition_cm = float(transition_cm)
        self.heart = None if heart is None else (np.asarray(heart[0], float),
                                                 np.asarray(heart[1], float))
        self.heart_fraction = float(heart_fraction)
        self.heart_transition_cm = float(heart_transition_cm)

    def _heart_weight(self, x: np.ndarray) -> np.ndarray:
        if self.heart is None:
            return np.zeros(len(x))
        c, semi = self.heart
        m = float(semi.min())
        rho = _ellipsoid_rho(x, c, semi)
        return _smoothstep((1.0 + self.heart_transition_cm / m - rho) * m / self.heart_transition_cm)

    def __call__(self, x: np.ndarray) -> np.ndarray:
        x = np.asarray(x, float)
        lung = np.zeros(len(x))
        for c, semi, z_apex, z_dome in self.footprints:
            rho = _cylinder_rho(x, c, semi)
            w_fp = _smoothstep((1.0 - rho) * float(semi.min()) / self.transition_cm)
            g = _smoothstep((z_apex - x[:, 2]) / (z_apex - z_dome))
            lung = np.maximum(lung, w_fp * g)
        wh = self._heart_weight(x)
        return np.maximum(lung * (1.0 - wh), self.heart_fraction * wh)

    def support(self, x: np.ndarray, reach_cm: float = 0.0) -> np.ndarray:
        """Points within ``reach_cm`` of where M may be non-zero (conservative)."""
        x = np.asarray(x, float)
        s = np.zeros(len(x), bool)
        for c, semi, z_apex, _ in self.footprints:
            s |= (_cylinder_rho(x, c, semi + reach_cm) < 1.0) & (x[:, 2] < z_apex + reach_cm)
        if self.heart is not None and self.heart_fraction > 0:
            c, semi = self.heart
            grow = semi * (1.0 + self.heart_transition_cm / float(semi.min())) + reach_cm
            s |= _ellipsoid_rho(x, c, grow) < 1.0
        return s


class BreathingDeformation:
    """Breathing displacement u(X) = M(X) * V(a, rising) (see the module docstring)."""

    kind = "breathing"

    def __init__(self, mobility: Mobility, scale_cm: float, ap_ratio: float, hysteresis: float):
        self.mobility = mobility
        self.scale_cm = float(scale_cm)
        self.ap_ratio = float(ap_ratio)
        self.hysteresis = float(hysteresis)

    def with_scale(self, scale_cm: float) -> BreathingDeformation:
        return BreathingDeformation(self.mobility, scale_cm, self.ap_ratio, self.hysteresis)

    def vector(self, a: float, rising: bool) -> np.ndarray:
        """Displacement where the mobility is 1 (the diaphragm dome), cm, shape (3,)."""
        sign = 1.0 if rising else -1.0
        ap = self.ap_ratio * a + sign * self.hysteresis * np.sin(np.pi * a)
        return self.scale_cm * np.array([0.0, ap, -a])

    def support(self, x: np.ndarray, a: float = 1.0, rising: bool = False) -> np.ndarray:
        """Phase-``(a, rising)`` positions whose material point may have moved."""
        return self.mobility.support(x, float(np.linalg.norm(self.vector(a, rising))) + 1e-6)

    def u(self, x: np.ndarray, a: float, rising: bool) -> np.ndarray:
        return self.mobility(x)[:, None] * self.vector(a, rising)[None, :]

    def jacobian(self, X: np.ndarray, a: float, rising: bool, eps_cm: float = 1e-4) -> np.ndarray:
        """det grad phi at material points ``X`` (n,): ``1 + V . grad M`` (rank-one gradient),
        the directional derivative by central differences (M is C1 except on the kinks of the
        max, where this is the mean of the one-sided slopes)."""
        V = self.vector(a, rising)
        n = float(np.linalg.norm(V))
        if n == 0.0:
            return np.ones(len(X))
        step = (eps_cm / n) * V
        X = np.asarray(X, float)
        return 1.0 + (self.mobility(X + step) - self.mobility(X - step)) / (2.0 * eps_cm) * n

    def inverse(self, x: np.ndarray, a: float, rising: bool, tol: float = 1e-10) -> np.ndarray:
        """Material points X = x - t V with t the root of psi(t) = t - M(x - t V) in [0, 1].

        psi is increasing (psi' = det grad phi > 0) with psi(0) <= 0 <= psi(1), so the root is
        unique; safeguarded Newton (a bisection step whenever Newton leaves the bracket)."""
        x = np.asarray(x, float)
        X = x.copy()
        V = self.vector(a, rising)
        if not np.any(V):
            return X
        idx = np.flatnonzero(self.support(x, a, rising))
        if idx.size == 0:
            return X
        xi = x[idx]
        t = self.mobility(xi)
        moving = t > 0.0             # M(x) = 0 makes t = 0 the (unique) root: exactly static
        idx, xi, t = idx[moving], xi[moving], t[moving]
        lo, hi = np.zeros(len(xi)), np.ones(len(xi))
        act = np.arange(len(xi))
        for _ in range(60):
            Xa = xi[act] - t[act, None] * V
            psi = t[act] - self.mobility(Xa)
            hi[act] = np.where(psi > 0, t[act], hi[act])
            lo[act] = np.where(psi > 0, lo[act], t[act])
            new = t[act] - psi / self.jacobian(Xa, a, rising)
            out = ~((new > lo[act]) & (new < hi[act]))
            new[out] = 0.5 * (lo[act][out] + hi[act][out])
            done = np.abs(new - t[act]) < tol
            t[act] = new
            act = act[~done]
            if act.size == 0:
                break
        X[idx] = xi - t[:, None] * V
        return X


class RigidDeformation:
    """u(X, a) = a * shift everywhere (a test phantom whose pull mapping is a translation)."""

    kind = "rigid"

    def __init__(self, shift_cm):
        self.shift = np.asarray(shift_cm, float)

    def vector(self, a: float, rising: bool) -> np.ndarray:
        return a * self.shift

    def support(self, x: np.ndarray, a: float = 1.0, rising: bool = False) -> np.ndarray:
        return np.ones(len(x), bool)

    def u(self, x: np.ndarray, a: float, rising: bool) -> np.ndarray:
        return np.broadcast_to(self.vector(a, rising), x.shape).copy()

    def jacobian(self, X: np.ndarray, a: float, rising: bool) -> np.ndarray:
        return np.ones(len(X))

    def inverse(self, x: np.ndarray, a: float, rising: bool) -> np.ndarray:
        return np.asarray(x, float) - self.vector(a, rising)[None, :]


def _forward(deform, X: np.ndarray, a: float, rising: bool) -> np.ndarray:
    X = np.asarray(X, float)
    return X + deform.u(X, a, rising)


def _inverse(deform, x: np.ndarray, a: float, rising: bool) -> np.ndarray:
    """Material points X with X + u(X) = x."""
    if a == 0.0:
        return np.asarray(x, float).copy()
    return deform.inverse(x, a, rising)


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
    """

    name: str
    grid: Grid
    anatomy: AnatomyConfig
    tumour: Tumour
    deformation: Any
    reference_phase: int = 0
    calibration: dict = field(default_factory=dict)
    extra_amplitudes: tuple = ()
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
        rho = _cylinder_rho(np.asarray(X, float), cxy, sxy)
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
        body = _cylinder_rho(X, (0.0, 0.0), A.body_semi_axes_cm) <= 1.0
        spine = _cylinder_rho(X, A.spine_centre_cm, (A.spine_radius_cm,) * 2) <= 1.0
        eso = _cylinder_rho(X, A.esophagus_centre_cm, (A.esophagus_radius_cm,) * 2) <= 1.0
        heart = _ellipsoid_rho(X, A.heart_centre_cm, A.heart_semi_axes_cm) <= 1.0
        heart &= body & ~spine & ~eso
        spine &= body
        eso &= body & ~spine
        other = heart | spine | eso | ~body
        lungs, liver = [], None
        for side, (cxy, sxy, cz, az, _) in enumerate(self.lung_footprints()):
            rho_xy = _cylinder_rho(X, cxy, sxy)
            cap = (X[:, 2] <= cz) | (_ellipsoid_rho(X, (*cxy, cz), (*sxy, az)) < 1.0)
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
        d[lung] = A.density_lung if jacobian is None else A.density_lung / jacobian[lung]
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
        return _forward(self.deformation, X, a, rising)

    def from_phase(self, x: np.ndarray, s: int) -> np.ndarray:
        """Undeformed material points that sit at positions ``x`` in phase ``s``."""
        a, rising = self.phase_state(s)
        return _inverse(self.deformation, x, a, rising)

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
            self._cache["box"] = _box_indices(self.grid, self.tumour.centre, reach)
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
        return _motion_of(self.deformation, p)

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


def _motion_of(deform, p_exhale: np.ndarray) -> float:
    a5, r5 = phase_amplitude(MAX_EXHALE_PHASE)
    a0, r0 = phase_amplitude(MAX_INHALE_PHASE)
    X = _inverse(deform, p_exhale, a5, r5)
    d = _forward(deform, X, a0, r0) - p_exhale
    return float(np.linalg.norm(d, axis=1).mean()) if len(d) else 0.0


# --------------------------------------------------------------------------------------------
# Build and calibrate
# --------------------------------------------------------------------------------------------

def _make_grid(A: AnatomyConfig) -> Grid:
    h = A.voxel_size_cm
    shape = tuple(max(1, int(round(L / h))) for L in A.grid_size_cm)
    origin = tuple(-0.5 * (n - 1) * h for n in shape)
    return Grid(shape=shape, voxel_size_cm=h, origin_cm=origin)


def _make_deformation(A: AnatomyConfig, scale_cm: float):
    if A.deformation == "rigid":
        return RigidDeformation(A.rigid_shift_cm)
    # Both lungs, both domes, the liver and (by a fraction) the heart move; the body outline,
    # chest wall, spine and esophagus stay still (docs/method.md §2.3).
    c = np.asarray(A.lung_centre_cm, float)
    semi = np.asarray(A.lung_semi_axes_cm, float)
    apex = float(c[2] + semi[2])
    foot = [(c[:2], semi[:2], apex, A.diaphragm_dome_cm),
            (c[:2] * np.array([-1.0, 1.0]), semi[:2], apex,
             A.diaphragm_dome_cm - A.diaphragm_left_offset_cm)]
    mob = Mobility(foot, A.transition_cm, (A.heart_centre_cm, A.heart_semi_axes_cm),
                   A.heart_motion_fraction, A.heart_transition_cm)
    return BreathingDeformation(mob, scale_cm, A.ap_ratio, A.hysteresis)


def min_jacobian(ph: Phantom) -> float:
    """Smallest det grad phi over the grid's movable voxels (as material points) and the 10
    phases; the deformation is invertible iff it is positive."""
    x = ph.grid.centres(ph._base()["support"])
    return min(float(ph.deformation.jacobian(x, *phase_amplitude(s)).min(initial=1.0))
               for s in range(N_PHASES))


def _box_indices(grid: Grid, centre: np.ndarray, reach_cm: float) -> np.ndarray:
    """Flat grid indices of the voxels within a cube of half-width ``reach_cm`` about centre."""
    h = grid.voxel_size_cm
    o = np.asarray(grid.origin_cm)
    lo = np.clip(np.floor((centre - reach_cm - o) / h).astype(int), 0, grid.shape)
    hi = np.clip(np.ceil((centre + reach_cm - o) / h).astype(int) + 1, 0, grid.shape)
    ijk = np.meshgrid(*[np.arange(lo[d], hi[d]) for d in range(3)], indexing="ij")
    return np.ravel_multi_index([g.ravel() for g in ijk], grid.shape)


def _calibrate(ph: Phantom, target_volume: float, target_motion: float) -> dict:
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
        pts = ph.grid.centres(_box_indices(ph.grid, tumour.centre, reach))

        def material(deform, pts=pts):
            Xs = [_inverse(deform, pts, *phase_amplitude(s)) for s in range(N_PHASES)]
            return Xs, [ph.tumour_bed(X) for X in Xs]

        def motion(deform, tumour, Xs, pts=pts):
            itv = np.zeros(len(pts), bool)
            for X, bed in zip(*Xs, strict=True):
                itv |= tumour.inside(X) & bed
            return _motion_of(deform, pts[itv])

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
    deform = _make_deformation(A, A.motion_scale_cm)
    ref = A.reference_phase if reference_phase is None else int(reference_phase)
    ph = Phantom(name=cfg.name, grid=grid, anatomy=A, tumour=tumour, deformation=deform,
                 reference_phase=ref)
    if A.calibrate:
        ph.calibration = _calibrate(ph, cfg.patient.ctv_volume_cm3, cfg.patient.motion_cm)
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
