# MPLight as usail-hkust/LLMTSCS runs it, the run behind LLMLight's Table 2: conf/algo/mplight.yaml
# (the papers' definitions) with the authors' code's state and reward. State
# traffic_movement_pressure_num (utils/cityflow_env.py _get_traffic_movement_pressure_general):
# per movement the raw count on its incoming lane minus the raw count over all lanes of the road it
# enters, where mplight takes per-lane means scaled by jam capacity. Reward "pressure" -0.25
# (Intersection.get_reward): minus |stopped on the incoming lanes - stopped on the outgoing lanes|,
# where mplight takes the paper's eq. 1 over all vehicles.
defaults:
  - mplight
name: mplight_llmtscs
observation: movement_pressure_counts  # raw counts: in minus the outgoing road's total
env_reward: queue_pressure             # minus |stopped in - stopped out|
