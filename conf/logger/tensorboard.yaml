# Metrics to TensorBoard event files in the run directory (needs the tensorboard package).
defaults:
  - base_logger
name: tensorboard
