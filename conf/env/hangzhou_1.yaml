# Scenario hangzhou_1 (see `c2t scenarios`); other keys keep the schema's defaults (recipes/config.py).
defaults:
  - base_env
scenario: hangzhou_1
horizon: 3600.0  # episode length (s)
