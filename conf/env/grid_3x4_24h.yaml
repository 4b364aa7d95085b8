# Scenario grid_3x4_24h (see `c2t scenarios`); other keys keep the schema's defaults (recipes/config.py).
defaults:
  - base_env
scenario: grid_3x4_24h
horizon: 86400.0  # episode length (s)
