"""Rendered images against the statistical camera model, and its calibration with optax.

Modules, in the order a run uses them:

- :mod:`~asal_batch.vision.validation.grid`: the cells, grid presets and per-image pose draws;
- :mod:`~asal_batch.vision.validation.shooter`: rendering install 5, the CCD model and the pipeline, one row per image;
- :mod:`~asal_batch.vision.validation.likelihood`: the table as arrays, the model's moments, the NLL and the spread term;
- :mod:`~asal_batch.vision.validation.parameters`: the fittable parameters and which ones a table identifies;
- :mod:`~asal_batch.vision.validation.fit`: the calibration (Adam, the spread stage, its cross-validation);
- :mod:`~asal_batch.vision.validation.criteria` and :mod:`~asal_batch.vision.validation.acceptance`:
  the pipeline against the model per cell, judged;
- :mod:`~asal_batch.vision.validation.bloom`: the bloom probes behind the model's common-move terms;
- :mod:`~asal_batch.vision.validation.synthetic`: tables drawn from the model itself;
- :mod:`~asal_batch.vision.validation.report` and :mod:`~asal_batch.vision.validation.run`: the report, the study
  (``run_validation``, ``reanalyse``) and ``asal-batch validate``.
"""
