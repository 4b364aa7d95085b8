"""C2T traffic environment: CityFlow-format scenarios, a numba microscopic simulator, metrics
and classic controllers."""

from c2t_env.errors import C2TError, DatasetNotFoundError, ScenarioError

__version__ = "0.1.0"

__all__ = ["C2TError", "DatasetNotFoundError", "ScenarioError", "__version__"]
