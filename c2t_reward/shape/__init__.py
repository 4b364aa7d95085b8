"""Stage 3, shape: r_phi mixed into the TLC rewards with a safety mask, an unsafe penalty, a
schedule and per-stream normalisation (:mod:`~c2t_reward.shape.wrapper`,
:mod:`~c2t_reward.shape.normalize`, :mod:`~c2t_reward.shape.schedules`), on any traffic-light
ParallelEnv (:mod:`~c2t_reward.shape.adapters` for sumo-rl); several scorers fused into one
r_phi (:mod:`~c2t_reward.shape.fusion`) and the mask's activation rate over an episode
(:mod:`~c2t_reward.shape.mask_rate`)."""
