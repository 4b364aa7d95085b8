# Ablation of C2T: no per-stream normalisation.
defaults:
  - c2t
normalize: false
