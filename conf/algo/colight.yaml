# CoLight (Wei et al. 2019, CIKM): graph attention over the top-k nearest intersections (itself
# included), state phase + vehicles per incoming lane, queue reward. Settings: usail-hkust/LLMTSCS
# run_colight.py (cur_phase + lane_num_vehicle, queue_length -0.25, CNN_layers [[32, 32]]),
# models/colight_agent.py (5 heads) and utils/config.py (TOP_K_ADJACENCY 5, DIC_BASE_AGENT_CONF).
defaults:
  - base_dqn_algo
name: colight
network: colight         # recipes.dqn.CoLightQNet
observation: lane_counts  # phase one-hot + vehicles per incoming lane
env_reward: queue         # minus the waiting vehicles on the incoming lanes
reward_scale: 0.0125      # reward weight 0.25 / NORMAL_FACTOR 20
hidden_size: 32           # MLP_layers [32, 32] and CNN_layers [[32, 32]]
heads: 5                  # CNN_heads
top_k: 5                  # TOP_K_ADJACENCY
