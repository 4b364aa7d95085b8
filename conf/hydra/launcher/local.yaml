# Parallel runs on this machine (hydra-joblib-launcher, a process per run): the default
# launcher of `python -m recipes.mappo -m ...`. Each run uses experiment.threads torch threads;
# set n_jobs to the cores / experiment.threads, e.g. hydra.launcher.n_jobs=8.
defaults:
  - joblib
n_jobs: -1  # runs at once (-1: one per CPU core, as joblib counts them)
