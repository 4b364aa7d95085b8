# C2T with fused scorers (paper section sec:gen, "Fusion (50/50)"): r_phi = 0.5 r_phi^s + 0.5
# r_phi^t, fused before the intrinsic stream's z-score (c2t_reward.shape.fusion).
# Set the scorers: reward.scorers=[source.pt,target.pt] (reward.scorer stays null).
defaults:
  - c2t
scorers: []               # required: scorer files, e.g. [jinan.pt, hangzhou_1pct.pt]
scorer_weights: [0.5, 0.5]  # one weight per scorer (w_s, w_t)
