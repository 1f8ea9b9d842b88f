"""DICOM: a patient's 4DCT in, a phantom out, and the checks of one against the other.

Owns everything that reads or writes DICOM, or exists only for it:

* :mod:`.read` — a DICOM 4DCT (one CT series per phase) and its RT Structure Set, read and
  checked (one-line errors);
* :mod:`.export` — a phantom as DICOM (``ipao export-dicom``); :func:`~.export.write_4dct`,
  the writer for any slices and outlines;
* :mod:`.contours` — planar contours of voxel masks and masks of contours (even-odd rule), as
  RT Structure Sets mean them;
* :mod:`.hu_calibration` — CT numbers <-> mass density and stopping power (the table);
* :mod:`.registration` — the demons registration (SimpleITK) of the reference phase to every
  phase, its domain on clinical grids and its quality;
* :mod:`.anatomy` — the imported patient, the phantom's stand-in in the dose stage: grid,
  densities, ROI masks from the contours, ITV, the pull maps from the registration;
* :mod:`.spot_import` — the ``ipao import`` stage: a checked 4DCT + plan TOML -> spot file;
* :mod:`.roundtrip` — ``make dicom-roundtrip`` (``python -m ipao.dicom.roundtrip``): a
  phantom through DICOM and back, the study on both;
* :mod:`.bench` — ``ipao bench --dicom``: importing a clinical-size 4DCT, stage by stage.

What stays in :mod:`ipao.model`: nothing of the DICOM side. The registration's numerics are
here, not below: they share no maths with the phantoms. The phantoms' deformation
(:mod:`ipao.model.deformation`) is analytic (a mobility field with an exact inverse); the
registration estimates a displacement field from images and imports nothing of ipao but
:mod:`ipao.core`. The two meet only where the round trip compares them
(:func:`.roundtrip.registration_error_mm`). The HU calibration and the contours are used by
this package alone (the phantoms carry densities and voxel masks; the export writes HU through
the calibration's inverse). The dose engine's density -> stopping power curve stays in
:mod:`ipao.dose.rsp`; the shipped calibration table matches it.

May import: :mod:`ipao.core`, :mod:`ipao.model`, :mod:`ipao.dose`, :mod:`ipao.optimize`,
:mod:`ipao.evaluate`, :mod:`ipao.report` (everything below it). Only :mod:`ipao.cli` and the
drivers import it. :mod:`.roundtrip` and :mod:`.bench` are themselves drivers (they run stages
and time them, with :mod:`ipao.reproduce`'s stages and :mod:`ipao.bench`'s machine record), so
they may import the other drivers too; nothing else here may.

This package imports nothing on its own: import the modules (pydicom and SimpleITK, the
``dicom`` extra, are imported only when a module needs them).
"""
