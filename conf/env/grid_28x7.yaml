# Scenario grid_28x7 (see `c2t scenarios`); other keys keep the schema's defaults (recipes/config.py).
defaults:
  - base_env
scenario: grid_28x7
horizon: 3600.0  # episode length (s)
