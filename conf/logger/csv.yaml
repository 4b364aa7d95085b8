# Metrics to metrics.csv in the run directory.
defaults:
  - base_logger
name: csv
