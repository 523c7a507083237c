"""Evaluation of a relocalizer the way RIO-10 scores it, in three layers, each importing only those before it:

- :mod:`nr_reloc.evaluation.report`: :func:`~nr_reloc.evaluation.report.evaluate` runs a relocalizer over
  a sequence and computes the per-frame records and the summary (no files, no plots);
- :mod:`nr_reloc.evaluation.plots`: the trajectory and error-curve figures of a report;
- :mod:`nr_reloc.evaluation.writer`: :func:`~nr_reloc.evaluation.writer.write_report` writes a report's
  CSV, JSON, submission file, plots and Markdown summary.
"""
