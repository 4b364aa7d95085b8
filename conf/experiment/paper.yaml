# The paper's protocol: 5 seeds (run with -m experiment.seed=0,1,2,3,4), evaluation on 3 seeds.
defaults:
  - base_experiment
iterations: 200
eval_every: 20
eval_seeds: [0, 1, 2]
checkpoint_every: 10
