"""The numbers and names of the spot-data contract that every stage shares.

The spot-data file's format name and schema version, its phase count and the ROIs every file
has (docs/data-format.md). Kept apart from :mod:`.store` so that the configuration
(:mod:`.config`, whose objectives may name these ROIs) and the store (which checks periods and
names against the configuration's limits) depend on it and not on each other. Imports nothing.
"""

FORMAT_NAME = "ipao-spot-data"
SCHEMA_VERSION = 1
N_PHASES = 10
REQUIRED_ROIS = ("CTV", "CTV+1cm", "heart", "esophagus", "healthy lung")
