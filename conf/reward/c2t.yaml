# C2T: external + lambda(t) * mask * r_phi - kappa * (1 - mask), each stream z-scored and clipped.
defaults:
  - base_reward
name: c2t
scorer: null        # required: path of a scorer trained with `c2t fit-scorer`
ttc_min: 1.5        # mask: TTC P10 >= ttc_min (s)
a_max: 3.0          # mask: |a_near| <= a_max (m/s^2)
kappa_unsafe: 1.0   # unsafe penalty
schedule: warmup    # lambda rises linearly to lambda_max over warmup_frac of the budget
lambda_max: 1.0
warmup_frac: 0.2
normalize: true
clip: 5.0
