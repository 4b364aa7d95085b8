# Scenario jinan_3 (see `c2t scenarios`); other keys keep the schema's defaults (recipes/config.py).
defaults:
  - base_env
scenario: jinan_3
horizon: 3600.0  # episode length (s)
