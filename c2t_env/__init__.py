"""C2T traffic environment: CityFlow-format scenarios, a numba microscopic simulator, metrics
and classic controllers.

Importing the package sets ``OMP_WAIT_POLICY=PASSIVE`` unless it is set: the batched kernel's
``prange`` and torch share the OpenMP runtime, whose idle threads otherwise spin after every
kernel call and slow torch between env steps by 10-40x on a loaded 2-core machine (a CoLight
forward pass: 0.25 s vs 0.006 s). It must be set before the runtime loads, i.e. before torch or
numba's parallel layer; ``recipes`` imports this package first for that reason.
"""

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

from c2t_env.errors import C2TError, ConfigError, DatasetNotFoundError, ScenarioError

__version__ = "0.1.0"


def parallel_env(scenario="grid_3x4", **options):
    """The traffic ``ParallelEnv``: :class:`c2t_env.parallel.TrafficParallelEnv` (traffic_v1)."""
    from c2t_env.parallel import parallel_env as _parallel_env

    return _parallel_env(scenario, **options)


def env(scenario="grid_3x4", **options):
    """The traffic env in PettingZoo's AEC form (``parallel_to_aec``)."""
    from c2t_env.parallel import env as _env

    return _env(scenario, **options)


__all__ = [
    "C2TError",
    "ConfigError",
    "DatasetNotFoundError",
    "ScenarioError",
    "__version__",
    "env",
    "parallel_env",
]
