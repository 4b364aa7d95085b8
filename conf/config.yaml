# C2T recipe config: pick one option per group on the command line, e.g.
#   python -m recipes.mappo env=jinan_1 reward=c2t reward.scorer=scorer.pt algo=ippo
defaults:
  - base_config          # the structured schema (recipes/config.py): every key is type-checked
  - env: grid_3x4        # scenario + env options (conf/env/*.yaml)
  - reward: ext          # ext | c2t | c2t_no_intrinsic | c2t_no_mask | c2t_no_norm | c2t_const_lambda
  - algo: mappo          # mappo | ippo; python -m recipes.dqn: mplight | presslight | colight |
                         #   efficient_colight | advanced_colight | attendlight
  - experiment: default  # default | smoke | paper
  - logger: csv          # csv | tensorboard
  - override hydra/launcher: local  # -m runs: local (joblib, parallel) | slurm | ray | basic
  - _self_

hydra:
  run:
    dir: outputs/${now:%Y-%m-%d}/${now:%H-%M-%S}_${env.scenario}_${reward.name}_${algo.name}_s${experiment.seed}
  sweep:
    dir: multirun/${now:%Y-%m-%d}/${now:%H-%M-%S}
    subdir: ${env.scenario}_${reward.name}_${algo.name}_s${experiment.seed}
