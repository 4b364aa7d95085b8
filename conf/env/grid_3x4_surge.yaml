# Scenario grid_3x4_surge (see `c2t scenarios`); other keys keep the schema's defaults (recipes/config.py).
defaults:
  - base_env
scenario: grid_3x4_surge
horizon: 3600.0  # episode length (s)
