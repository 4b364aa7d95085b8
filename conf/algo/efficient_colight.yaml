# Efficient-CoLight (Wu et al. 2021, "Efficient Pressure"): CoLight over the phase and the
# movements' efficient pressure, queue reward. Settings: usail-hkust/LLMTSCS
# run_efficient_colight.py (cur_phase + traffic_movement_pressure_queue_efficient, queue_length
# -0.25, CNN_layers [[32, 32]]), models/colight_agent.py, utils/config.py.
defaults:
  - base_dqn_algo
name: efficient_colight
network: colight                 # recipes.dqn.CoLightQNet
observation: efficient_pressure  # phase one-hot + per-movement efficient pressure
env_reward: queue                # minus the waiting vehicles on the incoming lanes
reward_scale: 0.0125             # reward weight 0.25 / NORMAL_FACTOR 20
hidden_size: 32                  # MLP_layers [32, 32] and CNN_layers [[32, 32]]
heads: 5                         # CNN_heads
top_k: 5                         # TOP_K_ADJACENCY
