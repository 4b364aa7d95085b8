# AttendLight (Oroojlooy et al. 2020, NeurIPS): attention over the lanes of each phase, then over
# the phases, on lane-segment counts; pressure reward. Learned by DQN as usail-hkust/LLMTSCS
# models/attendlight_agent.py does (the paper: REINFORCE; see recipes/dqn.py); settings:
# LLMTSCS run_attendlight.py (num_in_seg_attend, pressure -0.25) and utils/config.py.
defaults:
  - base_dqn_algo
name: attendlight
network: attendlight        # recipes.dqn.AttendLightQNet (4 heads of 8, head 20-20-1)
observation: lane_segments  # phase + incoming-lane segment counts + outgoing-lane counts
env_reward: pressure        # minus the intersection's pressure
reward_scale: 0.0125        # reward weight 0.25 / NORMAL_FACTOR 20
