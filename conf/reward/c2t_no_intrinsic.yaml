# Ablation of C2T: no intrinsic reward (r_phi removed).
defaults:
  - c2t
use_intrinsic: false
