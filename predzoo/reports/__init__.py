"""Reports: prediction plots, metric bar charts (tables are in :mod:`predzoo.evaluation.metrics`)."""
