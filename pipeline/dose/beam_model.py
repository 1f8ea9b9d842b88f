"""Machine (beam) model: spot size in air, energy spread and protons per MU versus energy.

A beam model file is TOML with parallel arrays over nominal energy (see ``data/beam_model.toml``
for the documented default machine)::

    name = "my-machine"                # optional, str
    description = "..."                # optional, str
    energy_mev     = [70.0, ..., 230.0]  # strictly increasing, MeV, within 1-300 MeV
    sigma_air_cm   = [...]   # spot sigma in air at isocentre, cm, in (0, 5]
    sigma_e_mev    = [...]   # energy spread, one standard deviation, ABSOLUTE in MeV, in [0, 20]
    protons_per_mu = [...]   # protons per monitor unit, in (1e5, 1e12)

Values at energies between the tabulated ones are interpolated linearly in energy.

A range shifter (:class:`ipao.dose.range_shifter.RangeShifter`) is part of the beam a field
sends, not of the machine file: :meth:`BeamModel.with_range_shifter` gives the same machine
with the slab in the beam, whose look-ups (:meth:`BeamModel.patient_beam`, spot size in air,
protons per MU) describe the beam as it reaches the patient; the pencil-beam tables, and so
both dose engines, read it from there.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..core.config import data_file
from ..core.errors import ConfigError
from .range_energy import E_MAX_MEV, E_MIN_MEV

_TABLE_KEYS = {
    # key: (lower bound, lower inclusive, upper bound, description of allowed range)
    "energy_mev": (E_MIN_MEV, True, E_MAX_MEV, f"{E_MIN_MEV:g} <= E <= {E_MAX_MEV:g} MeV"),
    "sigma_air_cm": (0.0, False, 5.0, "0 < sigma_air <= 5 cm"),
    "sigma_e_mev": (0.0, True, 20.0, "0 <= sigma_E <= 20 MeV"),
    "protons_per_mu": (1e5, False, 1e12, "1e5 < protons_per_mu <= 1e12"),
}
_TEXT_KEYS = {"name", "description"}


def default_beam_model_path() -> Path:
    """Path of the default machine: ``beam_model.toml`` of the user's data directory, else the
    packaged one (:func:`ipao.core.config.data_file`)."""
    return data_file("beam_model.toml")


@dataclass(frozen=True, eq=False)
class BeamModel:
    """Tabulated pencil-beam machine data.

    Attributes
    ----------
    energy_mev : ndarray, shape (n,)
        Nominal energies, strictly increasing, MeV.
    sigma_air_cm : ndarray, shape (n,)
        Spot size (one standard deviation) in air at isocentre, cm.
    sigma_e_mev : ndarray, shape (n,)
        Energy spread (one standard deviation), absolute, MeV.
    protons_per_mu : ndarray, shape (n,)
        Number of protons per monitor unit.
    name : str
        Machine name.
    source : str
        File the model was read from (or ``"<memory>"``).
    range_shifter : RangeShifter or None
        The slab in the beam (:meth:`with_range_shifter`), None for the open beam.
    """

    energy_mev: np.ndarray
    sigma_air_cm: np.ndarray
    sigma_e_mev: np.ndarray
    protons_per_mu: np.ndarray
    name: str = "unnamed"
    source: str = "<memory>"
    description: str = field(default="", repr=False)
    range_shifter: object = None   # ipao.dose.range_shifter.RangeShifter or None

    def __post_init__(self) -> None:
        arrays = {}
        for key in _TABLE_KEYS:
            arrays[key] = _validated_array(getattr(self, key), key, self.source)
            object.__setattr__(self, key, arrays[key])
        n = {len(a) for a in arrays.values()}
        if len(n) != 1:
            lengths = ", ".join(f"{k}={len(a)}" for k, a in arrays.items())
            raise ConfigError(f"{self.source}: tables must have equal lengths (got {lengths})")
        if len(self.energy_mev) < 2:
            raise ConfigError(f"{self.source}: key 'energy_mev': needs at least 2 energies")
        if np.any(np.diff(self.energy_mev) <= 0):
            raise ConfigError(
                f"{self.source}: key 'energy_mev': energies must be strictly increasing"
            )

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_toml(cls, path: str | Path) -> BeamModel:
        """Read and validate a beam-model TOML file.

        Raises
        ------
        ConfigError
            One line naming the file, the key and the allowed range, for a missing or unreadable
            file, unknown or missing keys, non-numeric or out-of-range values, unequal table
            lengths or non-increasing energies.
        """
        path = Path(path)
        try:
            with path.open("rb") as fh:
                raw = tomllib.load(fh)
        except FileNotFoundError:
            raise ConfigError(f"{path}: beam model file not found") from None
        except (OSError, tomllib.TOMLDecodeError) as exc:
            raise ConfigError(f"{path}: cannot read beam model: {exc}") from None
        allowed = set(_TABLE_KEYS) | _TEXT_KEYS
        for key in raw:
            if key not in allowed:
                raise ConfigError(
                    f"{path}: unknown key '{key}' (allowed: {', '.join(sorted(allowed))})"
                )
        for key in _TABLE_KEYS:
            if key not in raw:
                raise ConfigError(f"{path}: missing key '{key}' ({_TABLE_KEYS[key][3]})")
        for key in _TEXT_KEYS:
            if key in raw and not isinstance(raw[key], str):
                raise ConfigError(f"{path}: key '{key}' must be a string")
        return cls(
            energy_mev=raw["energy_mev"],
            sigma_air_cm=raw["sigma_air_cm"],
            sigma_e_mev=raw["sigma_e_mev"],
            protons_per_mu=raw["protons_per_mu"],
            name=raw.get("name", path.stem),
            description=raw.get("description", ""),
            source=str(path),
        )

    # ------------------------------------------------------------------ look-ups
    @property
    def energy_range_mev(self) -> tuple[float, float]:
        """Lowest and highest tabulated energy, MeV."""
        return float(self.energy_mev[0]), float(self.energy_mev[-1])

    def check_energy(self, energy_mev) -> np.ndarray:
        """Return energies as an array; raise ConfigError if any lies outside the table."""
        e = np.asarray(energy_mev, dtype=float)
        lo, hi = self.energy_range_mev
        tol = 1e-9 * hi
        if e.size and (not np.all(np.isfinite(e)) or e.min() < lo - tol or e.max() > hi + tol):
            bad = e[~np.isfinite(e) | (e < lo - tol) | (e > hi + tol)].flat[0]
            raise ConfigError(
                f"{self.source}: energy {bad:g} MeV outside beam model '{self.name}' "
                f"({lo:g}-{hi:g} MeV)"
            )
        return e

    def _interp(self, energy_mev, table: np.ndarray):
        e = self.check_energy(energy_mev)
        out = np.interp(e, self.energy_mev, table)
        return float(out) if out.ndim == 0 else out

    def with_range_shifter(self, shifter) -> BeamModel:
        """This machine with ``shifter`` (a :class:`~ipao.dose.range_shifter.RangeShifter`, or
        None for the open beam) in the beam."""
        return dataclasses.replace(self, range_shifter=shifter)

    def _per_energy(self, energy_mev, fn):
        e = self.check_energy(energy_mev)
        out = np.array([fn(float(v)) for v in e.ravel()]).reshape(e.shape)
        return float(out) if out.ndim == 0 else out

    def sigma_air_at(self, energy_mev):
        """Spot sigma in air at isocentre, cm, at nominal ``energy_mev`` (scalar or array,
        MeV); with a range shifter widened in quadrature by its scattering
        (:meth:`~ipao.dose.range_shifter.RangeShifter.sigma_at_isocentre_cm`)."""
        base = self._interp(energy_mev, self.sigma_air_cm)
        rs = self.range_shifter
        if rs is None:
            return base
        return np.hypot(base, self._per_energy(energy_mev, rs.sigma_at_isocentre_cm))

    def sigma_e_at(self, energy_mev):
        """Absolute energy spread (one standard deviation) of the machine, MeV, at nominal
        ``energy_mev`` (before any range shifter; :meth:`patient_beam` gives the one after)."""
        return self._interp(energy_mev, self.sigma_e_mev)

    def protons_per_mu_at(self, energy_mev):
        """Protons per monitor unit at nominal ``energy_mev`` that reach the patient (with a
        range shifter, less those lost to nuclear interactions in it)."""
        base = self._interp(energy_mev, self.protons_per_mu)
        rs = self.range_shifter
        if rs is None:
            return base
        return base * self._per_energy(energy_mev, rs.fluence_factor)

    def patient_beam(self, energy_mev: float) -> tuple[float, float, float]:
        """The beam of nominal ``energy_mev`` as it enters the patient: kinetic energy (MeV),
        energy spread (MeV, one sd) and spot sigma in air at the isocentre (cm). Without a
        range shifter the machine's values."""
        e = float(self.check_energy(energy_mev))
        sigma_e = float(self.sigma_e_at(e))
        rs = self.range_shifter
        if rs is None:
            return e, sigma_e, float(self.sigma_air_at(e))
        return (rs.residual_energy_mev(e), rs.residual_energy_spread_mev(e, sigma_e),
                float(self.sigma_air_at(e)))


def _validated_array(value, key: str, source: str) -> np.ndarray:
    lo, lo_incl, hi, allowed = _TABLE_KEYS[key]
    if isinstance(value, np.ndarray):
        seq = value.tolist()
    elif isinstance(value, list | tuple):
        seq = list(value)
    else:
        raise ConfigError(f"{source}: key '{key}' must be an array of numbers ({allowed})")
    for v in seq:
        if isinstance(v, bool) or not isinstance(v, int | float):
            raise ConfigError(f"{source}: key '{key}': value {v!r} is not a number ({allowed})")
        ok = math.isfinite(v) and (v >= lo if lo_incl else v > lo) and v <= hi
        if not ok:
            raise ConfigError(f"{source}: key '{key}': value {v!r} out of range ({allowed})")
    return np.asarray(seq, dtype=float)


def load_default_beam_model() -> BeamModel:
    """The generic IBA-like machine shipped in ``data/beam_model.toml``."""
    return BeamModel.from_toml(default_beam_model_path())
