"""IEC 61217 plan coordinates <-> ipao's patient axes and beam's-eye view (docs/method.md §11.6).

A plan is written for a head-first-supine patient (``PatientPosition`` HFS) on a coplanar
couch (patient support, table-top pitch and roll all 0), the only set-up ipao models.

* **Patient.** DICOM patient coordinates (mm; +x patient left, +y posterior, +z superior)
  are ipao's (cm; x right -> left, y posterior -> anterior, z inferior -> superior) times 10
  with y negated (:func:`patient_mm`, :func:`ipao_cm`), as for the 4DCT
  (:mod:`ipao.dicom.export`).
* **Fixed system f.** With the patient HFS, head towards the gantry: +X_f = patient left
  (ipao +x), +Y_f = towards the gantry = superior (ipao +z), +Z_f = up = anterior (ipao +y).
* **Gantry system g** (gantry angle theta): f rotated by theta about Y_f; the source lies on
  +Z_g = sin(theta) X_f + cos(theta) Z_f, so the beam travels along -Z_g; in ipao axes
  ``-Z_g = (-sin theta, -cos theta, 0)`` = :func:`ipao.model.geometry.beam_direction`
  (gantry 0 from anterior, 90 from the patient's left).
* **Beam-limiting-device system b** (collimator angle 0): b = g, so
  ``X_b = cos(theta) X_f - sin(theta) Z_f = (cos theta, -sin theta, 0)`` and ``Y_b = Y_f =
  (0, 0, 1)`` in ipao axes: exactly ipao's beam's-eye-view axes ``(u, w)``
  (:func:`ipao.model.geometry.beam_lateral_axes`).

Hence a ``ScanSpotPositionMap`` pair (X, Y), mm at the isocentre plane, is ipao's spot
``(y_cm, z_cm) = (X / 10, Y / 10)``; the spot's central axis passes through the patient point
``isocentre + y_cm u + z_cm w`` (cm). ipao's fast scan direction (serpentine rows along
``y_cm``) is X_b.
"""

from __future__ import annotations

import numpy as np

from ..model.geometry import beam_direction, beam_lateral_axes

#: Angles (degrees) closer to 0 than this count as 0 (DICOM decimal strings of 0 or 360).
ANGLE_TOL_DEG = 1e-3


def patient_mm(p_cm) -> np.ndarray:
    """DICOM patient coordinates (mm) of ipao positions (cm), shape ``(..., 3)``."""
    p = np.asarray(p_cm, float) * 10.0
    return p * np.array([1.0, -1.0, 1.0])


def ipao_cm(p_mm) -> np.ndarray:
    """ipao positions (cm) of DICOM patient coordinates (mm), shape ``(..., 3)``."""
    p = np.asarray(p_mm, float) / 10.0
    return p * np.array([1.0, -1.0, 1.0])


def spot_map_mm(y_cm, z_cm) -> np.ndarray:
    """``ScanSpotPositionMap`` values (X1, Y1, X2, Y2, ...) in mm of ipao BEV spots (cm)."""
    return np.stack([np.asarray(y_cm, float), np.asarray(z_cm, float)], axis=1).ravel() * 10.0


def spot_bev_cm(position_map) -> tuple[np.ndarray, np.ndarray]:
    """ipao BEV spot positions ``(y_cm, z_cm)`` of a ``ScanSpotPositionMap`` (mm)."""
    m = np.asarray(position_map, float).reshape(-1, 2) / 10.0
    return m[:, 0], m[:, 1]


def spot_axis_point_cm(isocentre_cm, gantry_deg: float, y_cm, z_cm) -> np.ndarray:
    """Where spots' central axes cross the isocentre plane, ipao cm, shape ``(n, 3)``."""
    u, w = beam_lateral_axes(float(gantry_deg))
    return (np.asarray(isocentre_cm, float)[None, :] + np.asarray(y_cm, float)[:, None] * u
            + np.asarray(z_cm, float)[:, None] * w)


def iec_beam_axes(gantry_deg: float) -> dict[str, np.ndarray]:
    """X_b, Y_b and the beam direction (-Z_g) in ipao axes (module docstring)."""
    u, w = beam_lateral_axes(float(gantry_deg))
    return {"X_b": u, "Y_b": w, "beam": beam_direction(float(gantry_deg))}


def is_zero_angle(deg) -> bool:
    """True for an angle of 0 (or 360) degrees."""
    a = float(deg) % 360.0
    return min(a, 360.0 - a) < ANGLE_TOL_DEG
