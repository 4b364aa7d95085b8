# PressLight (Wei et al. 2019, KDD): a DQN MLP over the vehicles in 3 segments of every incoming
# lane, the vehicles on the outgoing lanes and the phase; pressure reward (paper sec. 4.2). The
# agent settings are usail-hkust/LLMTSCS utils/config.py DIC_BASE_AGENT_CONF (run_presslight.py:
# reward pressure -0.25); the keys not set here keep those (recipes/config.py).
defaults:
  - base_dqn_algo
name: presslight
network: mlp                # ReLU MLP Q-network (recipes.dqn.MLPQNet)
observation: lane_segments  # phase + incoming-lane segment counts + outgoing-lane counts
env_reward: pressure        # minus the intersection's pressure
reward_scale: 0.0125        # reward weight 0.25 / NORMAL_FACTOR 20
hidden_size: 20             # D_DENSE
depth: 2                    # hidden layers
