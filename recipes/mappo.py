"""MAPPO / IPPO for traffic-signal control with TorchRL, launched with Hydra.

One shared policy for all traffic lights (parameter sharing through ``MultiAgentMLP``), a critic
that sees the global state (MAPPO, ``algo.centralised_critic=true``: :class:`AgentStateCritic`,
the concatenated observations, which are exactly the env's ``state()``, plus the agent's own
observation and id, one value per agent) or only its own observation (IPPO), ``ClipPPOLoss``
with GAE.

The env is ``env.num_envs`` copies of the scenario stepped by one kernel call
(:class:`c2t_env.torch_env.TrafficTorchEnv`, seeds ``seed, seed + 1, ...``); the C2T reward is
mixed over the acting agents of all copies at once. ``env.backend=pettingzoo`` runs the same
recipe through TorchRL's ``PettingZooWrapper`` instead (one copy; the path any other PettingZoo
env takes). Each iteration collects ``algo.sample_size`` frames, env steps summed over the
copies (rounded up to whole batch steps, and to whole episodes in the ``fixed`` decision mode,
so that every iteration starts from fresh episodes and a resumed run replays exactly), adds
them with their advantages to a replay buffer of the last
``algo.replay_buffer`` env steps, and makes ``algo.epochs`` x ``algo.minibatches`` Adam updates on
random minibatches of ``algo.batch_size`` env steps (paper section 5.3: LLMLight's PPO
settings; the paper does not give the number of passes: 8 learned much faster than 1 on
grid_3x4). ``algo.replay_buffer=0`` (the default) is on-policy PPO (Algorithm 3: the buffer
holds the iteration's batch alone, visited without replacement). Under ``env.decision=phase_switch``
each agent learns from its own decisions only (:mod:`recipes.smdp`: semi-MDP GAE and a masked
PPO loss; ``algo.semi_mdp=false`` for ordinary transitions). With
``reward=ext`` the external reward is z-scored by running statistics and clipped like the c2t
streams (``reward.normalize=false`` gives the raw reward).

Usage::

    python -m recipes.mappo env=jinan_1 reward=c2t reward.scorer=scorer.pt
    python -m recipes.mappo -m experiment.seed=0,1,2,3,4 algo=ippo   # in parallel (joblib)
    python -m recipes.mappo algo.collector=ray ray.num_workers=4      # Ray workers collect

Outputs in the run directory: ``metrics.csv`` (or TensorBoard events), ``eval.json``,
``checkpoint.pt`` (resume with ``experiment.resume=true experiment.out_dir=<that dir>``).
"""

from __future__ import annotations

import contextlib
import csv
import json
import logging
import math
import os
import random
import time
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf

from c2t_env.errors import C2TError
from c2t_env.files import atomic_write, atomic_write_text
from c2t_env.options import EnvOptions
from recipes.collectors import collector_metrics, collector_workers, make_collector
from recipes.config import AlgoConfig, EnvConfig, RewardConfig, register_configs

GROUP = "tls"  # TorchRL groups agents tls_0..tls_{n-1} into one group "tls"
# the paper's tables: efficiency, safety, stability, and the appendix's energy proxies
EVAL_KEYS = (
    "att",
    "aql",
    "awt",
    "ttc_p10",
    "ttc_p25",
    "harsh_brakes_per_km",
    "oscillation",
    "stops_per_vehicle",
    "speed_variance",
)

# torchrl says it was tested with pettingzoo 1.24.3; harmless with 1.27 (STACK.md)
warnings.filterwarnings("ignore", message="PettingZoo in TorchRL is tested", category=UserWarning)


class RecipeError(C2TError, ValueError):
    """A config value the recipe cannot use (the message names the key)."""


# ----------------------------------------------------------------------------- building blocks


def env_options(env_cfg: EnvConfig | DictConfig) -> dict[str, Any]:
    """The env keyword arguments of ``env_cfg``: its :class:`~c2t_env.options.EnvOptions`
    fields, checked (a bad choice names the ``env.`` key)."""
    return EnvOptions.of(env_cfg, prefix="env.").kwargs()


def make_parallel_env(env_cfg: EnvConfig | DictConfig, *, seed: int, scenario: str | None = None):
    """The C2T ``ParallelEnv`` described by ``env_cfg``."""
    import c2t_env

    return c2t_env.parallel_env(scenario or env_cfg.scenario, seed=seed, **env_options(env_cfg))


def reward_settings(reward_cfg: RewardConfig | DictConfig, total_frames: int, gate_window: int = 1):
    """The scorer and the :class:`~c2t_reward.shape.wrapper.RewardMix` options of ``reward_cfg``, or
    ``None`` for the raw env reward (``reward=ext reward.normalize=false``).

    ``gate_window``: the gated schedule's window when ``reward.gate_window`` is null (the
    trainer passes the episodes of one iteration, so the gate compares iteration with
    iteration)."""
    if reward_cfg.name == "ext":
        if not reward_cfg.normalize:
            return None
        # the external reward alone, z-scored by its running statistics and clipped: the same
        # scaling the c2t streams get, so that the comparison is about the reward's content
        return None, {
            "mask": None,
            "kappa_unsafe": 0.0,
            "intrinsic": False,
            "normalize": True,
            "clip": reward_cfg.clip,
            "stats": reward_cfg.stats,
            "epsilon": reward_cfg.epsilon,
        }
    if reward_cfg.name != "c2t":
        raise RecipeError(f"reward.name must be 'ext' or 'c2t', got {reward_cfg.name!r}")
    from c2t_reward.shape.schedules import (
        ConstantSchedule,
        LinearWarmup,
        PerformanceGated,
        WarmupDecay,
    )
    from c2t_reward.shape.wrapper import SafetyMask

    warmup = max(1, int(reward_cfg.warmup_frac * total_frames))
    lam = float(reward_cfg.lambda_max)
    schedules = {
        "constant": lambda: ConstantSchedule(lam),
        "warmup": lambda: LinearWarmup(lambda_max=lam, warmup=warmup),
        "warmup_decay": lambda: WarmupDecay(
            lambda_max=lam, warmup=warmup, decay=max(1, total_frames - warmup)
        ),
        "gated": lambda: PerformanceGated(
            lambda_max=lam,
            ramp=warmup,
            window=int(reward_cfg.gate_window or gate_window),
        ),
    }
    if reward_cfg.schedule not in schedules:
        raise RecipeError(
            f"reward.schedule must be one of {', '.join(schedules)}, got {reward_cfg.schedule!r}"
        )
    scorer = load_scorer(reward_cfg)
    mask = None
    if reward_cfg.use_mask:
        mask = SafetyMask(
            ttc_min=reward_cfg.ttc_min,
            a_max=reward_cfg.a_max,
            red_light=bool(reward_cfg.red_light),
            harsh_brakes_max=reward_cfg.harsh_brakes_max,
        )
    return scorer, {
        "mask": mask,
        "kappa_unsafe": reward_cfg.kappa_unsafe,
        "schedule": schedules[reward_cfg.schedule](),
        "normalize": reward_cfg.normalize,
        "clip": reward_cfg.clip,
        "intrinsic": bool(reward_cfg.use_intrinsic),
        "stats": reward_cfg.stats,
        "epsilon": reward_cfg.epsilon,
        "lambda_after_norm": bool(reward_cfg.lambda_after_norm),
        "mix": reward_cfg.mix,
    }


def load_scorer(reward_cfg: RewardConfig | DictConfig):
    """``reward.scorer`` loaded, or ``reward.scorers`` fused with ``reward.scorer_weights``
    (:class:`~c2t_reward.shape.fusion.FusedScorer`), or ``None`` without the intrinsic stream."""
    scorers = list(reward_cfg.get("scorers") or [])
    weights = [float(w) for w in reward_cfg.get("scorer_weights") or []]
    if scorers and reward_cfg.scorer:
        raise RecipeError(
            "give reward.scorer (one scorer) or reward.scorers (a fusion), not both "
            f"(got scorer={reward_cfg.scorer!r}, scorers={scorers})"
        )
    if weights and not scorers:
        raise RecipeError(
            f"reward.scorer_weights={weights} needs reward.scorers (one weight per scorer)"
        )
    if scorers and weights and len(weights) != len(scorers):
        raise RecipeError(
            f"reward.scorer_weights has {len(weights)} weights for {len(scorers)} "
            "reward.scorers: give one per scorer (or none for equal weights)"
        )
    if not scorers and not reward_cfg.scorer:
        raise RecipeError(
            "reward=c2t needs reward.scorer=<path of a scorer from c2t fit-scorer> "
            "(or reward.scorers=[...] for a fusion)"
        )
    if not reward_cfg.use_intrinsic:
        return None
    if not scorers:
        from c2t_reward.distil.scorer import Scorer

        return Scorer.load(reward_cfg.scorer)
    from c2t_reward.shape.fusion import FusionError, load_fused_scorer

    try:
        return load_fused_scorer(scorers, weights)
    except FusionError as exc:
        raise RecipeError(f"reward.scorers / reward.scorer_weights: {exc}") from None


def make_reward_wrapper(
    par_env, reward_cfg: RewardConfig | DictConfig, total_frames: int, gate_window: int = 1
):
    """Wrap ``par_env`` in the C2T reward (``C2TReward``), or return it unchanged.

    Returns:
        ``(env, wrapper_or_None)``.
    """
    settings = reward_settings(reward_cfg, total_frames, gate_window)
    if settings is None:
        return par_env, None
    from c2t_reward.shape.wrapper import C2TReward

    wrapper = C2TReward(par_env, settings[0], **settings[1])
    return wrapper, wrapper


def make_vector_env(env_cfg: EnvConfig | DictConfig, *, seeds, scenario: str | None = None):
    """``len(seeds)`` copies of the env described by ``env_cfg`` (a ``VectorTrafficEnv``)."""
    from c2t_env.vector import VectorTrafficEnv

    return VectorTrafficEnv(
        scenario or env_cfg.scenario, len(seeds), seeds=list(seeds), **env_options(env_cfg)
    )


@contextlib.contextmanager
def _reward_options():
    """The reward layer checks its options (mix, stats, clip, mask thresholds, ...); its
    complaint becomes a recipe error about the ``reward`` config group."""
    from c2t_reward.shape.wrapper import RewardConfigError

    try:
        yield
    except RewardConfigError as exc:
        raise RecipeError(f"reward config: {exc}") from None


def make_env(cfg: DictConfig, *, seed: int, total_frames: int = 1):
    """The TorchRL env with episode returns (``RewardSum``).

    ``env.backend=native`` (default): :class:`~c2t_env.torch_env.TrafficTorchEnv`, ``env.num_envs``
    copies with seeds ``seed, seed + 1, ...`` and the C2T reward mixed over the whole batch.
    ``env.backend=pettingzoo``: ``PettingZooWrapper(C2TReward(parallel_env(...)))``, one copy
    (the path of any other PettingZoo env; the two give the same tensors for one copy).

    Returns:
        ``(torchrl_env, reward_mix_or_None)``: the object with ``lam``, ``set_progress`` and
        ``state_dict`` that the trainer drives.
    """
    from torchrl.envs import RewardSum, TransformedEnv

    if cfg.env.backend == "native":
        from c2t_env.torch_env import TrafficTorchEnv
        from c2t_reward.shape.wrapper import RewardMix

        n = int(cfg.env.num_envs)
        vec = make_vector_env(cfg.env, seeds=range(seed, seed + n))
        with _reward_options():
            settings = reward_settings(cfg.reward, total_frames, episodes_per_iteration(cfg))
            agents = [f"tls_{k}" for k in range(vec.n_agents)]
            mix = None if settings is None else RewardMix(settings[0], agents, **settings[1])
        base = TrafficTorchEnv(vector=vec, reward_mix=mix)
        wrapper = mix
    elif cfg.env.backend == "pettingzoo":
        from torchrl.envs.libs.pettingzoo import PettingZooWrapper

        if int(cfg.env.num_envs) != 1:
            raise RecipeError(
                f"env.backend=pettingzoo runs one copy: set env.num_envs=1 (got {cfg.env.num_envs})"
            )
        par = make_parallel_env(cfg.env, seed=seed)
        with _reward_options():
            par, wrapper = make_reward_wrapper(
                par, cfg.reward, total_frames, episodes_per_iteration(cfg)
            )
        base = PettingZooWrapper(
            par, categorical_actions=True, use_mask=False, return_state=True, seed=seed
        )
        if list(base.group_map) != [GROUP]:
            raise RecipeError(f"expected one agent group {GROUP!r}, got {list(base.group_map)}")
    else:
        raise RecipeError(f"env.backend must be 'native' or 'pettingzoo', got {cfg.env.backend!r}")
    env = TransformedEnv(
        base,
        RewardSum(in_keys=[base.reward_key], out_keys=[(GROUP, "episode_reward")]),
    )
    return env, wrapper


def _group_shape(env) -> tuple[int, int]:
    """``(n_agents, obs_dim)`` of the env's agent group."""
    shape = env.observation_spec[GROUP, "observation"].shape
    return int(shape[-2]), int(shape[-1])


def _per_agent_mlp(env, n_outputs: int, algo: AlgoConfig | DictConfig):
    """An MLP from each agent's own observation, its weights shared by all agents."""
    from torchrl.modules import MultiAgentMLP

    n_agents, obs_dim = _group_shape(env)
    return MultiAgentMLP(
        n_agent_inputs=obs_dim,
        n_agent_outputs=n_outputs,
        n_agents=n_agents,
        centralised=False,
        share_params=True,
        depth=algo.depth,
        num_cells=algo.hidden_size,
        activation_class=torch.nn.Tanh,
    )


def make_policy(env, algo: AlgoConfig | DictConfig):
    """The shared stochastic policy: per-agent MLP (shared weights) -> Categorical."""
    from tensordict.nn import TensorDictModule
    from torch.distributions import Categorical
    from torchrl.modules import ProbabilisticActor

    net = _per_agent_mlp(env, int(env.full_action_spec[GROUP, "action"].space.n), algo)
    module = TensorDictModule(net, in_keys=[(GROUP, "observation")], out_keys=[(GROUP, "logits")])
    return ProbabilisticActor(
        module=module,
        spec=env.full_action_spec[GROUP, "action"],
        in_keys=[(GROUP, "logits")],
        out_keys=[env.action_key],
        distribution_class=Categorical,
        return_log_prob=True,
        log_prob_key=(GROUP, "sample_log_prob"),
    )


class AgentStateCritic(torch.nn.Module):
    """MAPPO's agent-specific value: V_i(s, o_i, i) for every agent i, with shared weights.

    The global state s (all agents' observations, the env's ``state()``) is encoded once per
    step, ``tanh(W s)``; each agent's value head then reads that code, its own observation and
    its one-hot id, so agents with different rewards get different values while the
    parameters do not grow with the number of agents times the state (196 signals x 27 features
    would make a per-agent copy of the state 20 times the policy's size).

    Args:
        n_agents, obs_dim: The group's shape.
        hidden: Width of the state code and of the head's layers.
        depth: Hidden layers of the head.
    """

    def __init__(self, n_agents: int, obs_dim: int, hidden: int, depth: int) -> None:
        super().__init__()
        from torchrl.modules import MLP

        self.n_agents = int(n_agents)
        self.encode = torch.nn.Sequential(
            torch.nn.Linear(n_agents * obs_dim, hidden), torch.nn.Tanh()
        )
        self.head = MLP(
            in_features=hidden + obs_dim + n_agents,
            out_features=1,
            depth=depth,
            num_cells=hidden,
            activation_class=torch.nn.Tanh,
        )
        self.register_buffer("ids", torch.eye(n_agents), persistent=False)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """``obs[..., n, d]`` -> values ``[..., n, 1]``."""
        lead = obs.shape[:-2]
        code = self.encode(obs.flatten(-2))  # [..., hidden]
        code = code.unsqueeze(-2).expand(*lead, self.n_agents, code.shape[-1])
        ids = self.ids.expand(*lead, self.n_agents, self.n_agents)
        return self.head(torch.cat([code, obs, ids], dim=-1))


def make_critic(env, algo: AlgoConfig | DictConfig):
    """The value function: agent-aware centralised (MAPPO, :class:`AgentStateCritic`) or per
    agent from its own observation (IPPO, shared weights)."""
    from tensordict.nn import TensorDictModule

    if algo.centralised_critic:
        n_agents, obs_dim = _group_shape(env)
        net = AgentStateCritic(n_agents, obs_dim, int(algo.hidden_size), int(algo.depth))
    else:
        net = _per_agent_mlp(env, 1, algo)
    return TensorDictModule(
        net, in_keys=[(GROUP, "observation")], out_keys=[(GROUP, "state_value")]
    )


def make_loss(policy, critic, env, algo: AlgoConfig | DictConfig):
    """``ClipPPOLoss`` with GAE over the agent group's keys."""
    from torchrl.objectives import ClipPPOLoss, ValueEstimators

    loss = ClipPPOLoss(
        actor_network=policy,
        critic_network=critic,
        clip_epsilon=algo.clip_epsilon,
        entropy_coeff=algo.entropy_coef,
        normalize_advantage=True,  # advantages are z-scored per minibatch (stable with raw r_ext)
        normalize_advantage_exclude_dims=(-2,),  # ... separately for each agent
    )
    loss.set_keys(
        reward=env.reward_key,
        action=env.action_key,
        sample_log_prob=(GROUP, "sample_log_prob"),
        value=(GROUP, "state_value"),
        done=(GROUP, "done"),
        terminated=(GROUP, "terminated"),
    )
    loss.make_value_estimator(ValueEstimators.GAE, gamma=algo.gamma, lmbda=algo.gae_lambda)
    return loss


# ----------------------------------------------------------------------------- evaluation
@dataclass
class LoadedPolicy:
    """A trained policy rebuilt from its checkpoint (:func:`load_policy`)."""

    policy: Any  # the actor (TorchRL module), eval mode
    cfg: DictConfig  # the checkpoint's config, one env copy
    ckpt: dict  # the loaded checkpoint
    mix: Any  # the C2T reward's mix, checkpoint's statistics, frozen (None: other reward/not asked)


def load_policy(
    checkpoint: str | Path,
    *,
    scenario: str | None = None,
    seconds: float | None = None,
    option: str = "checkpoint",
    with_mix: bool = True,
) -> LoadedPolicy:
    """The trained policy of a recipe ``checkpoint.pt`` (its weights loaded, in eval mode),
    rebuilt for its own scenario or ``scenario`` (the actor is shared over agents, so another
    number of signals is fine when the observations have the same size).

    Args:
        checkpoint: A ``checkpoint.pt`` written by :func:`train`.
        scenario: Another scenario than the checkpoint's.
        seconds: Another episode length than the checkpoint's ``env.horizon``.
        option: The name of the option the path came from, for the error messages.
        with_mix: Also rebuild the C2T reward's mix with the checkpoint's statistics (they
            are per TLC agent: the scenario must have the checkpoint's agents).

    Returns:
        The policy, the checkpoint's config (one env copy, with the scenario and horizon asked
        for), the loaded checkpoint, and the C2T reward's mix (``None`` for another reward or
        without ``with_mix``) with the checkpoint's statistics, frozen.

    Raises:
        RecipeError: No such file, or not a readable recipe checkpoint.
    """
    path = Path(checkpoint)
    if not path.is_file():
        raise RecipeError(f"{option}: no checkpoint at {path}")
    try:
        ckpt = torch.load(path, weights_only=False)
    except Exception as exc:  # torch raises anything from pickle/zip errors to EOFError
        raise RecipeError(f"{option} {path}: not a readable checkpoint ({exc})") from None
    if not isinstance(ckpt, dict) or "policy" not in ckpt or "config" not in ckpt:
        raise RecipeError(f"{option} {path}: not a C2T recipe checkpoint (no policy or config)")
    cfg = OmegaConf.create(ckpt["config"])
    cfg.env.num_envs = 1
    if seconds is not None:
        cfg.env.horizon = float(seconds)
    if scenario is not None:
        cfg.env.scenario = scenario
    env, mix = make_env(cfg, seed=0)
    policy = make_policy(env, cfg.algo)
    env.close()
    policy.load_state_dict(ckpt["policy"])
    policy.eval()
    if not with_mix:
        mix = None
    elif mix is not None:
        if ckpt.get("wrapper") is not None:
            mix.load_state_dict(ckpt["wrapper"])
        mix.freeze()
    return LoadedPolicy(policy, cfg, ckpt, mix)


def policy_actor(policy):
    """``act(obs) -> actions``: the policy's argmax actions for a batch of observations
    (``float32[n_agents, obs_dim]``), as :meth:`VectorTrafficEnv.run_episodes` takes them."""
    from tensordict import TensorDict
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    @torch.no_grad()
    def act(obs: np.ndarray) -> np.ndarray:
        td = TensorDict({(GROUP, "observation"): torch.from_numpy(obs)}, batch_size=[len(obs)])
        with set_exploration_type(ExplorationType.DETERMINISTIC):
            return policy(td)[GROUP, "action"].numpy()

    return act


@torch.no_grad()
def evaluate_policy(
    policy,
    cfg: DictConfig,
    seeds,
    scenario: str | None = None,
    *,
    with_series: bool = False,
    series_bin_s: float | None = 60.0,
) -> dict:
    """Deterministic (argmax) policy on fresh envs, one copy per seed stepped together: mean
    network metrics over ``seeds`` (each copy is the PettingZoo env with its seed).

    ``with_series``: also ``series``, the episode over time (:class:`EpisodeSeries`: the
    safety mask's activation rate, queue and ATT so far per ``series_bin_s`` seconds)."""
    vec = make_vector_env(cfg.env, seeds=seeds, scenario=scenario)
    series = EpisodeSeries(vec, cfg) if with_series else None
    out = _mean_metrics(vec.run_episodes(policy_actor(policy), series))
    if series is not None:
        out["series"] = series.result(series_bin_s)
    return out


def evaluate_controller(
    name: str,
    cfg: DictConfig,
    seeds,
    scenario: str | None = None,
    *,
    with_series: bool = False,
    series_bin_s: float | None = 60.0,
) -> dict:
    """FixedTime / MaxPressure through the same env protocol as the policy (under the
    ``llmlight`` protocol, LLMLight's variants of them), one copy per seed.

    ``with_series``: also ``series`` (see :func:`evaluate_policy`)."""
    from c2t_env.protocols import get_protocol

    vec = make_vector_env(cfg.env, seeds=seeds, scenario=scenario)
    proto = get_protocol(cfg.env.protocol)
    series = EpisodeSeries(vec, cfg) if with_series else None
    out = _mean_metrics(vec.run_controllers([proto.controller(name) for _ in vec.engines], series))
    if series is not None:
        out["series"] = series.result(series_bin_s)
    return out


class EpisodeSeries:
    """An evaluation episode over time: the ``on_step`` hook of ``VectorTrafficEnv.run_episodes``.

    After every step it keeps the acting agents' records (one per (intersection, decision)
    pair) of the copies still in their first episode, and each such copy's ATT so far; then
    :meth:`result` bins them (:func:`c2t_reward.shape.mask_rate.mask_activation_series`) with
    the safety mask of ``cfg.reward`` (``reward.ttc_min``, ``a_max``, ``red_light``,
    ``harsh_brakes_max``; default ttc_min 1.5 s), whether or not the run used the C2T reward.
    """

    def __init__(self, vec, cfg: DictConfig) -> None:
        from c2t_reward.shape.wrapper import SafetyMask

        r = cfg.get("reward") or RewardConfig()
        self.mask = SafetyMask(
            ttc_min=float(r.ttc_min),
            a_max=float(r.a_max),
            red_light=bool(r.red_light),
            harsh_brakes_max=r.harsh_brakes_max,
        )
        self.vec = vec
        self.horizon = float(vec.horizon)
        self._records: list[np.ndarray] = []
        self._att_time: list[float] = []
        self._att: list[float] = []

    def __call__(self, step, live: np.ndarray) -> None:
        """Record one step (``step.acting``: who decided; ``live``: copies in their episode)."""
        acting = step.acting & live[:, None]
        if acting.any():
            self._records.append(self.vec.records()[acting])
        for b in np.flatnonzero(live).tolist():
            engine = self.vec.engines[b]
            self._att_time.append(float(engine.time))
            self._att.append(float(engine.average_travel_time()))

    def records(self) -> np.ndarray:
        """The acting agents' records so far, in step order (one per (intersection, decision)
        of the copies in their first episode)."""
        return np.concatenate(self._records) if self._records else self.vec.records()[:0, 0]

    def result(self, bin_s: float | None = 60.0) -> dict[str, list]:
        """``time`` (bin ends, s), ``mask_rate`` (fraction of the bin's (intersection,
        decision) pairs with an active mask), ``decisions`` (pairs per bin), ``queue`` (mean
        stopped vehicles per intersection at its decisions) and ``att`` (mean ATT so far, s,
        over the copies' steps in the bin), as lists; NaN where a bin has none."""
        from c2t_reward.shape.mask_rate import binned_mean, mask_activation_series, time_bins

        records = self.records()
        out = mask_activation_series(
            records,
            mask=self.mask,
            bin_s=bin_s,
            horizon=self.horizon if bin_s is not None else None,
            values={"queue": records["queue"].sum(axis=-1)},
        )
        if bin_s is None:
            # one bin per decision time: the ATT of the steps at those times
            labels = out["time"]
            pos = np.searchsorted(labels, self._att_time)
            hit = (pos < len(labels)) & (labels[np.minimum(pos, len(labels) - 1)] == self._att_time)
            att = binned_mean(pos[hit], np.asarray(self._att)[hit], len(labels))
        else:
            _, index = time_bins(np.asarray(self._att_time), bin_s, self.horizon)
            att = binned_mean(index, np.asarray(self._att), len(out["time"]))
        out["att"] = att
        return {k: np.asarray(v).tolist() for k, v in out.items()}


def _mean_metrics(runs: list[dict]) -> dict:
    out = {}
    for key in runs[0]:
        values = [r[key] for r in runs]
        if all(isinstance(v, int | float) for v in values):
            out[key] = float(np.nanmean(values)) if not all(np.isnan(values)) else math.nan
    out["n_runs"] = len(runs)
    return out


# ----------------------------------------------------------------------------- logging
def _number(text: str) -> float | int | None:
    """A metrics.csv cell as the number it was logged as (empty: None)."""
    if text == "":
        return None
    value = float(text)
    return int(value) if value.is_integer() and "." not in text and "e" not in text else value


def read_metrics(path: Path) -> list[dict]:
    """The rows of a run's ``metrics.csv``, each cell the number it was logged as (empty: None)."""
    with open(path, newline="") as fh:
        return [{k: _number(v) for k, v in row.items()} for row in csv.DictReader(fh)]


class MetricLogger:
    """``csv``: one row per logged step in ``metrics.csv``; ``tensorboard``: event files."""

    def __init__(self, name: str, out_dir: Path, resume: bool) -> None:
        self.name = name
        self.out_dir = out_dir
        self._writer = None
        self._rows: list[dict] = []
        if name == "tensorboard":
            try:
                from torch.utils.tensorboard import SummaryWriter
            except ImportError as exc:
                raise RecipeError(
                    "logger=tensorboard needs the tensorboard package (pip install tensorboard)"
                ) from exc
            self._writer = SummaryWriter(str(out_dir / "tb"))
        elif name != "csv":
            raise RecipeError(f"logger.name must be 'csv' or 'tensorboard', got {name!r}")
        self._csv = out_dir / "metrics.csv"
        if resume and self._csv.exists():
            self._rows = read_metrics(self._csv)

    def keep_until(self, frames: int) -> None:
        """Forget rows logged after ``frames`` (a run killed between logging an iteration and
        checkpointing it logs that iteration again when it resumes)."""
        self._rows = [r for r in self._rows if r["frames"] <= frames]

    def log(self, metrics: dict[str, float], step: int) -> None:
        """Record ``metrics`` at ``step`` (frames)."""
        row = {"frames": step, **{k: float(v) for k, v in metrics.items()}}
        self._rows.append(row)
        if self._writer is not None:
            for k, v in metrics.items():
                self._writer.add_scalar(k, float(v), step)
            self._writer.flush()
        keys: list[str] = []
        for r in self._rows:
            keys.extend(k for k in r if k not in keys)
        tmp = self._csv.with_suffix(".csv.tmp")
        with open(tmp, "w", newline="") as fh:
            writer = csv.DictWriter(fh, fieldnames=keys)
            writer.writeheader()
            writer.writerows(self._rows)
        os.replace(tmp, self._csv)

    @property
    def rows(self) -> list[dict]:
        """Everything logged so far."""
        return self._rows


# ----------------------------------------------------------------------------- training
def eval_due(exp: DictConfig, it: int) -> bool:
    """Whether iteration ``it`` (from 0) ends with an evaluation: every ``experiment.eval_every``
    iterations, after each of the last ``experiment.eval_last``, and after the last one."""
    n, every = int(exp.iterations), int(exp.eval_every)
    return (every > 0 and (it + 1) % every == 0) or it >= n - max(int(exp.eval_last), 1)


def last_evals_mean(rows: list[dict], exp: DictConfig) -> dict | None:
    """The mean of each ``eval/`` metric over the evaluations after the last
    ``experiment.eval_last`` iterations (``None`` when it is 0), with the iterations (from 1)
    they followed. ``rows`` are the logger's, a resumed run's earlier ones included."""
    if int(exp.eval_last) <= 0:
        return None
    first = int(exp.iterations) - int(exp.eval_last)
    tail = [
        r
        for r in rows
        if r.get("charts/iteration") is not None
        and r["charts/iteration"] >= first
        and any(k.startswith("eval/") and r[k] is not None for k in r)
    ]
    keys = sorted({k for r in tail for k in r if k.startswith("eval/")})
    mean = {
        k.split("/", 1)[1]: float(np.nanmean([r[k] for r in tail if r.get(k) is not None]))
        for k in keys
    }
    return {"iterations": [int(r["charts/iteration"]) + 1 for r in tail], "mean": mean}


@dataclass
class TrainResult:
    """What :func:`train` returns."""

    out_dir: Path
    eval: dict[str, Any]
    history: list[dict]
    policy: Any
    frames: int


def seed_everything(seed: int) -> None:
    """Seed python, numpy and torch."""
    random.seed(seed)
    np.random.seed(seed)  # noqa: NPY002 - third-party code may draw from the global generator
    torch.manual_seed(seed)


def _rng_state() -> dict:
    return {
        "python": random.getstate(),
        "numpy": np.random.get_state(),  # noqa: NPY002 - the global generator is seeded too
        "torch": torch.get_rng_state(),
    }


def _set_rng_state(state: dict) -> None:
    random.setstate(state["python"])
    np.random.set_state(state["numpy"])  # noqa: NPY002 - restores the global generator
    torch.set_rng_state(state["torch"])


def episode_steps(env_cfg) -> int | None:
    """Env steps per episode in the ``fixed`` decision mode (None in ``phase_switch``)."""
    if env_cfg.decision != "fixed":
        return None
    return math.ceil(env_cfg.horizon / env_cfg.delta_time - 1e-9)


def batch_frames(cfg: DictConfig) -> int:
    """Frames (env steps of one copy, summed over the copies) per iteration: ``algo.sample_size``
    rounded up to a whole number of batch steps (and of episodes in the ``fixed`` mode); with
    ``algo.collector=ray`` the copies are those of all ``ray.num_workers`` workers."""
    copies = int(cfg.env.num_envs) * collector_workers(cfg)  # with Ray: all workers' copies
    if copies < 1:
        raise RecipeError(f"env.num_envs must be >= 1, got {copies}")
    if int(cfg.algo.sample_size) < 1:
        raise RecipeError(f"algo.sample_size must be >= 1 frame, got {cfg.algo.sample_size}")
    unit = copies * (episode_steps(cfg.env) or 1)
    return math.ceil(int(cfg.algo.sample_size) / unit) * unit


def episodes_per_iteration(cfg: DictConfig) -> int:
    """Episodes that end in one iteration's batch (all copies; at least one per copy)."""
    steps = episode_steps(cfg.env)
    if steps:
        return max(1, batch_frames(cfg) // steps)
    return max(1, int(cfg.env.num_envs))


def episode_ext_returns(batch) -> list[float]:
    """The raw external returns (``c2t/r_ext`` summed over agents and steps) of the episodes
    that end in a collected ``batch``, in the order they end (copies in order at the same
    step); ``[]`` without the info."""
    key = ("next", GROUP, "info", "c2t/r_ext")
    if key not in batch.keys(include_nested=True):
        return []
    steps = batch.shape[-1]
    r = batch[key].reshape(-1, steps, batch[key].shape[-1]).sum(-1).double()
    done = batch["next", "done"].reshape(-1, steps)
    ended = []
    for b, (row, ends) in enumerate(zip(r, done, strict=True)):
        start = 0
        for t in torch.nonzero(ends).flatten().tolist():
            ended.append((t, b, float(row[start : t + 1].sum())))
            start = t + 1
    return [value for _, _, value in sorted(ended)]


def train(cfg: DictConfig, out_dir: str | Path | None = None) -> TrainResult:
    """Train one seed as configured; returns the final evaluation and the history.

    Args:
        cfg: The composed config.
        out_dir: Output directory (default: ``experiment.out_dir``).
    """
    from torchrl.data import (
        LazyTensorStorage,
        RandomSampler,
        ReplayBuffer,
        SamplerWithoutReplacement,
    )

    # torchrl logs every storage it allocates at INFO; a long run's log is for the run
    logging.getLogger("torchrl").setLevel(logging.WARNING)
    exp = cfg.experiment
    algo = cfg.algo
    if algo.name not in ("mappo", "ippo"):  # recipes.config.PPO_ALGOS
        raise RecipeError(f"algo={algo.name} is a DQN-family baseline: python -m recipes.dqn")
    torch.set_num_threads(int(exp.threads))
    out_dir = Path(out_dir if out_dir is not None else exp.out_dir).resolve()
    out_dir.mkdir(parents=True, exist_ok=True)
    seed_everything(int(exp.seed))

    frames_per_batch = batch_frames(cfg)
    total_frames = frames_per_batch * int(exp.iterations)

    env, wrapper = make_env(cfg, seed=int(exp.seed), total_frames=total_frames)
    policy = make_policy(env, algo)
    critic = make_critic(env, algo)
    loss_module = make_loss(policy, critic, env, algo)
    optimizer = torch.optim.Adam(loss_module.parameters(), lr=algo.lr)
    # phase-switch decisions: every agent learns from its own decisions (recipes.smdp)
    smdp = cfg.env.decision == "phase_switch" and bool(algo.semi_mdp)
    if smdp:
        from recipes.smdp import MaskedPPOLoss, semi_mdp_gae

        masked_loss = MaskedPPOLoss(
            policy, critic, clip_epsilon=algo.clip_epsilon, entropy_coef=algo.entropy_coef
        )
    on_policy = int(algo.replay_buffer) == 0
    if int(algo.replay_buffer) < 0:
        raise RecipeError(
            f"algo.replay_buffer must be >= 0 (0: on-policy), got {algo.replay_buffer}"
        )
    buffer = ReplayBuffer(
        storage=LazyTensorStorage(max(int(algo.replay_buffer), frames_per_batch)),
        # on-policy: each iteration's batch alone, visited in shuffled minibatches
        sampler=SamplerWithoutReplacement() if on_policy else RandomSampler(),
        batch_size=int(algo.batch_size),
    )
    logger = MetricLogger(cfg.logger.name, out_dir, bool(exp.resume))
    ckpt_path = out_dir / "checkpoint.pt"
    start_iter = 0
    frames = 0
    if exp.resume:
        ckpt = load_checkpoint(ckpt_path, cfg)
        try:
            policy.load_state_dict(ckpt["policy"])
            critic.load_state_dict(ckpt["critic"])
            optimizer.load_state_dict(ckpt["optimizer"])
            if ckpt.get("buffer") is not None:
                buffer.load_state_dict(ckpt["buffer"])
            if wrapper is not None and ckpt.get("wrapper") is not None:
                wrapper.load_state_dict(ckpt["wrapper"])
        except (RuntimeError, KeyError, ValueError) as exc:  # shapes of another config
            raise RecipeError(
                f"{ckpt_path}: does not fit this config's networks/buffers ({exc})"[:2000]
            ) from None
        for group in optimizer.param_groups:  # an allowed change of algo.lr takes effect
            group["lr"] = float(algo.lr)
        start_iter = int(ckpt["iteration"]) + 1
        frames = int(ckpt["frames"])
        logger.keep_until(frames)  # rows logged after the checkpoint are logged again

    if start_iter >= int(exp.iterations):
        final = (
            json.loads((out_dir / "eval.json").read_text())
            if (out_dir / "eval.json").exists()
            else {}
        )
        return TrainResult(out_dir, final, logger.rows, policy, frames)

    remaining = frames_per_batch * (int(exp.iterations) - start_iter)
    collector, wrapper = make_collector(
        cfg, env, policy, frames_per_batch=frames_per_batch, total_frames=remaining, wrapper=wrapper
    )
    if exp.resume:
        _set_rng_state(ckpt["rng"])

    eval_seeds = list(exp.eval_seeds)
    final_eval: dict[str, Any] = {}
    progress = None
    if cfg.logger.progress:
        from tqdm import tqdm

        progress = tqdm(
            total=int(exp.iterations),
            initial=start_iter,
            desc="iterations",
            unit="it",
            disable=None,  # a bar on a terminal only, never in a log file
        )
    t_start = time.perf_counter()
    t_iter = t_start  # the end of the last iteration's update: SPS counts collection + update
    for offset, batch in enumerate(collector):
        it = start_iter + offset
        t_collected = time.perf_counter()
        frames += batch.numel()
        if wrapper is not None:
            for ret in episode_ext_returns(batch):
                wrapper.report_return(ret)  # the performance-gated schedule's evidence
            wrapper.set_progress(frames)
        if smdp:
            semi_mdp_gae(
                batch,
                critic,
                gamma=float(algo.gamma),
                lmbda=float(algo.gae_lambda),
                delta_time=float(cfg.env.delta_time),
            )
        else:
            with torch.no_grad():
                loss_module.value_estimator(
                    batch,
                    params=loss_module.critic_network_params,
                    target_params=loss_module.target_critic_network_params,
                )
        if on_policy:
            buffer.empty()  # Algorithm 3: the buffer holds this iteration's batch only
        buffer.extend(batch.reshape(-1))
        sums = {"loss_objective": 0.0, "loss_critic": 0.0, "loss_entropy": 0.0, "kl_approx": 0.0}
        for _ in range(int(algo.minibatches) * int(algo.epochs)):
            sample = buffer.sample()
            loss_vals = masked_loss(sample) if smdp else loss_module(sample)
            loss = (
                loss_vals["loss_objective"] + loss_vals["loss_critic"] + loss_vals["loss_entropy"]
            )
            optimizer.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(loss_module.parameters(), algo.max_grad_norm)
            optimizer.step()
            for k in sums:
                if k in loss_vals.keys():  # noqa: SIM118 - a TensorDict or a dict
                    sums[k] += float(loss_vals[k].detach().mean())
        collector.update_policy_weights_()
        done = batch["next", "done"].reshape(-1)
        ep_reward = batch["next", GROUP, "episode_reward"].mean(-2).reshape(-1)[done]
        n_updates = int(algo.minibatches) * int(algo.epochs)
        metrics = {f"losses/{k}": v / n_updates for k, v in sums.items()}
        metrics["train/episode_reward"] = float(ep_reward.mean()) if ep_reward.numel() else math.nan
        t_updated = time.perf_counter()
        # frames per second of collection + update (as cleanrl's SPS), evaluation left out
        metrics["charts/SPS"] = batch.numel() / max(t_updated - t_iter, 1e-9)
        metrics["charts/collect_SPS"] = batch.numel() / max(t_collected - t_iter, 1e-9)
        metrics["charts/iteration"] = it
        metrics.update(collector_metrics(collector))
        if wrapper is not None:
            metrics["c2t/lambda"] = float(wrapper.lam)
            infos = batch["next", GROUP, "info"]
            for k in infos.keys():  # noqa: SIM118 - a TensorDict, not a dict
                if isinstance(k, str) and k.startswith("c2t"):
                    metrics[f"c2t/{k.split('/', 1)[-1]}_mean"] = float(infos[k].float().mean())
        last = it == int(exp.iterations) - 1
        if eval_due(exp, it):
            ev = evaluate_policy(policy, cfg, eval_seeds)
            metrics.update({f"eval/{k}": ev[k] for k in EVAL_KEYS if k in ev})
            final_eval = ev
        logger.log(metrics, frames)
        if (exp.checkpoint_every and (it + 1) % int(exp.checkpoint_every) == 0) or last:
            _save_checkpoint(
                ckpt_path,
                {
                    "policy": policy.state_dict(),
                    "critic": critic.state_dict(),
                    "optimizer": optimizer.state_dict(),
                    # on-policy the buffer is emptied every iteration: nothing to keep
                    "buffer": None if on_policy else buffer.state_dict(),
                    "wrapper": wrapper.state_dict() if wrapper is not None else None,
                    "rng": _rng_state(),
                    "iteration": it,
                    "frames": frames,
                    "config": OmegaConf.to_container(cfg, resolve=True),
                },
            )
        if progress is not None:
            progress.update(1)
            progress.set_postfix(att=f"{final_eval.get('att', math.nan):.1f}")
        t_iter = time.perf_counter()
    collector.shutdown()
    if progress is not None:
        progress.close()
    summary = {
        "eval": final_eval,
        "eval_last": last_evals_mean(logger.rows, exp),
        "eval_seeds": eval_seeds,
        "frames": frames,
        "wall_s": time.perf_counter() - t_start,
        "config": OmegaConf.to_container(cfg, resolve=True),
    }
    atomic_write_text(out_dir / "eval.json", json.dumps(summary, indent=2, default=float))
    atomic_write(out_dir / "policy.pt", lambda tmp: torch.save(policy.state_dict(), tmp))
    return TrainResult(out_dir, final_eval, logger.rows, policy, frames)


#: Config keys that do not alter training: a resumed run may change them freely.
RESUME_FREE_KEYS: tuple[str, ...] = (
    "experiment.iterations",
    "experiment.eval_every",
    "experiment.eval_last",
    "experiment.eval_seeds",
    "experiment.eval_scenarios",
    "experiment.checkpoint_every",
    "experiment.resume",
    "experiment.out_dir",
    "experiment.threads",
    "experiment.allow_config_change",
    "logger",
    "ray.address",
)


def _flat(tree: Any, prefix: str = "") -> dict[str, Any]:
    if isinstance(tree, dict):
        out: dict[str, Any] = {}
        for k, v in tree.items():
            out.update(_flat(v, f"{prefix}{k}."))
        return out
    return {prefix[:-1]: tree}


def config_changes(saved: dict, cfg: DictConfig) -> dict[str, tuple[Any, Any]]:
    """``{key: (saved value, new value)}`` for the keys (``algo.lr``, ...) that differ between a
    checkpoint's config and ``cfg``, leaving out :data:`RESUME_FREE_KEYS`."""
    old, new = _flat(saved), _flat(OmegaConf.to_container(cfg, resolve=True))
    free = RESUME_FREE_KEYS
    # a key added to the schema after the checkpoint was written, at its unset value (an
    # empty reward.scorers), changes nothing: older checkpoints still resume
    added = {k for k in set(new) - set(old) if new[k] in (None, [])}
    return {
        k: (old.get(k), new.get(k))
        for k in sorted((set(old) | set(new)) - added)
        if old.get(k) != new.get(k) and not any(k == f or k.startswith(f"{f}.") for f in free)
    }


def load_checkpoint(path: Path, cfg: DictConfig) -> dict:
    """Read a checkpoint to resume ``cfg`` from, refusing a broken file and a config change
    that alters training (unless ``experiment.allow_config_change=true``).

    Raises:
        RecipeError: No file, a truncated, empty or foreign file, or a changed config (the
            message names the keys, old and new values).
    """
    if not path.exists():
        raise RecipeError(f"experiment.resume=true but {path} does not exist")
    try:
        ckpt = torch.load(path, weights_only=False)
    except Exception as exc:  # torch raises anything from pickle/zip errors to EOFError
        raise RecipeError(
            f"{path}: not a readable checkpoint ({type(exc).__name__}: {exc}); delete it to "
            "start over, or point experiment.out_dir at another run"
        ) from None
    needed = ("policy", "critic", "optimizer", "iteration", "frames", "rng", "config")
    if not isinstance(ckpt, dict) or any(k not in ckpt for k in needed):
        raise RecipeError(f"{path}: not a C2T recipe checkpoint (it lacks {', '.join(needed)})")
    changed = config_changes(ckpt["config"], cfg)
    if changed and not cfg.experiment.allow_config_change:
        detail = "; ".join(f"{k}: {a!r} -> {b!r}" for k, (a, b) in list(changed.items())[:10])
        raise RecipeError(
            f"{path}: the config changed since the checkpoint in keys that alter training "
            f"({detail}); resume with the saved config, or set "
            "experiment.allow_config_change=true"
        )
    return ckpt


def _save_checkpoint(path: Path, state: dict) -> None:
    """Write atomically: a crash mid-write never leaves a broken checkpoint."""
    atomic_write(path, lambda tmp: torch.save(state, tmp))


# ----------------------------------------------------------------------------- entry point
register_configs()


def main() -> None:
    """``python -m recipes.mappo [overrides]`` (Hydra)."""
    import hydra

    @hydra.main(config_path="../conf", config_name="config", version_base="1.3")
    def _run(cfg: DictConfig) -> None:
        from hydra.core.hydra_config import HydraConfig

        out_dir = cfg.experiment.out_dir
        if out_dir == ".":
            out_dir = HydraConfig.get().runtime.output_dir
        result = train(cfg, out_dir)
        print(json.dumps({k: result.eval.get(k) for k in EVAL_KEYS}, indent=2))
        print(f"outputs: {result.out_dir}")

    _run()


if __name__ == "__main__":
    main()
