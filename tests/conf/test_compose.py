"""Every combination of config groups composes against the structured schemas."""

from __future__ import annotations

import itertools
from pathlib import Path

import pytest
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf

from recipes.config import register_configs

CONF = Path(__file__).resolve().parents[2] / "conf"


def _options(group: str) -> list[str]:
    return sorted(p.stem for p in (CONF / group).glob("*.yaml"))


GROUPS = ("env", "reward", "algo", "experiment", "logger")


def test_every_group_has_options():
    for group in GROUPS:
        assert _options(group), group


def _all_pairs(options: list[list[str]]) -> list[tuple[str, ...]]:
    """Combinations of one option per group in which every pair of options of two different
    groups occurs at least once (greedy: the product's member that covers most uncovered
    pairs, in turn)."""
    groups = range(len(options))
    todo = {
        (g, a, h, b)
        for g, h in itertools.combinations(groups, 2)
        for a in options[g]
        for b in options[h]
    }
    product = list(itertools.product(*options))
    picked = []
    while todo:
        best = max(
            product,
            key=lambda c: sum(
                (g, c[g], h, c[h]) in todo for g, h in itertools.combinations(groups, 2)
            ),
        )
        todo -= {(g, best[g], h, best[h]) for g, h in itertools.combinations(groups, 2)}
        picked.append(best)
    return picked


def test_all_combinations_compose():
    """Every pair of options of any two groups composes together (all-pairs covering).

    A group sets its own node, and the checks that span nodes (``validate_config``, the
    schema's interpolations) read two of them at a time, so every pair, not the whole
    product (384 combinations of the non-env groups, 85 s), is what can fail.
    """
    register_configs()
    options = [_options(g) for g in GROUPS]
    combos = _all_pairs(options)
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        for combo in combos:
            overrides = [f"{g}={o}" for g, o in zip(GROUPS, combo, strict=True)]
            if combo[1].startswith("c2t"):
                overrides.append("reward.scorer=scorer.pt")
            cfg = compose(config_name="config", overrides=overrides)
            plain = OmegaConf.to_container(cfg, resolve=True, throw_on_missing=True)
            assert plain["env"]["scenario"] == combo[0]
            assert plain["algo"]["name"] == combo[2]
    # every pair covered, by fewer combinations than the product
    for (g, opts_g), (h, opts_h) in itertools.combinations(enumerate(options), 2):
        seen = {(c[g], c[h]) for c in combos}
        assert seen == set(itertools.product(opts_g, opts_h)), (GROUPS[g], GROUPS[h])
    assert len(combos) < len(list(itertools.product(*options))) / 10


def test_defaults_match_paper():
    register_configs()
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        cfg = compose(config_name="config")
    algo = cfg.algo
    # the replay buffer: Algorithm 3's on-policy batch (the paper also states a 12,000-step
    # buffer; benchmarks/ppo_settings.py measured both, on-policy learned better)
    assert (algo.lr, algo.replay_buffer, algo.sample_size, algo.hidden_size) == (
        1e-3,
        0,
        3000,
        20,
    )
    assert (algo.clip_epsilon, algo.batch_size, algo.minibatches) == (0.2, 128, 16)
    assert (algo.entropy_coef, algo.gae_lambda, algo.gamma) == (1e-3, 0.95, 0.99)
    assert cfg.env.scenario == "grid_3x4" and cfg.reward.name == "ext"


def test_schema_rejects_bad_types_and_missing_scorer():
    register_configs()
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        with pytest.raises(Exception, match="delta_time"):
            compose(config_name="config", overrides=["env.delta_time=fast"])
        cfg = compose(config_name="config", overrides=["reward=c2t"])
    from recipes.mappo import RecipeError, make_reward_wrapper

    with pytest.raises(RecipeError, match=r"reward\.scorer"):
        make_reward_wrapper(object(), cfg.reward, total_frames=10)


def test_every_env_option_reaches_the_env():
    """Each EnvConfig field the env takes is passed on (demand_noise as the example)."""
    from dataclasses import fields

    from c2t_env.options import OPTION_NAMES, EnvOptions
    from recipes.config import RECIPE_ENV, EnvConfig, compose_config
    from recipes.mappo import make_vector_env

    recipe_only = {"scenario", "num_envs", "backend"}
    assert {f.name for f in fields(EnvConfig)} - recipe_only == set(OPTION_NAMES)
    # one default per option: the env's, except the recipes' named choices
    cfg = compose_config(["env.demand_noise=12.0", "env.horizon=300", "env.phase_set=4"])
    env_defaults = EnvOptions()
    for name in OPTION_NAMES:
        if name not in ("demand_noise", "horizon", "phase_set"):
            want = RECIPE_ENV.get(name, getattr(env_defaults, name))
            assert cfg.env[name] == want, name
    vec = make_vector_env(cfg.env, seeds=[0, 1])
    assert [e.demand_noise for e in vec.engines] == [12.0, 12.0]
    assert vec.options.phase_set == "4" and vec.decision == "fixed"


@pytest.mark.parametrize(
    ("override", "message"),
    [
        ("env.decision=fixd", "env.decision must be one of phase_switch, fixed"),
        ("env.protocol=resco", "env.protocol must be one of default, llmlight"),
        ("env.action_mode=toggle", "env.action_mode must be one of phase, keep_switch"),
        ("env.timing=fast", "env.timing must be one of paper, llmlight"),
        ("env.dt=0", "env.dt must be a finite number > 0"),
    ],
)
def test_bad_env_choices_fail_when_composed(override, message):
    from c2t_env.errors import ConfigError
    from recipes.config import compose_config

    with pytest.raises(ConfigError, match=message):
        compose_config([override])


def test_reward_config_defaults_are_the_wrappers():
    """One default per safety-mask option: the reward config's equal SafetyMask's."""
    from dataclasses import fields

    from c2t_reward.shape.wrapper import SafetyMask
    from recipes.config import RewardConfig

    cfg, mask = RewardConfig(), SafetyMask()
    for f in fields(SafetyMask):
        assert getattr(cfg, f.name) == getattr(mask, f.name), f.name
