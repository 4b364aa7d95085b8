# Two tiny iterations (CI smoke test): use with env.horizon=300 algo.sample_size=20.
defaults:
  - base_experiment
iterations: 2
eval_every: 2
checkpoint_every: 1
