# A short run: 20 iterations, evaluation every 5.
defaults:
  - base_experiment
iterations: 20
eval_every: 5
