"""ipao: interplay-adaptive optimization of proton PBS for moving lung tumours.

The pipeline, in the order data flows (each subpackage may import only those before it)::

    core      configuration, errors, the HDF5 contract, provenance, atomic writes
    model     phantoms, breathing motion and predictors, delivery order and timing
    dose      pencil-beam engine, plan geometry, spot data (ipao generate), phase-mixed products
    optimize  objectives, problems, solvers; 4DRO, IPO, IPRO; the IPAO controller (ipao optimize)
    evaluate  scenario replay, metrics, the evaluate stage and its executors (ipao evaluate)
    report    tables and figures (ipao report)
    dicom     the edge: DICOM 4DCT in (ipao import) and a phantom out (ipao export-dicom)

Drivers on top: :mod:`ipao.bench`, :mod:`ipao.reproduce`, :mod:`ipao.beyond` (and the DICOM
round trip and bench, :mod:`ipao.dicom.roundtrip`, :mod:`ipao.dicom.bench`) and the command
line, :mod:`ipao.cli`.
The method is docs/method.md; the architecture docs/architecture.md.
"""
