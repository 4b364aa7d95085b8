# Advanced-CoLight (Zhang et al. 2022, ICML, "Expression might be enough"): CoLight over the
# advanced traffic state (efficient pressure + running vehicles within 167 m of the stop line),
# queue reward. Settings: usail-hkust/LLMTSCS run_advanced_colight.py (cur_phase +
# traffic_movement_pressure_queue_efficient + lane_enter_running_part, queue_length -0.25,
# CNN_layers [[32, 32]]), models/colight_agent.py, utils/config.py (OBS_LENGTH 167).
defaults:
  - base_dqn_algo
name: advanced_colight
network: colight             # recipes.dqn.CoLightQNet
observation: advanced_state  # phase one-hot + per movement: efficient pressure, running near
env_reward: queue            # minus the waiting vehicles on the incoming lanes
reward_scale: 0.0125         # reward weight 0.25 / NORMAL_FACTOR 20
hidden_size: 32              # MLP_layers [32, 32] and CNN_layers [[32, 32]]
heads: 5                     # CNN_heads
top_k: 5                     # TOP_K_ADJACENCY
