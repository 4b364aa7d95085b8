"""Built-in named scenarios, and the one resolver from a scenario spec to a ``Scenario``.

The built-ins are synthetic grids in the real datasets' layout (``synthetic.grid_roadnet``) with
Poisson demand (``synthetic.poisson_demand``), calibrated to the real datasets:

============  =========================  ==========================  ============================
name          geometry                   demand (vehicles per hour)  turns (left, straight, right)
============  =========================  ==========================  ============================
grid_3x4      Jinan: 3 rows × 4 cols,    6295, as Jinan 1            Jinan 1's (0.14, 0.58, 0.28)
              blocks 400 m E-W × 800 N-S
grid_4x4      Hangzhou: 4 × 4, blocks    2983, as Hangzhou 1         Hangzhou 1's (0.10, 0.61,
              800 m E-W × 600 m N-S                                  0.29)
grid_28x7     New York: 28 rows × 7      11531: New York 16x3's      New York 16x3's (0.15,
              cols, blocks 350 m E-W ×   2824 per 48 signals, for    0.69, 0.16)
              100 m N-S, width 11 m      196 signals
============  =========================  ==========================  ============================

The demand is spread evenly over the entry roads (``2 · (rows + cols)`` of them). Each base name
has two variants: ``<name>_surge`` (1 h, ×4 for 5 minutes from 1200 s) and ``<name>_24h`` (24 h
of the diurnal profile, whose peak rate is the base scenario's rate). Demand is drawn with seed 0,
so a name always means the same vehicles; ``get_scenario(name, seed=k)`` draws another sample.

Each real dataset has the same two variants, made from its recorded vehicles by the transforms of
:mod:`c2t_env.scenarios.transforms`: ``<dataset>_surge`` (``transforms.surge``: each vehicle
departing in 1200-1500 s gets 3 copies spread over that window) and ``<dataset>_24h``
(``transforms.day_profile``: the recorded hour tiled 24 times, each tile thinned by the diurnal
profile, the hour taken as the 08:00 peak). They use seed 0; ``get_scenario(name, seed=k)`` uses
seed ``k`` for the copies' departures and the thinning.
"""

from __future__ import annotations

import copy
import functools
import os
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from c2t_env.errors import ConfigError, DatasetNotFoundError
from c2t_env.scenarios import datasets, synthetic, transforms
from c2t_env.scenarios.jsonnum import as_cityflow_reads
from c2t_env.scenarios.loader import load_scenario, parse_flows, parse_roadnet
from c2t_env.scenarios.network import Network, Scenario

__all__ = [
    "BUILTIN_SCENARIOS",
    "DATASET_VARIANTS",
    "builtin_demand",
    "builtin_roadnet",
    "get_scenario",
    "list_scenarios",
    "write_scenario",
]


@dataclass(frozen=True)
class _Grid:
    """A built-in grid and its calibration."""

    rows: int
    cols: int
    block_ew: float
    block_ns: float
    intersection_width: float
    vehicles_per_hour: float  # over the whole network, at profile multiplier 1
    turn_probs: tuple[float, float, float]
    like: str  # the real dataset it imitates

    @property
    def entry_roads(self) -> int:
        return 2 * (self.rows + self.cols)

    @property
    def rate(self) -> float:
        """Vehicles per hour per entry road."""
        return self.vehicles_per_hour / self.entry_roads

    def grid_kwargs(self) -> dict[str, Any]:
        return {
            "rows": self.rows,
            "cols": self.cols,
            "block_ew": self.block_ew,
            "block_ns": self.block_ns,
            "lanes": 3,
            "lane_width": 4.0,
            "max_speed": 11.111,
            "intersection_width": self.intersection_width,
        }


# Turn probabilities: the shares of left/straight/right between consecutive route roads in the
# real flow files, rounded to 2 digits (Jinan 1: 14.4/57.5/28.2 %, Hangzhou 1: 10.0/60.8/29.2 %,
# New York 16x3: 15.3/68.9/15.8 %).
_GRIDS: dict[str, _Grid] = {
    "grid_3x4": _Grid(3, 4, 400.0, 800.0, 15.0, 6295.0, (0.14, 0.58, 0.28), "Jinan 1"),
    "grid_4x4": _Grid(4, 4, 800.0, 600.0, 15.0, 2983.0, (0.10, 0.61, 0.29), "Hangzhou 1"),
    "grid_28x7": _Grid(
        28, 7, 350.0, 100.0, 11.0, 2824.0 / 48.0 * 196.0, (0.15, 0.69, 0.16), "New York 16x3"
    ),
}

_SURGE = dict(transforms.SURGE_DEFAULTS)  # one surge for the grids and the datasets

# Variant suffix -> (duration in s, profile name, profile kwargs, description).
_VARIANTS: dict[str, tuple[float, str, dict[str, float], str]] = {
    "": (3600.0, "constant", {}, "1 h at that constant rate"),
    "_surge": (3600.0, "surge", _SURGE, "1 h at that rate, ×4 during 1200-1500 s"),
    "_24h": (86400.0, "diurnal", {}, "24 h diurnal, that rate at the 08:00 peak (2nd peak 17:30)"),
}

#: Names of the built-in scenarios.
BUILTIN_SCENARIOS: tuple[str, ...] = tuple(base + suffix for base in _GRIDS for suffix in _VARIANTS)

_SEED = 0  # the built-ins' demand seed

# Variant suffix of a real dataset -> (its transform, one line on what it does).
_DATASET_VARIANTS: dict[str, tuple[Any, str]] = {
    "_surge": (
        lambda scenario, seed, name: transforms.surge(scenario, seed=seed, name=name),
        transforms.describe_surge(**{k: _SURGE[k] for k in ("start", "length", "factor")})
        + " (each vehicle departing then gets 3 copies spread over the window)",
    ),
    "_24h": (
        lambda scenario, seed, name: transforms.day_profile(scenario, seed=seed, name=name),
        transforms.describe_day(transforms.DAY_DEFAULTS["hours"], "diurnal"),
    ),
}

#: Names of the real datasets' stress variants: ``<dataset>_surge`` and ``<dataset>_24h``.
DATASET_VARIANTS: tuple[str, ...] = tuple(
    name + suffix for name in datasets.DATASETS for suffix in _DATASET_VARIANTS
)

# Built-ins that stand in for datasets whose files are unavailable.
_STAND_INS = {"newyork_28x7": "grid_28x7"}


def _parts(name: str) -> tuple[str, str]:
    """(base grid name, variant suffix) of a built-in name."""
    for suffix in ("_surge", "_24h"):
        if name.endswith(suffix) and name[: -len(suffix)] in _GRIDS:
            return name[: -len(suffix)], suffix
    return name, ""


def _dataset_names() -> tuple[str, ...]:
    """Dataset names, the unavailable ones (newyork_28x7) included: they resolve to an error that
    says why and what to use instead."""
    return (*datasets.DATASETS, *datasets.UNAVAILABLE_DATASETS)


def _variant_parts(name: str) -> tuple[str, str]:
    """(dataset name, variant suffix) of a name in ``DATASET_VARIANTS``."""
    for suffix in _DATASET_VARIANTS:
        if name.endswith(suffix) and name[: -len(suffix)] in datasets.DATASETS:
            return name[: -len(suffix)], suffix
    raise ConfigError(f"scenario: {name!r} is not a dataset variant")  # pragma: no cover


def _build_variant(name: str, seed: int) -> Scenario:
    dataset, suffix = _variant_parts(name)
    transform, _ = _DATASET_VARIANTS[suffix]
    return transform(datasets.load_dataset(dataset), seed, name)


def _describe_variant(name: str) -> str:
    dataset, suffix = _variant_parts(name)
    return f"{dataset}, {_DATASET_VARIANTS[suffix][1]}"


def _unknown(spec: object) -> ConfigError:
    names = ", ".join((*BUILTIN_SCENARIOS, *_dataset_names(), *DATASET_VARIANTS))
    return ConfigError(f"scenario: unknown name {spec!r}; expected one of: {names}")


def _check_builtin(name: str) -> None:
    if name not in BUILTIN_SCENARIOS:
        raise ConfigError(
            f"scenario: {name!r} is not a built-in scenario; expected one of: "
            + ", ".join(BUILTIN_SCENARIOS)
        )


def _check_seed(seed: object) -> int:
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
        raise ConfigError(f"scenario seed: expected an integer ≥ 0, got {seed!r}")
    return int(seed)


@functools.cache
def _roadnet(base: str) -> dict[str, Any]:
    # Shared by all callers: builtin_roadnet hands out copies. Its numbers are those CityFlow
    # reads from the written file, so a built-in and its files are the same scenario to the bit.
    return as_cityflow_reads(synthetic.grid_roadnet(**_GRIDS[base].grid_kwargs()))


@functools.cache
def _network(base: str) -> Network:
    network = parse_roadnet(_roadnet(base), file=f"<built-in {base}>")
    return replace(network, source=f"synthetic grid_roadnet({_GRIDS[base].grid_kwargs()})")


def _demand_kwargs(name: str, seed: int) -> dict[str, Any]:
    base, suffix = _parts(name)
    grid = _GRIDS[base]
    duration, profile, profile_kwargs, _ = _VARIANTS[suffix]
    return {
        "duration": duration,
        "rate": grid.rate,
        "profile": profile,
        "profile_kwargs": dict(profile_kwargs),
        "turn_probs": grid.turn_probs,
        "seed": seed,
    }


def builtin_roadnet(name: str) -> dict[str, Any]:
    """The CityFlow roadnet dict of a built-in scenario (a fresh copy, safe to change).

    Args:
        name: A built-in name (see ``BUILTIN_SCENARIOS``).

    Returns:
        The roadnet dict.

    Raises:
        ConfigError: If ``name`` is not a built-in.
    """
    _check_builtin(name)
    return copy.deepcopy(_roadnet(_parts(name)[0]))


def builtin_demand(name: str, *, seed: int | None = None) -> list[dict[str, Any]]:
    """The CityFlow flow list of a built-in scenario.

    Args:
        name: A built-in name (see ``BUILTIN_SCENARIOS``).
        seed: Demand seed; the built-in's own (0) by default.

    Returns:
        The flow list.

    Raises:
        ConfigError: If ``name`` is not a built-in or ``seed`` is not an integer ≥ 0.
    """
    _check_builtin(name)
    seed = _SEED if seed is None else _check_seed(seed)
    return as_cityflow_reads(
        synthetic.poisson_demand(_roadnet(_parts(name)[0]), **_demand_kwargs(name, seed))
    )


@functools.lru_cache(maxsize=32)
def _build(name: str, seed: int) -> Scenario:
    base, _ = _parts(name)
    grid = _GRIDS[base]
    network = _network(base)
    demand = _demand_kwargs(name, seed)
    flow_list = as_cityflow_reads(synthetic.poisson_demand(_roadnet(base), **demand))
    flows = parse_flows(flow_list, network, file=f"<built-in {name}, seed {seed}>")
    flows = replace(flows, source=f"synthetic poisson_demand({demand})")
    meta = {
        "kind": "synthetic",
        "description": _describe_builtin(name),
        "like": grid.like,
        "calibration": (
            f"{grid.vehicles_per_hour:.1f} vehicles/h spread evenly over {grid.entry_roads} entry "
            f"roads ({grid.rate:.2f} each) and turn_probs {grid.turn_probs} (left, straight, "
            f"right), both measured on {grid.like}"
        ),
        "grid": grid.grid_kwargs(),
        "demand": {
            **demand,
            "rate_unit": "vehicles per hour per entry road",
            "entry_roads": grid.entry_roads,
            "vehicles_per_hour": grid.vehicles_per_hour,
        },
        "vehicles": flows.n_flows,
    }
    return Scenario(name=name, network=network, flows=flows, meta=meta)


def _describe_builtin(name: str) -> str:
    base, suffix = _parts(name)
    grid = _GRIDS[base]
    _, _, _, what = _VARIANTS[suffix]
    return (
        f"synthetic {grid.rows}×{grid.cols} grid like {grid.like} "
        f"({grid.block_ew:g} m E-W × {grid.block_ns:g} m N-S blocks), "
        f"Poisson demand of {grid.vehicles_per_hour:.0f} veh/h; {what}"
    )


def _is_path_pair(spec: object) -> bool:
    return (
        isinstance(spec, tuple | list)
        and len(spec) == 2
        and all(isinstance(p, str | os.PathLike) for p in spec)
    )


def get_scenario(
    spec: str | tuple[str | os.PathLike, str | os.PathLike] | Scenario, *, seed: int | None = None
) -> Scenario:
    """Resolve a scenario spec: the one way to turn a name, files or a scenario into a ``Scenario``.

    Args:
        spec: A built-in name (``BUILTIN_SCENARIOS``), a dataset name (``datasets.DATASETS``,
            read from ``C2T_DATA_DIR``), a dataset's stress variant (``DATASET_VARIANTS``:
            ``<dataset>_surge``, ``<dataset>_24h``), a ``(roadnet_path, flow_path)`` pair, or a
            ``Scenario`` (returned as it is).
        seed: Draws a built-in's demand with this seed instead of its own (0); for a dataset
            variant, the seed of its transform (0 by default). Not for recorded datasets.

    Returns:
        The scenario. Built-ins are cached: the same name and seed give the same object.
        Datasets and their variants are read anew on each call (their files may change).

    Raises:
        ConfigError: For an unknown name (the message lists the valid ones), a spec of another
            type, or a seed given for a recorded dataset, files or a ``Scenario``.
        DatasetNotFoundError: For a dataset whose files are not under ``C2T_DATA_DIR``.
        ScenarioError: For files that are missing or invalid.
    """
    if isinstance(spec, Scenario) or not isinstance(spec, str):
        if seed is not None:
            raise ConfigError("scenario seed: only built-in scenarios can be redrawn with a seed")
        if isinstance(spec, Scenario):
            return spec
        if _is_path_pair(spec):
            return load_scenario(Path(spec[0]), Path(spec[1]))
        raise ConfigError(
            "scenario: expected a name, a (roadnet_path, flow_path) pair or a Scenario, "
            f"got {type(spec).__name__}"
        )
    if spec in BUILTIN_SCENARIOS:
        return _build(spec, _SEED if seed is None else _check_seed(seed))
    if spec in DATASET_VARIANTS:
        return _build_variant(spec, _SEED if seed is None else _check_seed(seed))
    if spec in _dataset_names():
        if seed is not None:
            raise ConfigError(
                f"scenario seed: {spec!r} is a recorded dataset; only built-ins take a seed"
            )
        return datasets.load_dataset(spec)
    raise _unknown(spec)


def _dataset_available(name: str) -> bool:
    try:
        datasets.dataset_files(name)
    except DatasetNotFoundError:
        return False
    return True


def list_scenarios() -> dict[str, str]:
    """All scenario names with a one-line description.

    Returns:
        Built-in names first, then dataset names, each followed by its variants; each dataset's
        line (and its variants') says whether its files are available under ``C2T_DATA_DIR``.
    """
    names = {name: _describe_builtin(name) for name in BUILTIN_SCENARIOS}
    for name, dataset in datasets.DATASETS.items():
        status = "available" if _dataset_available(name) else "not found under C2T_DATA_DIR"
        names[name] = f"real dataset: {dataset.description} ({status})"
        for suffix in _DATASET_VARIANTS:
            names[name + suffix] = (
                f"real dataset variant: {_describe_variant(name + suffix)} ({status})"
            )
    for name in datasets.UNAVAILABLE_DATASETS:
        line = "real dataset whose files could not be obtained (not available)"
        if name in _STAND_INS:
            line += f"; {_STAND_INS[name]} is its synthetic stand-in"
        names[name] = line
    return names


def write_scenario(
    name: str, out_dir: str | os.PathLike, *, seed: int | None = None
) -> tuple[Path, Path]:
    """Write a built-in scenario's roadnet and flow JSON.

    The files are ``out_dir/roadnet_<name>.json`` and ``out_dir/<name>.json``, so that
    ``load_scenario`` of the pair names the scenario ``<name>`` again.

    Args:
        name: A built-in name.
        out_dir: Folder to write into (created if missing).
        seed: Demand seed; the built-in's own (0) by default.

    Returns:
        The roadnet and flow paths.

    Raises:
        ConfigError: If ``name`` is not a built-in.
    """
    flows = builtin_demand(name, seed=seed)  # checks the name and seed
    return synthetic.write_cityflow(
        _roadnet(_parts(name)[0]),
        flows,
        out_dir,
        roadnet_name=f"roadnet_{name}.json",
        flow_name=f"{name}.json",
    )
