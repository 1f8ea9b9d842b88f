"""The HDF5 spot-data layout, in one place (documented for other tools in docs/data-format.md).

Everything that reads or writes ``data/<phantom>.h5`` goes through this package; import from
``ipao.core.store``, its one public surface. Four rooms:

* :mod:`.spot_data`: the spot-data file: :class:`SpotData`, :func:`write_spot_data`,
  :func:`read_spot_data`, :func:`validate_spot_data`, the extra-amplitude phases
  (:func:`add_extra_dose`, :func:`read_extra_dose`).
* :mod:`.plans`: plans in sidecar files ``data/<phantom>.plans/<method>.h5``: :class:`Plan`,
  :func:`plans_dir`, :func:`plan_file`, :func:`write_plan`, :func:`read_plan`,
  :func:`list_plans` and the check that a plan belongs to its spot file.
* :mod:`.uncertainty`: perturbed dose (setup and range errors) in sidecar files
  ``data/<phantom>.uncertainty/<scenario>.h5``: :func:`write_uncertainty_dose`,
  :func:`read_uncertainty_dose`, :func:`list_uncertainty`.
* :mod:`.typed`: the typed HDF5 reader (:func:`typed_value`, :func:`typed_attr`,
  :func:`open_h5`) both files are read through.

The contract's numbers (:data:`N_PHASES`, :data:`REQUIRED_ROIS`, format name and schema version)
live in :mod:`ipao.core.schema`. Writes are atomic: the file is written under a temporary name in
the same directory and renamed over the target, so a reader never sees a half-written file.
Reads validate the schema version, the presence, shape and dtype of every dataset and the
finiteness and sign of the dose-influence matrices, and fail with a one-line
:class:`ipao.errors.StoreError`.
"""

from ..schema import FORMAT_NAME, N_PHASES, REQUIRED_ROIS, SCHEMA_VERSION
from .plans import (
    MAX_SPOT_WEIGHT_MU,
    PLAN_FORMAT_NAME,
    PLAN_SCHEMA_VERSION,
    Plan,
    check_plan_weights,
    check_plans_dir,
    list_plans,
    plan_file,
    plans_dir,
    read_plan,
    write_plan,
)
from .spot_data import (
    EXTRA_DOSE_GROUP,
    MAX_EXTRA_AMPLITUDES,
    SpotData,
    SpotTable,
    add_extra_dose,
    read_extra_dose,
    read_spot_data,
    validate_spot_data,
    write_spot_data,
)
from .typed import open_h5, typed_attr, typed_value
from .uncertainty import (
    PERTURBED_SIZE_FACTOR,
    check_room_for_uncertainty,
    list_uncertainty,
    nominal_dose_bytes,
    read_robust_stack,
    read_uncertainty_dose,
    uncertainty_attrs,
    uncertainty_dir,
    uncertainty_file,
    write_uncertainty_dose,
)

__all__ = [
    "PERTURBED_SIZE_FACTOR",
    "check_room_for_uncertainty",
    "list_uncertainty",
    "nominal_dose_bytes",
    "read_robust_stack",
    "read_uncertainty_dose",
    "uncertainty_attrs",
    "uncertainty_dir",
    "uncertainty_file",
    "write_uncertainty_dose",
    "EXTRA_DOSE_GROUP",
    "FORMAT_NAME",
    "MAX_EXTRA_AMPLITUDES",
    "MAX_SPOT_WEIGHT_MU",
    "N_PHASES",
    "PLAN_FORMAT_NAME",
    "PLAN_SCHEMA_VERSION",
    "REQUIRED_ROIS",
    "SCHEMA_VERSION",
    "Plan",
    "SpotData",
    "SpotTable",
    "add_extra_dose",
    "check_plan_weights",
    "check_plans_dir",
    "list_plans",
    "open_h5",
    "plan_file",
    "plans_dir",
    "read_extra_dose",
    "read_plan",
    "read_spot_data",
    "typed_attr",
    "typed_value",
    "validate_spot_data",
    "write_plan",
    "write_spot_data",
]
