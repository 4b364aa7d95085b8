# Scenario newyork_16x3 (see `c2t scenarios`); other keys keep the schema's defaults (recipes/config.py).
defaults:
  - base_env
scenario: newyork_16x3
horizon: 3600.0  # episode length (s)
