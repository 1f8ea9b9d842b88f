"""The breathing deformation of the thorax phantoms: mobility field, displacement, inverse.

A breathing phase ``s`` has amplitude ``a`` and half-cycle (``rising`` = inhalation) from
:func:`~ipao.model.motion.phase_amplitude`; its anatomy is the image of the undeformed one
(:mod:`.anatomy`) under ``x = X + u(X, a, rising)``.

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
"""

from __future__ import annotations

import numpy as np

from .anatomy import AnatomyConfig, cylinder_rho, ellipsoid_rho
from .motion import MAX_EXHALE_PHASE, MAX_INHALE_PHASE, phase_amplitude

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
        rho = ellipsoid_rho(x, c, semi)
        return _smoothstep((1.0 + self.heart_transition_cm / m - rho) * m / self.heart_transition_cm)

    def __call__(self, x: np.ndarray) -> np.ndarray:
        x = np.asarray(x, float)
        lung = np.zeros(len(x))
        for c, semi, z_apex, z_dome in self.footprints:
            rho = cylinder_rho(x, c, semi)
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
            s |= (cylinder_rho(x, c, semi + reach_cm) < 1.0) & (x[:, 2] < z_apex + reach_cm)
        if self.heart is not None and self.heart_fraction > 0:
            c, semi = self.heart
            grow = semi * (1.0 + self.heart_transition_cm / float(semi.min())) + reach_cm
            s |= ellipsoid_rho(x, c, grow) < 1.0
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


def forward(deform, X: np.ndarray, a: float, rising: bool) -> np.ndarray:
    X = np.asarray(X, float)
    return X + deform.u(X, a, rising)


def inverse(deform, x: np.ndarray, a: float, rising: bool) -> np.ndarray:
    """Material points X with X + u(X) = x."""
    if a == 0.0:
        return np.asarray(x, float).copy()
    return deform.inverse(x, a, rising)


def motion_of(deform, p_exhale: np.ndarray) -> float:
    a5, r5 = phase_amplitude(MAX_EXHALE_PHASE)
    a0, r0 = phase_amplitude(MAX_INHALE_PHASE)
    X = inverse(deform, p_exhale, a5, r5)
    d = forward(deform, X, a0, r0) - p_exhale
    return float(np.linalg.norm(d, axis=1).mean()) if len(d) else 0.0


def make_deformation(A: AnatomyConfig, scale_cm: float):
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
