# Scenario grid_3x4 (see `c2t scenarios`); other keys keep the schema's defaults (recipes/config.py).
defaults:
  - base_env
scenario: grid_3x4
horizon: 3600.0  # episode length (s)
