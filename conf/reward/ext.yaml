# External reward only: the env's reward (env.reward) goes to PPO unchanged.
defaults:
  - base_reward
name: ext
