# MAPPO: shared policy, centralised critic over all agents' observations (= the env state).
defaults:
  - base_algo
name: mappo
centralised_critic: true
