"""The main job end to end on a tiny budget, its cache, and the c2t recipe runs it enables."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir

from recipes.config import register_configs
from recipes.mappo import train
from recipes.pipeline import BUDGETS, PipelineError, run_pipeline

CONF = Path(__file__).resolve().parents[2] / "conf"


@pytest.fixture(scope="module")
def pipeline_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("pipeline")
    logs: list[str] = []
    results = run_pipeline(out, budget="tiny", progress=False, log=logs.append)
    return out, results, logs


def test_pipeline_outputs(pipeline_run):
    out, results, logs = pipeline_run
    assert (out / "results.json").exists() and (out / "curves.png").stat().st_size > 1000
    on_disk = json.loads((out / "results.json").read_text())
    assert on_disk["table"].keys() == {"FixedTime", "MaxPressure", "MAPPO ext", "MAPPO c2t"}
    for row in on_disk["table"].values():
        assert row["att"] > 0 and row["aql"] >= 0
    assert results["records"] > 0 and results["labels"]["decisive"] > 10
    assert 0.0 <= results["scorer"]["val_accuracy"] <= 1.0
    assert sum("cached" in line for line in logs) == 0
    for reward in ("ext", "c2t"):  # the evaluation rows of the learning curves
        curve = on_disk["curves"][reward]
        assert curve and all(r["eval/att"] > 0 and r["frames"] > 0 for r in curve)
        assert curve[-1]["eval/att"] == pytest.approx(on_disk["table"][f"MAPPO {reward}"]["att"])


def test_rerun_is_served_from_the_cache(pipeline_run):
    out, first, _ = pipeline_run
    logs: list[str] = []
    again = run_pipeline(out, budget="tiny", progress=False, log=logs.append)
    assert sum("cached" in line for line in logs) == 6
    assert again["table"] == first["table"]


def test_bad_budget_is_a_clear_error(tmp_path):
    with pytest.raises(PipelineError, match="--budget"):
        run_pipeline(tmp_path, budget="huge", progress=False, log=lambda _: None)
    assert set(BUDGETS) >= {"demo", "tiny"}


@pytest.mark.parametrize("algo", ["mappo", "ippo"])
def test_c2t_smoke_with_the_pipelines_scorer(pipeline_run, tmp_path, algo):
    out, _, _ = pipeline_run
    scorer = next((out / "cache").glob("scorer-*/scorer.pt"))
    register_configs()
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        cfg = compose(
            config_name="config",
            overrides=[
                "experiment=smoke",
                "env.horizon=300",
                "algo.sample_size=20",
                "algo.batch_size=8",
                "algo.minibatches=2",
                "logger.progress=false",
                f"algo={algo}",
                "reward=c2t",
                f"reward.scorer={scorer}",
            ],
        )
    result = train(cfg, tmp_path)
    last = result.history[-1]
    assert last["c2t/lambda"] > 0
    assert any(k.startswith("c2t/") and k != "c2t/lambda" for k in last)
    assert result.eval["att"] > 0
