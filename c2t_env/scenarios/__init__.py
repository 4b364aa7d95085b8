"""Scenarios: CityFlow roadnet and flow JSON as typed arrays, the named real datasets, synthetic
grids with Poisson demand, and ``get_scenario``, the one resolver from a name or files to a
``Scenario``.

* ``network``: the typed-array contract (``Network``, ``Flows``, ``Scenario``).
* ``loader``: read and validate CityFlow JSON (``load_scenario``, ``parse_roadnet``, ...).
* ``datasets``: the real-city datasets under ``C2T_DATA_DIR`` (``load_dataset``).
* ``synthetic``: generators that write CityFlow JSON (``grid_roadnet``, ``poisson_demand``).
* ``transforms``: stress variants of any scenario's demand (``surge``, ``day_profile``).
* ``registry``: the built-in named scenarios, the datasets' variants, and ``get_scenario``.
"""

from c2t_env.scenarios.datasets import (
    DATA_DIR_ENV,
    DATASETS,
    UNAVAILABLE_DATASETS,
    Dataset,
    data_dir,
    dataset_files,
    load_dataset,
)
from c2t_env.scenarios.loader import (
    load_flows,
    load_roadnet,
    load_scenario,
    parse_flows,
    parse_roadnet,
)
from c2t_env.scenarios.network import (
    GO_STRAIGHT,
    ROADLINK_TYPE_NAMES,
    TURN_LEFT,
    TURN_RIGHT,
    V_HEADWAY,
    V_LENGTH,
    V_MAX_NEG_ACC,
    V_MAX_POS_ACC,
    V_MAX_SPEED,
    V_MIN_GAP,
    V_USUAL_NEG_ACC,
    V_USUAL_POS_ACC,
    V_WIDTH,
    VEHICLE_FIELDS,
    Flows,
    Network,
    Scenario,
)
from c2t_env.scenarios.registry import (
    BUILTIN_SCENARIOS,
    DATASET_VARIANTS,
    builtin_demand,
    builtin_roadnet,
    get_scenario,
    list_scenarios,
    write_scenario,
)
from c2t_env.scenarios.synthetic import (
    DEFAULT_TURN_PROBS,
    DEFAULT_VEHICLE,
    PROFILES,
    Profile,
    constant_profile,
    diurnal_profile,
    entry_roads,
    grid_roadnet,
    make_profile,
    poisson_demand,
    surge_profile,
    write_cityflow,
)
from c2t_env.scenarios.transforms import day_profile, demand_period, surge

__all__ = [
    "BUILTIN_SCENARIOS",
    "DATASETS",
    "DATASET_VARIANTS",
    "DATA_DIR_ENV",
    "DEFAULT_TURN_PROBS",
    "DEFAULT_VEHICLE",
    "GO_STRAIGHT",
    "PROFILES",
    "ROADLINK_TYPE_NAMES",
    "TURN_LEFT",
    "TURN_RIGHT",
    "UNAVAILABLE_DATASETS",
    "VEHICLE_FIELDS",
    "V_HEADWAY",
    "V_LENGTH",
    "V_MAX_NEG_ACC",
    "V_MAX_POS_ACC",
    "V_MAX_SPEED",
    "V_MIN_GAP",
    "V_USUAL_NEG_ACC",
    "V_USUAL_POS_ACC",
    "V_WIDTH",
    "Dataset",
    "Flows",
    "Network",
    "Profile",
    "Scenario",
    "builtin_demand",
    "builtin_roadnet",
    "constant_profile",
    "data_dir",
    "dataset_files",
    "day_profile",
    "demand_period",
    "diurnal_profile",
    "entry_roads",
    "get_scenario",
    "grid_roadnet",
    "list_scenarios",
    "load_dataset",
    "load_flows",
    "load_roadnet",
    "load_scenario",
    "make_profile",
    "parse_flows",
    "parse_roadnet",
    "poisson_demand",
    "surge",
    "surge_profile",
    "write_cityflow",
    "write_scenario",
]
