# Ablation of C2T: no safety mask.
defaults:
  - c2t
use_mask: false
