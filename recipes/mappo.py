"""MAPPO / IPPO for traffic-signal control with TorchRL, launched with Hydra.

One shared policy for all traffic lights (parameter sharing through ``MultiAgentMLP``), a critic
that sees all agents' observations (MAPPO, ``algo.centralised_critic=true``; the concatenated
observations are exactly the env's ``state()``) or only its own (IPPO), ``ClipPPOLoss`` with GAE.

Each iteration collects ``algo.sample_size`` env steps (rounded up to whole episodes in the
``fixed`` decision mode, so that every iteration starts from a fresh episode and a resumed run
replays exactly), adds them with their advantages to a replay buffer of the last
``algo.replay_buffer`` env steps, and makes ``algo.epochs`` x ``algo.minibatches`` Adam updates on
random minibatches of ``algo.batch_size`` env steps (paper section 5.3: LLMLight's PPO settings;
the paper does not give the number of passes: 8 learned much faster than 1 on grid_3x4). With
``reward=ext`` the external reward is z-scored by running statistics and clipped like the c2t
streams (``reward.normalize=false`` gives the raw reward).

Usage::

    python -m recipes.mappo env=jinan_1 reward=c2t reward.scorer=scorer.pt
    python -m recipes.mappo -m experiment.seed=0,1,2,3,4 algo=ippo

Outputs in the run directory: ``metrics.csv`` (or TensorBoard events), ``eval.json``,
``checkpoint.pt`` (resume with ``experiment.resume=true experiment.out_dir=<that dir>``).
"""

from __future__ import annotations

import csv
import json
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

from recipes.config import AlgoConfig, EnvConfig, RewardConfig, register_configs

GROUP = "tls"  # TorchRL groups agents tls_0..tls_{n-1} into one group "tls"
EVAL_KEYS = ("att", "aql", "awt", "ttc_p10", "ttc_p25", "harsh_brakes_per_km", "oscillation")

# torchrl says it was tested with pettingzoo 1.24.3; harmless with 1.27 (STACK.md)
warnings.filterwarnings("ignore", message="PettingZoo in TorchRL is tested", category=UserWarning)


class RecipeError(ValueError):
    """A config value the recipe cannot use (the message names the key)."""


# ----------------------------------------------------------------------------- building blocks
def make_parallel_env(env_cfg: EnvConfig | DictConfig, *, seed: int, scenario: str | None = None):
    """The C2T ``ParallelEnv`` described by ``env_cfg``."""
    import c2t_env

    return c2t_env.parallel_env(
        scenario or env_cfg.scenario,
        delta_time=env_cfg.delta_time,
        timing=env_cfg.timing,
        decision=env_cfg.decision,
        horizon=env_cfg.horizon,
        dt=env_cfg.dt,
        observation=env_cfg.observation,
        reward=env_cfg.reward,
        action_mode=env_cfg.action_mode,
        protocol=env_cfg.protocol,
        lane_change=env_cfg.lane_change,
        seed=seed,
    )


def make_reward_wrapper(par_env, reward_cfg: RewardConfig | DictConfig, total_frames: int):
    """Wrap ``par_env`` in the C2T reward (``reward.name=c2t``), or return it unchanged."""
    if reward_cfg.name == "ext":
        if not reward_cfg.normalize:
            return par_env, None
        from c2t_reward.wrapper import C2TReward

        # the external reward alone, z-scored by its running statistics and clipped: the same
        # scaling the c2t streams get, so that the comparison is about the reward's content
        wrapper = C2TReward(
            par_env,
            None,
            mask=None,
            kappa_unsafe=0.0,
            intrinsic=False,
            normalize=True,
            clip=reward_cfg.clip,
        )
        return wrapper, wrapper
    if reward_cfg.name != "c2t":
        raise RecipeError(f"reward.name must be 'ext' or 'c2t', got {reward_cfg.name!r}")
    if not reward_cfg.scorer:
        raise RecipeError("reward=c2t needs reward.scorer=<path of a scorer from c2t fit-scorer>")
    from c2t_reward.schedules import (
        ConstantSchedule,
        LinearWarmup,
        PerformanceGated,
        WarmupDecay,
    )
    from c2t_reward.scorer import Scorer
    from c2t_reward.wrapper import C2TReward, SafetyMask

    warmup = max(1, int(reward_cfg.warmup_frac * total_frames))
    lam = float(reward_cfg.lambda_max)
    schedules = {
        "constant": lambda: ConstantSchedule(lam),
        "warmup": lambda: LinearWarmup(lambda_max=lam, warmup=warmup),
        "warmup_decay": lambda: WarmupDecay(
            lambda_max=lam, warmup=warmup, decay=max(1, total_frames - warmup)
        ),
        "gated": lambda: PerformanceGated(lambda_max=lam, ramp=warmup),
    }
    if reward_cfg.schedule not in schedules:
        raise RecipeError(
            f"reward.schedule must be one of {', '.join(schedules)}, got {reward_cfg.schedule!r}"
        )
    scorer = Scorer.load(reward_cfg.scorer) if reward_cfg.use_intrinsic else None
    wrapper = C2TReward(
        par_env,
        scorer,
        mask=SafetyMask(ttc_min=reward_cfg.ttc_min, a_max=reward_cfg.a_max)
        if reward_cfg.use_mask
        else None,
        kappa_unsafe=reward_cfg.kappa_unsafe,
        schedule=schedules[reward_cfg.schedule](),
        normalize=reward_cfg.normalize,
        clip=reward_cfg.clip,
        intrinsic=bool(reward_cfg.use_intrinsic),
    )
    return wrapper, wrapper


def make_env(cfg: DictConfig, *, seed: int, total_frames: int = 1):
    """The TorchRL env: ``PettingZooWrapper(C2TReward(parallel_env(...)))`` + episode returns.

    Returns:
        ``(torchrl_env, reward_wrapper_or_None)``.
    """
    from torchrl.envs import RewardSum, TransformedEnv
    from torchrl.envs.libs.pettingzoo import PettingZooWrapper

    par = make_parallel_env(cfg.env, seed=seed)
    par, wrapper = make_reward_wrapper(par, cfg.reward, total_frames)
    base = PettingZooWrapper(
        par, categorical_actions=True, use_mask=False, return_state=True, seed=seed
    )
    if list(base.group_map) != [GROUP]:
        raise RecipeError(f"expected one agent group {GROUP!r}, got {list(base.group_map)}")
    env = TransformedEnv(
        base,
        RewardSum(in_keys=[base.reward_key], out_keys=[(GROUP, "episode_reward")]),
    )
    return env, wrapper


def make_policy(env, algo: AlgoConfig | DictConfig):
    """The shared stochastic policy: per-agent MLP (shared weights) -> Categorical."""
    from tensordict.nn import TensorDictModule
    from torch.distributions import Categorical
    from torchrl.modules import MultiAgentMLP, ProbabilisticActor

    obs_dim = env.observation_spec[GROUP, "observation"].shape[-1]
    n_agents = env.observation_spec[GROUP, "observation"].shape[-2]
    n_actions = int(env.full_action_spec[GROUP, "action"].space.n)
    net = MultiAgentMLP(
        n_agent_inputs=obs_dim,
        n_agent_outputs=n_actions,
        n_agents=n_agents,
        centralised=False,
        share_params=True,
        depth=algo.depth,
        num_cells=algo.hidden_size,
        activation_class=torch.nn.Tanh,
    )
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


def make_critic(env, algo: AlgoConfig | DictConfig):
    """The value function: centralised over all agents (MAPPO) or per agent (IPPO)."""
    from tensordict.nn import TensorDictModule
    from torchrl.modules import MultiAgentMLP

    obs_dim = env.observation_spec[GROUP, "observation"].shape[-1]
    n_agents = env.observation_spec[GROUP, "observation"].shape[-2]
    net = MultiAgentMLP(
        n_agent_inputs=obs_dim,
        n_agent_outputs=1,
        n_agents=n_agents,
        centralised=bool(algo.centralised_critic),
        share_params=True,
        depth=algo.depth,
        num_cells=algo.hidden_size,
        activation_class=torch.nn.Tanh,
    )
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
@torch.no_grad()
def evaluate_policy(policy, cfg: DictConfig, seeds, scenario: str | None = None) -> dict:
    """Deterministic (argmax) policy on fresh envs: mean network metrics over ``seeds``."""
    from tensordict import TensorDict
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    runs = []
    for seed in seeds:
        env = make_parallel_env(cfg.env, seed=seed, scenario=scenario)
        obs, _ = env.reset(seed=seed)
        agents = env.possible_agents
        while env.agents:
            x = torch.as_tensor(np.stack([obs[a] for a in agents]))[None]
            td = TensorDict({(GROUP, "observation"): x}, batch_size=[1])
            with set_exploration_type(ExplorationType.DETERMINISTIC):
                actions = policy(td)[GROUP, "action"][0].tolist()
            obs, _, _, _, _ = env.step(dict(zip(agents, actions, strict=True)))
        runs.append(env.episode_metrics())
    return _mean_metrics(runs)


def evaluate_controller(name: str, cfg: DictConfig, seeds, scenario: str | None = None) -> dict:
    """FixedTime / MaxPressure through the same env protocol as the policy (under the
    ``llmlight`` protocol, LLMLight's variants of them)."""
    from c2t_env.protocols import get_protocol

    runs = []
    for seed in seeds:
        env = make_parallel_env(cfg.env, seed=seed, scenario=scenario)
        env.reset(seed=seed)
        controller = get_protocol(cfg.env.protocol).controller(name)
        controller.reset(env.engine)
        agents = env.possible_agents
        while env.agents:
            due = env.acting
            phases = controller.act(env.engine, due)
            env.step({a: int(phases[k]) for k, a in enumerate(agents)})
        runs.append(env.episode_metrics())
    return _mean_metrics(runs)


def _mean_metrics(runs: list[dict]) -> dict:
    out = {}
    for key in runs[0]:
        values = [r[key] for r in runs]
        if all(isinstance(v, int | float) for v in values):
            out[key] = float(np.nanmean(values)) if not all(np.isnan(values)) else math.nan
    out["n_runs"] = len(runs)
    return out


# ----------------------------------------------------------------------------- logging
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
            with open(self._csv) as fh:
                self._rows = list(csv.DictReader(fh))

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


def train(cfg: DictConfig, out_dir: str | Path | None = None) -> TrainResult:
    """Train one seed as configured; returns the final evaluation and the history.

    Args:
        cfg: The composed config.
        out_dir: Output directory (default: ``experiment.out_dir``).
    """
    from torchrl.collectors import Collector
    from torchrl.data import LazyTensorStorage, RandomSampler, ReplayBuffer

    exp = cfg.experiment
    algo = cfg.algo
    torch.set_num_threads(int(exp.threads))
    out_dir = Path(out_dir if out_dir is not None else exp.out_dir).resolve()
    out_dir.mkdir(parents=True, exist_ok=True)
    seed_everything(int(exp.seed))

    per_episode = episode_steps(cfg.env)
    frames_per_batch = int(algo.sample_size)
    if per_episode:
        frames_per_batch = math.ceil(frames_per_batch / per_episode) * per_episode
    total_frames = frames_per_batch * int(exp.iterations)

    env, wrapper = make_env(cfg, seed=int(exp.seed), total_frames=total_frames)
    policy = make_policy(env, algo)
    critic = make_critic(env, algo)
    loss_module = make_loss(policy, critic, env, algo)
    optimizer = torch.optim.Adam(loss_module.parameters(), lr=algo.lr)
    buffer = ReplayBuffer(
        storage=LazyTensorStorage(max(int(algo.replay_buffer), frames_per_batch)),
        sampler=RandomSampler(),
        batch_size=int(algo.batch_size),
    )
    logger = MetricLogger(cfg.logger.name, out_dir, bool(exp.resume))
    ckpt_path = out_dir / "checkpoint.pt"
    start_iter = 0
    frames = 0
    if exp.resume:
        if not ckpt_path.exists():
            raise RecipeError(f"experiment.resume=true but {ckpt_path} does not exist")
        ckpt = torch.load(ckpt_path, weights_only=False)
        policy.load_state_dict(ckpt["policy"])
        critic.load_state_dict(ckpt["critic"])
        optimizer.load_state_dict(ckpt["optimizer"])
        buffer.load_state_dict(ckpt["buffer"])
        if wrapper is not None and ckpt.get("wrapper") is not None:
            wrapper.load_state_dict(ckpt["wrapper"])
        start_iter = int(ckpt["iteration"]) + 1
        frames = int(ckpt["frames"])

    if start_iter >= int(exp.iterations):
        final = (
            json.loads((out_dir / "eval.json").read_text())
            if (out_dir / "eval.json").exists()
            else {}
        )
        return TrainResult(out_dir, final, logger.rows, policy, frames)

    remaining = frames_per_batch * (int(exp.iterations) - start_iter)
    collector = Collector(
        env,
        policy,
        frames_per_batch=frames_per_batch,
        total_frames=remaining,
        reset_at_each_iter=True,
        auto_register_policy_transforms=False,
    )
    if exp.resume:
        _set_rng_state(ckpt["rng"])

    eval_seeds = list(exp.eval_seeds)
    final_eval: dict[str, Any] = {}
    progress = None
    if cfg.logger.progress:
        from tqdm import tqdm

        progress = tqdm(total=int(exp.iterations), initial=start_iter, desc="iterations", unit="it")
    t_start = time.perf_counter()
    for offset, batch in enumerate(collector):
        it = start_iter + offset
        t_iter = time.perf_counter()
        frames += batch.numel()
        if wrapper is not None:
            wrapper.set_progress(frames)
        with torch.no_grad():
            loss_module.value_estimator(
                batch,
                params=loss_module.critic_network_params,
                target_params=loss_module.target_critic_network_params,
            )
        buffer.extend(batch.reshape(-1))
        sums = {"loss_objective": 0.0, "loss_critic": 0.0, "loss_entropy": 0.0, "kl_approx": 0.0}
        for _ in range(int(algo.minibatches) * int(algo.epochs)):
            sample = buffer.sample()
            loss_vals = loss_module(sample)
            loss = (
                loss_vals["loss_objective"] + loss_vals["loss_critic"] + loss_vals["loss_entropy"]
            )
            optimizer.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(loss_module.parameters(), algo.max_grad_norm)
            optimizer.step()
            for k in sums:
                if k in loss_vals.keys():  # noqa: SIM118 - a TensorDict, not a dict
                    sums[k] += float(loss_vals[k].detach().mean())
        collector.update_policy_weights_()
        done = batch["next", "done"].reshape(-1)
        ep_reward = batch["next", GROUP, "episode_reward"].mean(-2).reshape(-1)[done]
        n_updates = int(algo.minibatches) * int(algo.epochs)
        metrics = {f"losses/{k}": v / n_updates for k, v in sums.items()}
        metrics["train/episode_reward"] = float(ep_reward.mean()) if ep_reward.numel() else math.nan
        metrics["charts/SPS"] = batch.numel() / max(time.perf_counter() - t_iter, 1e-9)
        metrics["charts/iteration"] = it
        if wrapper is not None:
            metrics["c2t/lambda"] = float(wrapper.lam)
            infos = batch["next", GROUP, "info"]
            for k in infos.keys():  # noqa: SIM118 - a TensorDict, not a dict
                if isinstance(k, str) and k.startswith("c2t"):
                    metrics[f"c2t/{k.split('/', 1)[-1]}_mean"] = float(infos[k].float().mean())
        last = it == int(exp.iterations) - 1
        if (exp.eval_every and (it + 1) % int(exp.eval_every) == 0) or last:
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
                    "buffer": buffer.state_dict(),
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
    collector.shutdown()
    if progress is not None:
        progress.close()
    summary = {
        "eval": final_eval,
        "eval_seeds": eval_seeds,
        "frames": frames,
        "wall_s": time.perf_counter() - t_start,
        "config": OmegaConf.to_container(cfg, resolve=True),
    }
    (out_dir / "eval.json").write_text(json.dumps(summary, indent=2, default=float))
    torch.save(policy.state_dict(), out_dir / "policy.pt")
    return TrainResult(out_dir, final_eval, logger.rows, policy, frames)


def _save_checkpoint(path: Path, state: dict) -> None:
    """Write atomically: a crash mid-write never leaves a broken checkpoint."""
    tmp = path.with_suffix(".pt.tmp")
    torch.save(state, tmp)
    os.replace(tmp, path)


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
