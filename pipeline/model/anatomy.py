"""The anatomy of the synthetic 4D thorax phantoms: the ``[anatomy]`` table and the shapes.

The anatomy is analytic, defined in the undeformed configuration (amplitude 0 = end-exhale):
an elliptic-cylinder body; two lungs, each an elliptic "footprint" column with an
ellipsoidal apex above ``lung_centre_cm[2]`` and a paraboloid diaphragm dome as its base (the
right dome higher than the left, as the liver lifts it); the liver under the right dome; the
heart (ellipsoid, resting on the left dome), the esophagus and the spine (cylinders); and a
tumour with a smooth irregular surface (docs/method.md §2.2).

Everything here is the undeformed configuration; the breathing deformation that moves it is
:mod:`.deformation`, the phantom that puts both on a voxel grid :mod:`.phantom`. Units: cm,
g/cm^3.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from ..core.config import PhantomConfig, build, check
from ..core.schema import N_PHASES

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
    # lung texture (a data ablation; docs/method.md §2.3): the parenchyma's density times a
    # log-normal random field of mean 1 and relative standard deviation lung_texture_sd, whose
    # integral scale along a line is lung_texture_length_cm; 0 = the smooth lung (default)
    lung_texture_sd: float = field(default=0.0, metadata=check(0.0, 1.0))
    lung_texture_length_cm: float = field(default=0.6, metadata=check(0.1, 10.0))
    lung_texture_seed: int = field(default=1, metadata=check(0, 2**31 - 1))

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
        if self.lung_texture_sd > 0.0 and self.lung_texture_length_cm < texture_min_length_cm(
                self.voxel_size_cm):
            return (f"lung_texture_length_cm: {self.lung_texture_length_cm} cm is finer than the "
                    f"texture lattice resolves at voxel_size_cm = {self.voxel_size_cm}; use at "
                    f"least {texture_min_length_cm(self.voxel_size_cm):.3f} cm")
        return None


def anatomy_config(cfg: PhantomConfig) -> AnatomyConfig:
    """Validate the ``[anatomy]`` table of a phantom configuration."""
    return build(AnatomyConfig, dict(cfg.anatomy), cfg.source or cfg.name, "anatomy.")


def with_lung_texture(cfg: PhantomConfig, sd: float) -> PhantomConfig:
    """``cfg`` with ``anatomy.lung_texture_sd = sd``, everything else kept, the name too (so a
    textured phantom's scenarios and seeds are the smooth phantom's)."""
    return replace(cfg, anatomy={**cfg.anatomy, "lung_texture_sd": float(sd)})


# --------------------------------------------------------------------------------------------
# Shapes
# --------------------------------------------------------------------------------------------

def ellipsoid_rho(x: np.ndarray, centre, semi) -> np.ndarray:
    """Normalised ellipsoidal radius |D^-1 (x - c)| (1 on the surface)."""
    v = (x - np.asarray(centre, float)) / np.asarray(semi, float)
    return np.sqrt(np.einsum("ij,ij->i", v, v))


def cylinder_rho(x: np.ndarray, centre_xy, semi_xy) -> np.ndarray:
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
# Lung texture
# --------------------------------------------------------------------------------------------

#: Integral scale of a Gaussian-smoothed white noise over the smoothing kernel's sigma: its
#: autocorrelation is a Gaussian of sigma sqrt(2) sigma_k, whose integral along a line is
#: sqrt(2 pi) sqrt(2) sigma_k = 2 sqrt(pi) sigma_k.
_INTEGRAL_SCALE_PER_SIGMA = 2.0 * np.sqrt(np.pi)


def texture_min_length_cm(voxel_size_cm: float) -> float:
    """Shortest integral scale the texture lattice (pitch half a voxel) resolves: the
    smoothing kernel's sigma must be at least one lattice pitch, cm."""
    return _INTEGRAL_SCALE_PER_SIGMA * 0.5 * float(voxel_size_cm)


class LungTexture:
    """Relative density of the lung parenchyma, a function of the material point.

    A smooth lung (the default) has one density. Real lung on a CT is heterogeneous from voxel
    to voxel (vessels, bronchi, septa), and a proton ray through it collects a water-equivalent
    depth that varies from ray to ray: neighbouring rays of one pencil beam stop at different
    depths, which spreads the beam's Bragg peak. The source's Monte Carlo dose on patient CTs
    has that spread; the analytical engine has it too once the density varies across the
    beam, because every point takes the depth of its own ray (:mod:`ipao.dose.influence`).

    Model: ``tau(X) = exp(s g(X) - s^2 / 2)``, ``s^2 = ln(1 + sd^2)``, with ``g`` a Gaussian
    random field of mean 0 and variance 1 (white noise on a lattice of half-voxel pitch,
    smoothed by a Gaussian kernel), so ``tau`` has mean 1, standard deviation ``sd`` and is
    positive. Its integral scale along a line, ``ell = integral of corr(r) dr``, sets the
    spread of the depth collected over a lung path of length ``L >> ell``:
    ``sd_WEPL ~ RSP_lung sd sqrt(L ell)`` (for ``sd`` small, RSP nearly proportional to density
    around lung; test_phantom checks it on the lattice, :mod:`ipao.dose.depth_spread` on the
    dose engine's ray tracing). The texture is defined in the undeformed configuration and moves with the
    tissue; the density of a phase is ``density_lung tau(X) / det grad phi``, so the lung's
    mass stays conserved.

    Parameters
    ----------
    sd : float
        Relative standard deviation of the density, unitless, > 0.
    length_cm : float
        Integral scale ``ell``, cm.
    seed : int
        Seed of the white noise (recorded in the phantom's ``[anatomy]`` table).
    lo_cm, hi_cm : array_like, shape (3,)
        Corners of the box the lattice covers, cm; points outside take the nearest value.
    pitch_cm : float
        Lattice pitch, cm (half the phantom voxel).
    """

    def __init__(self, sd: float, length_cm: float, seed: int, lo_cm, hi_cm,
                 pitch_cm: float):
        from scipy.ndimage import gaussian_filter

        self.sd = float(sd)
        self.length_cm = float(length_cm)
        self.pitch_cm = float(pitch_cm)
        sigma_k = self.length_cm / _INTEGRAL_SCALE_PER_SIGMA
        if sigma_k < self.pitch_cm * (1 - 1e-9):
            raise ValueError(f"lung texture: integral scale {length_cm} cm below the lattice's "
                             f"{_INTEGRAL_SCALE_PER_SIGMA * pitch_cm:.3f} cm")
        self.lo_cm = np.asarray(lo_cm, float)
        shape = np.ceil((np.asarray(hi_cm, float) - self.lo_cm) / self.pitch_cm).astype(int) + 1
        rng = np.random.default_rng(int(seed))
        g = gaussian_filter(rng.standard_normal(tuple(shape)).astype(np.float32),
                            sigma_k / self.pitch_cm, mode="wrap")
        g -= g.mean()
        g /= g.std()            # unit variance on the lattice nodes
        # Between the nodes trilinear interpolation averages correlated neighbours and lowers
        # the variance: at a uniformly random offset by prod over the axes of
        # (2 + rho_1) / 3, rho_1 the lattice's correlation at one pitch along that axis
        # (measured 0.83 at the shortest allowed scale, a 9 % lower sd before this factor).
        # The phases sample the texture at the material points of moved voxels, at arbitrary
        # offsets, so the field is scaled for those.
        rho1 = [float(np.mean(g * np.roll(g, 1, axis=k))) for k in range(3)]
        g /= np.sqrt(np.prod([(2.0 + r) / 3.0 for r in rho1]))
        self._g = g
        self._s = float(np.sqrt(np.log1p(self.sd**2)))

    def __call__(self, X: np.ndarray) -> np.ndarray:
        """Relative density ``tau`` at material points ``X`` (n, 3) cm, trilinear on the lattice."""
        from scipy.ndimage import map_coordinates

        X = np.asarray(X, float).reshape(-1, 3)
        if len(X) == 0:
            return np.empty(0)
        coords = ((X - self.lo_cm) / self.pitch_cm).T
        g = map_coordinates(self._g, coords, order=1, mode="nearest").astype(float)
        return np.exp(self._s * g - 0.5 * self._s**2)
