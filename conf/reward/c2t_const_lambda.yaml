# Ablation of C2T: constant lambda instead of the warm-up schedule.
defaults:
  - c2t
schedule: constant
