# IPPO: shared policy, decentralised critic (each agent's own observation).
defaults:
  - base_algo
name: ippo
centralised_critic: false
