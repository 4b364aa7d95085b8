# MPLight (Chen et al. 2020, AAAI, "Toward A Thousand Lights"): FRAP over movement pressure,
# pressure reward, one network for all intersections. Settings: usail-hkust/LLMTSCS run_mplight.py
# (state cur_phase + traffic_movement_pressure_num, reward pressure -0.25), models/mplight_agent.py
# and utils/config.py DIC_BASE_AGENT_CONF; the keys not set here keep those (recipes/config.py).
defaults:
  - base_dqn_algo
name: mplight
network: frap                   # FRAP's phase competition (recipes.dqn.FRAPQNet)
observation: movement_pressure  # phase one-hot + per-movement pressure
env_reward: pressure            # minus the intersection's pressure
reward_scale: 0.0125            # reward weight 0.25 / NORMAL_FACTOR 20
hidden_size: 20                 # FRAP's D_DENSE
