"""Model: the patient and the machine's timing, without dose.

Owns the voxel geometry (:mod:`.geometry`), the 4D thorax phantoms (:mod:`.phantom`, built from
:mod:`.anatomy`, :mod:`.deformation` and :mod:`.calibration`) and their picture
(:mod:`.phantom_figure`), the breathing model, its scenarios and phase binning (:mod:`.motion`,
docs/method.md §3), what the IPAO controller observes and predicts (:mod:`.prediction`, §8), and
the delivery order and delivery-time model (:mod:`.delivery`, §5).

May import: :mod:`ipao.core`.
"""
