"""Evaluation outputs for the paper's tables: energy proxies, the mask-activation series, and
the fused scorer of ``reward.scorers`` (recipes.mappo)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from c2t_reward.distil.scorer import ScorerConfig, fit
from c2t_reward.records import random_records
from c2t_reward.shape.fusion import FusedScorer
from recipes.mappo import (
    EVAL_KEYS,
    GROUP,
    RecipeError,
    evaluate_controller,
    evaluate_policy,
    make_reward_wrapper,
    reward_settings,
)
from tests.recipes.tiny_config import tiny_cfg

SERIES = ("time", "mask_rate", "decisions", "queue", "att")


@pytest.fixture(scope="module")
def controller_runs():
    cfg = tiny_cfg()
    return {
        "plain": evaluate_controller("maxpressure", cfg, [0]),
        "series": evaluate_controller("maxpressure", cfg, [0], with_series=True),
        "strict": evaluate_controller(
            "maxpressure", tiny_cfg("reward.ttc_min=50"), [0], with_series=True, series_bin_s=None
        ),
    }


def test_evaluation_reports_the_energy_proxies(controller_runs) -> None:
    assert {"stops_per_vehicle", "speed_variance"} <= set(EVAL_KEYS)
    plain = controller_runs["plain"]
    for key in EVAL_KEYS:
        assert key in plain, key
    assert plain["stops_per_vehicle"] > 0 and plain["speed_variance"] > 0
    assert "series" not in plain


def test_series_of_a_controller_episode(controller_runs) -> None:
    plain, run = controller_runs["plain"], controller_runs["series"]
    # the hook only watches: the episode's metrics are those of a run without it
    assert {k: run[k] for k in EVAL_KEYS} == {k: plain[k] for k in EVAL_KEYS}
    series = run["series"]
    assert set(series) == set(SERIES)
    assert series["time"] == [60.0, 120.0, 180.0, 240.0, 300.0]  # env.horizon=300
    assert all(len(series[k]) == 5 for k in SERIES)
    n_signals = 12  # grid_3x4
    decisions = series["decisions"]
    assert sum(decisions) % n_signals == 0 and min(decisions) > 0
    assert all(0.0 <= r <= 1.0 for r in series["mask_rate"])
    assert series["att"] == sorted(series["att"])  # ATT so far grows while queues build
    assert series["att"][-1] == pytest.approx(run["att"], rel=0.05)


def test_series_follow_the_reward_configs_mask(controller_runs) -> None:
    default, strict = controller_runs["series"]["series"], controller_runs["strict"]["series"]
    # one bin per decision time: every signal decides at each (fixed decisions)
    assert set(strict["decisions"]) == {12}
    assert strict["time"] == sorted(strict["time"]) and len(strict["time"]) > 5
    # ttc_min at the 50 s cap: any closing pair activates the mask, far more often
    pooled = np.average(strict["mask_rate"], weights=strict["decisions"])
    assert pooled > np.average(default["mask_rate"], weights=default["decisions"])


def test_series_of_a_policy_episode() -> None:
    cfg = tiny_cfg("env.horizon=120")

    def keep_phase(td: TensorDict) -> TensorDict:
        obs = td[GROUP, "observation"]
        td[GROUP, "action"] = torch.zeros(obs.shape[:-1], dtype=torch.int64)
        return td

    out = evaluate_policy(keep_phase, cfg, [0, 1], with_series=True, series_bin_s=30.0)
    assert out["n_runs"] == 2 and all(k in out for k in EVAL_KEYS)
    series = out["series"]
    assert series["time"] == [30.0, 60.0, 90.0, 120.0]
    assert all(math.isfinite(r) for r in series["mask_rate"])


# -------------------------------------------------------------------------------- fusion
@pytest.fixture(scope="module")
def scorer_files(tmp_path_factory):
    folder = tmp_path_factory.mktemp("scorers")
    rec = random_records(120, seed=0)
    rng = np.random.default_rng(0)
    a, b = rng.integers(0, 120, 200), rng.integers(0, 120, 200)
    labels = np.where(rec["delay"][a] < rec["delay"][b], 1, 2)
    paths = []
    for seed in (0, 1):
        config = ScorerConfig(variant="numeric_only", epochs=2, seed=seed)
        scorer = fit(rec[a], rec[b], None, None, labels, None, config).scorer
        paths.append(str(scorer.save(folder / f"s{seed}.pt")))
    return paths


def test_reward_scorers_build_a_fusion(scorer_files) -> None:
    first, second = scorer_files
    cfg = tiny_cfg("reward=c2t_fusion", f"reward.scorers=[{first},{second}]")
    assert list(cfg.reward.scorer_weights) == [0.5, 0.5]
    scorer, _ = reward_settings(cfg.reward, total_frames=100)
    assert isinstance(scorer, FusedScorer) and scorer.weights == (0.5, 0.5)
    records = random_records(10, seed=3)
    single, _ = reward_settings(tiny_cfg("reward=c2t", f"reward.scorer={first}").reward, 100)
    other, _ = reward_settings(tiny_cfg("reward=c2t", f"reward.scorer={second}").reward, 100)
    np.testing.assert_allclose(
        scorer.score(records), 0.5 * single.score(records) + 0.5 * other.score(records)
    )
    picked = tiny_cfg(
        "reward=c2t_fusion", f"reward.scorers=[{first},{second}]", "reward.scorer_weights=[1,0]"
    )
    fused, _ = reward_settings(picked.reward, 100)
    assert np.array_equal(fused.score(records), single.score(records))


@pytest.mark.parametrize(
    ("overrides", "match"),
    [
        (["reward=c2t_fusion"], r"reward\.scorer"),
        (["reward=c2t_fusion", "reward.scorers=[{0}]", "reward.scorer={0}"], "not both"),
        (["reward=c2t_fusion", "reward.scorers=[{0},{0},{0}]"], "scorer_weights has 2"),
        (["reward=c2t", "reward.scorer={0}", "reward.scorer_weights=[1.0]"], "needs reward"),
    ],
)
def test_fusion_config_errors_name_the_keys(scorer_files, overrides, match) -> None:
    cfg = tiny_cfg(*(o.format(scorer_files[0]) for o in overrides))
    with pytest.raises(RecipeError, match=match):
        make_reward_wrapper(object(), cfg.reward, total_frames=10)


def test_checkpoints_from_before_the_fusion_keys_still_resume() -> None:
    from omegaconf import OmegaConf

    from recipes.mappo import config_changes

    cfg = tiny_cfg()
    saved = OmegaConf.to_container(cfg, resolve=True)
    del saved["reward"]["scorers"], saved["reward"]["scorer_weights"]
    assert config_changes(saved, cfg) == {}
    fused = tiny_cfg("reward.scorers=[a.pt]")
    assert set(config_changes(saved, fused)) == {"reward.scorers"}
