"""The named real-city CityFlow datasets and where to find them.

The files are not shipped with C2T. Point the ``C2T_DATA_DIR`` environment variable at a folder laid
out as below (the layout of the project's shared data folder); each file is a byte-for-byte copy
of the public one named in ``Dataset.origin``::

    $C2T_DATA_DIR/jinan_3x4/roadnet_3_4.json, anon_3_4_jinan_real*.json
    $C2T_DATA_DIR/hangzhou_4x4/roadnet_4_4.json, anon_4_4_hangzhou_real*.json
    $C2T_DATA_DIR/newyork_16x3/roadnet_16_3.json, anon_16_3_newyork_real.json
"""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass
from pathlib import Path

from c2t_env.errors import ConfigError, DatasetNotFoundError
from c2t_env.scenarios.loader import load_scenario
from c2t_env.scenarios.network import Scenario

__all__ = [
    "DATASETS",
    "DATA_DIR_ENV",
    "UNAVAILABLE_DATASETS",
    "Dataset",
    "data_dir",
    "dataset_files",
    "load_dataset",
]

#: The environment variable naming the folder that holds the datasets.
DATA_DIR_ENV = "C2T_DATA_DIR"

_SAME_IN_COLIGHT = " (the same files are in wingsweihua/colight)"
_JINAN_ORIGIN = "repository usail-hkust/LLMTSCS, folder data/Jinan/3_4" + _SAME_IN_COLIGHT
_HANGZHOU_ORIGIN = "repository usail-hkust/LLMTSCS, folder data/Hangzhou/4_4" + _SAME_IN_COLIGHT
_NEWYORK_ORIGIN = "repository wingsweihua/colight, folder data/NewYork/16_3"


@dataclass(frozen=True)
class Dataset:
    """A named dataset: a roadnet and a flow file under ``C2T_DATA_DIR``.

    Attributes:
        roadnet: The roadnet file, relative to ``C2T_DATA_DIR``.
        flow: The flow file, relative to ``C2T_DATA_DIR``.
        description: One line: the city, its signals and its demand.
        origin: Where public copies of the files live (repository and folder).
    """

    roadnet: str
    flow: str
    description: str
    origin: str

    @property
    def files(self) -> tuple[str, str]:
        """``(roadnet, flow)``, relative to ``C2T_DATA_DIR``."""
        return (self.roadnet, self.flow)


#: The datasets that ``load_dataset`` can read, by name.
DATASETS: dict[str, Dataset] = {
    "jinan_1": Dataset(
        "jinan_3x4/roadnet_3_4.json",
        "jinan_3x4/anon_3_4_jinan_real.json",
        "Jinan 3x4: 12 real signals (+14 virtual), 6295 vehicles in 1 h (the usual Jinan 1)",
        _JINAN_ORIGIN,
    ),
    "jinan_2": Dataset(
        "jinan_3x4/roadnet_3_4.json",
        "jinan_3x4/anon_3_4_jinan_real_2000.json",
        "Jinan 3x4: 12 real signals (+14 virtual), 4365 vehicles in 1 h (Jinan 2)",
        _JINAN_ORIGIN,
    ),
    "jinan_3": Dataset(
        "jinan_3x4/roadnet_3_4.json",
        "jinan_3x4/anon_3_4_jinan_real_2500.json",
        "Jinan 3x4: 12 real signals (+14 virtual), 5494 vehicles in 1 h (Jinan 3)",
        _JINAN_ORIGIN,
    ),
    "hangzhou_1": Dataset(
        "hangzhou_4x4/roadnet_4_4.json",
        "hangzhou_4x4/anon_4_4_hangzhou_real.json",
        "Hangzhou 4x4: 16 real signals (+16 virtual), 2983 vehicles in 1 h (the usual Hangzhou 1)",
        _HANGZHOU_ORIGIN,
    ),
    "hangzhou_2": Dataset(
        "hangzhou_4x4/roadnet_4_4.json",
        "hangzhou_4x4/anon_4_4_hangzhou_real_5816.json",
        "Hangzhou 4x4: 16 real signals (+16 virtual), 6984 vehicles in 1 h (Hangzhou 2)",
        _HANGZHOU_ORIGIN,
    ),
    "newyork_16x3": Dataset(
        "newyork_16x3/roadnet_16_3.json",
        "newyork_16x3/anon_16_3_newyork_real.json",
        "New York 16x3: 48 real signals (+38 virtual), 2824 vehicles in 1 h",
        _NEWYORK_ORIGIN,
    ),
}

#: Datasets that are known but whose files could not be obtained, with the files they would need.
UNAVAILABLE_DATASETS: dict[str, tuple[str, ...]] = {
    "newyork_28x7": (
        "roadnet_28_7.json",
        "anon_28_7_newyork_real_double.json",
        "anon_28_7_newyork_real_triple.json",
    ),
}


def data_dir() -> Path | None:
    """The folder named by ``C2T_DATA_DIR``, or ``None`` if the variable is unset or empty.

    Returns:
        The folder as given (it is not checked to exist).
    """
    value = os.environ.get(DATA_DIR_ENV, "")
    return Path(value) if value else None


def _dataset(name: str) -> Dataset:
    dataset = DATASETS.get(name)
    if dataset is not None:
        return dataset
    if name in UNAVAILABLE_DATASETS:
        files = ", ".join(UNAVAILABLE_DATASETS[name])
        raise DatasetNotFoundError(
            f"dataset {name!r} (New York 28x7, 196 intersections) is not available here: its files "
            f"({files}) are 4 MiB or more, and no repository snapshot available to this project "
            "holds files that large. Use the built-in synthetic stand-in 'grid_28x7' instead, or "
            "obtain the files elsewhere and read them with c2t_env.scenarios.loader.load_scenario."
        )
    valid = ", ".join(DATASETS)
    raise ConfigError(
        f"unknown dataset {name!r}: the named datasets are {valid} "
        f"(and {', '.join(UNAVAILABLE_DATASETS)}, whose files are not available)"
    )


def dataset_files(name: str) -> tuple[Path, Path]:
    """The roadnet and flow files of a named dataset.

    Args:
        name: A key of ``DATASETS``.

    Returns:
        ``(roadnet_path, flow_path)`` under ``C2T_DATA_DIR``, both existing files.

    Raises:
        ConfigError: ``name`` is not a dataset name; the message lists the valid ones.
        DatasetNotFoundError: ``C2T_DATA_DIR`` is unset or not a folder, a needed file is absent,
            or the dataset is known but its files are unavailable (``newyork_28x7``). The message
            names the file needed and where public copies live.
    """
    dataset = _dataset(name)
    root = data_dir()
    where = f"public copies are in the {dataset.origin}"
    if root is None:
        raise DatasetNotFoundError(
            f"dataset {name!r} needs the files {dataset.roadnet} and {dataset.flow} under the "
            f"folder named by the environment variable {DATA_DIR_ENV}, which is not set. Set "
            f"{DATA_DIR_ENV} to a folder holding them; {where}."
        )
    if not root.is_dir():
        raise DatasetNotFoundError(
            f"dataset {name!r} needs the file {root / dataset.roadnet}, but {DATA_DIR_ENV}={root} "
            f"is not a folder. Set {DATA_DIR_ENV} to a folder holding {dataset.roadnet} and "
            f"{dataset.flow}; {where}."
        )
    paths = (root / dataset.roadnet, root / dataset.flow)
    for path, relative in zip(paths, dataset.files, strict=True):
        if not path.is_file():
            raise DatasetNotFoundError(
                f"dataset {name!r} needs the file {path}, which does not exist. Put a copy of "
                f"{Path(relative).name} at {relative} under {DATA_DIR_ENV}={root}; {where}."
            )
    return paths


def load_dataset(name: str) -> Scenario:
    """Load a named dataset.

    Args:
        name: A key of ``DATASETS``.

    Returns:
        The scenario, named ``name``; its ``meta`` holds ``dataset``, ``description`` and
        ``origin``.

    Raises:
        ConfigError: ``name`` is not a dataset name.
        DatasetNotFoundError: The files are not under ``C2T_DATA_DIR`` (see ``dataset_files``).
        ScenarioError: A file is present but malformed.
    """
    roadnet_path, flow_path = dataset_files(name)
    dataset = DATASETS[name]
    scenario = load_scenario(roadnet_path, flow_path, name=name)
    meta = {"dataset": name, "description": dataset.description, "origin": dataset.origin}
    return dataclasses.replace(scenario, meta=meta)
