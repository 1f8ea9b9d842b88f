"""A laterally integrated depth dose commissioned in water, in place of Bortfeld's curve.

A planning system's beam model takes its depth dose from measurements (or Monte Carlo) in a
water tank at each machine energy. ``pencil-v2-mcidd`` does the same with MCsquare: the
laterally integrated dose of one spot per beam-model energy in a water box (the table in
``data/depth_dose_mcsquare.csv``, made by ``python -m ipao.commission_depth_dose``; Gy cm² per
proton in slabs along the beam). Between two
tabulated energies E1 < E < E2 the curves are interpolated over depth in units of each energy's
CSDA range R (the two cumulative curves at z R_i / R, each normalised to 1, mixed linearly in
E) and their integrals linearly; the cumulative through the slab edges is a monotone cubic
(PCHIP), so a voxel's box average (:mod:`ipao.dose.influence_v2`) integrates the table exactly
where a slab edge is a box edge.

Only the depth dose changes: the lateral model, the range tables and the machine are those of
the beam model; the table must have been made with that machine (its name is checked).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np
from scipy.interpolate import PchipInterpolator

from ..core.errors import ConfigError
from .range_energy import csda_range_cm
from .tables import PencilBeamTable

#: The table shipped with ipao (MCsquare Release_1.1 in water, the generic machine), in the
#: data directory (the user's, else the packaged one: :func:`ipao.core.config.data_file`).
DEFAULT_TABLE_NAME = "depth_dose_mcsquare.csv"


@dataclass(frozen=True, eq=False)
class CommissionedDepthDose:
    """Depth doses in water per energy: ``edges_cm[i]`` (slab edges from the entrance, cm) and
    ``cumulative[i]`` (∫ IDD dz at those edges, Gy cm³ per proton) for ``energy_mev[i]``."""

    energy_mev: np.ndarray
    edges_cm: tuple
    cumulative: tuple
    machine: str
    source: str

    def _curve(self, i: int) -> tuple[PchipInterpolator, float, float]:
        c = self.cumulative[i]
        return PchipInterpolator(self.edges_cm[i], c, extrapolate=False), float(c[-1]), float(
            self.edges_cm[i][-1])

    def cumulative_at(self, energy_mev: float, depth_cm: np.ndarray) -> np.ndarray:
        """∫_0^z IDD dz' (Gy cm³ per proton) at ``depth_cm`` for ``energy_mev`` (interpolated
        between the two tabulated neighbours, module docstring)."""
        e = float(energy_mev)
        en = self.energy_mev
        if not en[0] <= e <= en[-1]:
            raise ConfigError(f"commissioned depth dose: {e:g} MeV outside its table "
                              f"({en[0]:g}-{en[-1]:g} MeV, {self.source})")
        j = int(np.clip(np.searchsorted(en, e) - 1, 0, len(en) - 2))
        w = 0.0 if en[j + 1] == en[j] else (e - en[j]) / (en[j + 1] - en[j])
        r = float(csda_range_cm(e))
        z = np.asarray(depth_cm, float)
        total, mixed = 0.0, np.zeros_like(z)
        for i, wi in ((j, 1.0 - w), (j + 1, w)):
            if wi == 0.0:
                continue
            curve, integral, end = self._curve(i)
            zi = np.clip(z * float(csda_range_cm(en[i])) / r, 0.0, end)
            mixed += wi * np.nan_to_num(curve(zi)) / integral
            total += wi * integral
        return total * mixed


@lru_cache(maxsize=512)
def commissioned_table(table: PencilBeamTable, dd: CommissionedDepthDose) -> PencilBeamTable:
    """``table`` with its depth dose (and cumulative) from ``dd`` at the table's energy and
    depths; the point depth dose is the cumulative's derivative on the table grid. Cached by
    the two objects (both compared by identity, and the water tables are cached themselves), so
    every field and phase of a file shares one commissioned table per energy."""
    z = table.depth_cm
    cum = dd.cumulative_at(table.energy_mev, z)
    idd = np.maximum(np.gradient(cum, table.step_cm), 0.0)
    for a in (cum, idd):
        a.setflags(write=False)
    return dataclasses.replace(table, idd_gy_cm2=idd, idd_cumulative=cum)


def commissioned_tables(tables: list[PencilBeamTable], beam_model, engine_name: str
                        ) -> list[PencilBeamTable]:
    """``tables`` with the shipped commissioned depth dose (:func:`commissioned_table`); a
    one-line :class:`ConfigError` when the table was made for another machine."""
    dd = load_commissioned_depth_dose()
    if dd.machine and dd.machine != beam_model.name:
        raise ConfigError(f"engine {engine_name}: the depth-dose table ({dd.source}) was "
                          f"commissioned for machine '{dd.machine}', not '{beam_model.name}'")
    return [commissioned_table(t, dd) for t in tables]


@lru_cache(maxsize=4)
def load_commissioned_depth_dose(path: str | Path | None = None) -> CommissionedDepthDose:
    """Read a depth-dose table (CSV: ``energy_mev, depth_lo_cm, depth_hi_cm, idd_gy_cm2``, one
    row per slab, ``#`` header lines, one of them ``# machine = <name>``).

    Raises
    ------
    ConfigError
        One line for a missing file, a table without rows, energies not increasing, or slabs
        that do not tile the depth from 0.
    """
    if path is None:
        from ..core.config import data_file
        path = data_file(DEFAULT_TABLE_NAME)
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"{p}: commissioned depth-dose table not found (python -m "
                          "ipao.commission_depth_dose makes it)")
    machine = ""
    for line in p.read_text().splitlines():
        if line.startswith("# machine = "):
            machine = line.split("=", 1)[1].strip()
    try:
        rows = np.loadtxt(p, delimiter=",", comments="#", ndmin=2, usecols=(0, 1, 2, 3),
                          encoding="utf-8")
    except ValueError as exc:
        raise ConfigError(f"{p}: not a depth-dose table ({exc})") from None
    if rows.size == 0:
        raise ConfigError(f"{p}: depth-dose table has no rows")
    energies = np.unique(rows[:, 0])
    edges, cums = [], []
    for e in energies:
        r = rows[rows[:, 0] == e]
        lo, hi, idd = r[:, 1], r[:, 2], r[:, 3]
        if abs(lo[0]) > 1e-9 or np.any(np.abs(lo[1:] - hi[:-1]) > 1e-9) or np.any(hi <= lo):
            raise ConfigError(f"{p}: the slabs of {e:g} MeV do not tile the depth from 0")
        if not np.all(np.isfinite(idd)) or np.any(idd < 0):
            raise ConfigError(f"{p}: negative or non-finite depth dose at {e:g} MeV")
        edges.append(np.concatenate([[0.0], hi]))
        cums.append(np.concatenate([[0.0], np.cumsum(idd * (hi - lo))]))
    return CommissionedDepthDose(energies, tuple(edges), tuple(cums), machine, str(p))
