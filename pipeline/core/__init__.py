"""Core: what every stage shares and nothing physical.

Owns the typed, validated configuration (:mod:`.config`), the error taxonomy (:mod:`.errors`:
every user-facing error is an :class:`~.errors.IpaoError`, printed as one line with exit status
2), the HDF5 contract between stages (:mod:`.store`, documented in docs/data-format.md; the
numbers it shares with the configuration in :mod:`.schema`), provenance (:mod:`.provenance`)
and atomic file writes (:mod:`.atomic`).

May import: the standard library and third-party packages only (no other ipao subpackage).
"""
