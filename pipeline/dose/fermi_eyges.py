"""Fermi–Eyges lateral spread in a heterogeneous medium, in geometric coordinates (``pencil-v2``).

The projected lateral variance of a parallel pencil at geometric depth ``t`` along its ray is
(Fermi–Eyges; B. Gottschalk, "Techniques of proton radiotherapy: transport theory",
arXiv:1204.4470, 2012, eqs. for the moments A0, A1, A2)

    sigma^2(t) = ∫_0^t (t - t')^2 T(t') dt' = t^2 A0(t) - 2 t A1(t) + A2(t),
    A_n(t) = ∫_0^t t'^n T(t') dt',

with the drift ``t - t'`` in *geometric* cm and ``T`` the scattering power per geometric cm of
the material there: ``T(t') = f(t') T_w(w(t'))``, ``T_w`` water's Highland scattering power at
the residual energy of water-equivalent depth ``w(t')`` (the same law as the depth dose,
:mod:`ipao.dose.lateral`) and ``f = rho X0_w / X0`` the material's scattering power relative to
water per geometric cm (:mod:`ipao.dose.scatter`). Highland's logarithmic correction is applied
to the width with the thickness traversed in radiation lengths, ``∫ f dt' / X0_w`` (water:
``w / X0_w``, as in v1). Beyond the CSDA range the width is held constant (as in v1).

Integration along each ray of the field's beam-aligned lattice (:func:`ipao.dose.raytrace.
beam_lattice`, step ``h``): the ray tracing's trapezoid rule is a step function with the
material of each sample over the half-steps either side of it, so each half-step is a uniform
slab of RSP ``rho`` and scattering ratio ``f``, where ``t' = t_a + (w' - w_a) / rho``. Its
contribution to ``A_n`` is exact given water's cumulative moments ``M_n(w) = ∫_0^w w'^n T_w``
(tabulated per energy, :func:`ipao.dose.lateral.mcs_moments_on_grid`; a half-step thinner than
two table steps, as in air, takes ``T_w`` constant over it instead):

    dA0 = (f/rho) mu0,   dA1 = (f/rho) (t_a mu0 + mu1/rho),
    dA2 = (f/rho) (t_a^2 mu0 + 2 t_a mu1/rho + mu2/rho^2),
    mu_n = ∫_{w_a}^{w_b} (w' - w_a)^n T_w(w') dw'.

In water (``rho = f = 1``) ``t' = w' + const`` and the result is v1's ``sigma_MCS(w)^2`` to
rounding. The kernel returns, per lattice sample, the *excess* ``sigma_v2^2 - sigma_v1(w)^2``
(0 in water), which is interpolated trilinearly to the points and added to v1's tabulated
``sigma_MCS(w)^2`` there: in water, v2's width is v1's exactly, at any gantry angle.

The moments depend on the energy through ``T_w``, so the excess is computed per energy layer on
the whole lattice (one float32 array at a time) and kept only at the points (or along the
sub-beam axes): memory ``n_points x n_energies`` floats per field.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

from .lateral import X0_WATER_CM
from .raytrace import BeamLattice
from .tables import PencilBeamTable


@nb.njit(cache=True, inline="always")
def _lin(tab, step, n, x_cm):
    x = x_cm / step
    if x <= 0.0:
        return tab[0]
    if x >= n - 1:
        return tab[n - 1]
    i = int(x)
    f = x - i
    return tab[i] + f * (tab[i + 1] - tab[i])


@nb.njit(cache=True, inline="always")
def _corr2(thick):
    if thick <= 0.0:
        return 0.0
    c = 1.0 + math.log10(max(thick, 1e-6) / X0_WATER_CM) / 9.0
    c = max(c, 0.0)
    return c * c


@nb.njit(cache=True, parallel=True)
def _excess_kernel(rsp, fsc, h, m0, m1, m2, step, n, r0, out):
    na, nb_, nt = rsp.shape
    hh = 0.5 * h
    for ray in nb.prange(na * nb_):
        i = ray // nb_
        j = ray % nb_
        a0 = 0.0
        a1 = 0.0
        a2 = 0.0
        thick = 0.0
        w = 0.0
        t = 0.0
        t_end = -1.0  # geometric depth where w reached r0 (then the width is held)
        thick_end = 0.0
        q0 = 0.0  # water moments at the current w
        q1 = 0.0
        q2 = 0.0
        out[i, j, 0] = 0.0
        for m in range(1, nt):
            for half in range(2):
                rho = rsp[i, j, m - 1] if half == 0 else rsp[i, j, m]
                f = fsc[i, j, m - 1] if half == 0 else fsc[i, j, m]
                if rho > 0.0 and t_end < 0.0:
                    wa = w
                    wb = w + rho * hh
                    b0 = _lin(m0, step, n, wb)
                    b1 = _lin(m1, step, n, wb)
                    b2 = _lin(m2, step, n, wb)
                    mu0 = b0 - q0
                    dw = wb - wa
                    if dw >= 2.0 * step:
                        s1 = b1 - q1
                        mu1 = s1 - wa * mu0
                        mu2 = (b2 - q2) - 2.0 * wa * s1 + wa * wa * mu0
                    else:
                        # thinner than two table steps (air, tissue edges): the linearly
                        # interpolated M1, M2 put the scattering at the table cell's centroid,
                        # which 1/rho would magnify; take T constant over the half-step instead
                        mu1 = 0.5 * dw * mu0
                        mu2 = dw * dw * mu0 / 3.0
                    k = 1.0 / rho
                    c = f * k
                    a0 += c * mu0
                    a1 += c * (t * mu0 + k * mu1)
                    a2 += c * (t * t * mu0 + 2.0 * t * k * mu1 + k * k * mu2)
                    if wb >= r0:
                        t_end = t + (r0 - wa) * k
                        thick_end = thick + f * (r0 - wa) * k
                    q0 = b0
                    q1 = b1
                    q2 = b2
                    w = wb
                elif rho > 0.0:
                    w += rho * hh
                thick += f * hh
                t += hh
            te = t if t_end < 0.0 else t_end
            le = thick if t_end < 0.0 else thick_end
            var2 = max(te * te * a0 - 2.0 * te * a1 + a2, 0.0) * _corr2(le)
            wc = min(w, r0)
            v1 = wc * wc * _lin(m0, step, n, wc) - 2.0 * wc * _lin(m1, step, n, wc) + _lin(
                m2, step, n, wc)
            out[i, j, m] = var2 - max(v1, 0.0) * _corr2(wc)


def mcs_excess_on_lattice(lat: BeamLattice, table: PencilBeamTable) -> np.ndarray:
    """``sigma_MCS,v2^2 - sigma_MCS,v1(w)^2`` (cm²) on every sample of the lattice for one energy.

    Parameters
    ----------
    lat : BeamLattice
        With ``samples = (rsp, f)``: the resampled RSP and scattering ratio
        (:func:`ipao.dose.scatter.scatter_from_rsp`).
    table : PencilBeamTable
        The energy's water tables (``mcs_moments``).

    Returns
    -------
    ndarray, float32, shape of ``lat.cum``
    """
    rsp, fsc = lat.samples[0], lat.samples[1]
    m = table.mcs_moments
    out = np.empty(rsp.shape, dtype=np.float32)
    _excess_kernel(rsp, fsc, float(lat.step_cm), m[0], m[1], m[2], float(table.step_cm),
                   int(m.shape[1]), float(table.csda_range_cm), out)
    return out


def sigma_mcs_slab_cm(depth_cm, energy_mev: float, rsp: float, f: float,
                      step_cm: float = 1e-4) -> np.ndarray:
    """Closed-form reference: sigma_MCS (cm) at geometric depths in a homogeneous slab of
    relative stopping power ``rsp`` and scattering ratio ``f`` starting at depth 0.

    In a uniform medium ``w = rsp t`` and ``T(t') = f T_w(rsp t')``, so
    ``sigma^2(t) = (f / rsp^3) ∫_0^{w} (w - w')^2 T_w(w') dw'`` with ``w = rsp t``: the water
    variance at the same water-equivalent depth times ``f / rsp^3``, and Highland's correction on
    ``f t``. Evaluated here by direct quadrature on a fine grid (independently of the tables).
    """
    from .lateral import (
        E_FLOOR_MEV,
        HIGHLAND_ES_MEV,
        highland_log_correction,
        momentum_velocity_mev,
    )
    from .range_energy import BORTFELD_P, bortfeld_alpha, csda_range_cm

    t = np.atleast_1d(np.asarray(depth_cm, dtype=float))
    r0 = float(csda_range_cm(energy_mev))
    alpha = bortfeld_alpha(energy_mev)
    out = np.empty(t.shape)
    for i, ti in enumerate(t):
        w = min(rsp * ti, r0)
        te = w / rsp
        tp = np.linspace(0.0, te, max(int(te / step_cm), 2) + 1)
        resid = np.maximum((np.maximum(r0 - rsp * tp, 0.0) / alpha) ** (1.0 / BORTFELD_P), E_FLOOR_MEV)
        tw = (HIGHLAND_ES_MEV / momentum_velocity_mev(resid)) ** 2 / X0_WATER_CM
        var = np.trapezoid((te - tp) ** 2 * f * tw, tp)
        out[i] = math.sqrt(max(var, 0.0)) * float(highland_log_correction(f * te))
    return out.reshape(np.shape(depth_cm))
