"""Structured configs of the recipes, registered in Hydra's ConfigStore.

Groups (each option also has a YAML file under ``conf/<group>/`` that names its schema):

* ``env``: the scenario and the env's timing, observation and reward (:class:`EnvConfig`);
* ``reward``: ``ext`` (the env reward only) or ``c2t`` and its ablations (:class:`RewardConfig`);
* ``algo``: ``mappo`` (centralised critic) or ``ippo`` (decentralised) (:class:`AlgoConfig`,
  ``python -m recipes.mappo``), or a DQN-family baseline, ``mplight``, ``presslight``,
  ``colight``, ``efficient_colight``, ``advanced_colight``, ``attendlight``
  (:class:`DQNAlgoConfig`, ``python -m recipes.dqn``);
* ``experiment``: seeds, budget, evaluation, checkpoints (:class:`ExperimentConfig`);
* ``logger``: ``csv`` or ``tensorboard`` (:class:`LoggerConfig`);
* ``ray`` (a node, not a group): the Ray cluster of ``algo.collector=ray`` (:class:`RayConfig`).

``-m`` sweeps run through the launcher of ``hydra/launcher`` (``conf/hydra/launcher/``: ``local``,
the joblib launcher and the default; ``slurm``; ``ray``).

Derived values (frames per batch rounded to whole episodes, minibatch counts) are computed in
code and never written back into the config.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from hydra.core.config_store import ConfigStore
from omegaconf import MISSING

from c2t_env.options import EnvOptions

#: The config folder (``conf/``) of the recipes.
CONF = Path(__file__).resolve().parents[1] / "conf"


@dataclass
class EnvConfig(EnvOptions):
    """The traffic env: the scenario, the env's options (:class:`~c2t_env.options.EnvOptions`,
    the same fields and defaults as ``c2t_env.parallel_env``) and the trainer's copies.

    The recipes choose two options other than the env's defaults, in :data:`RECIPE_ENV`."""

    scenario: str = "grid_3x4"  # built-in or dataset name (jinan_1, ...), see `c2t scenarios`
    # copies of the scenario stepped together by one kernel call (seeds seed, seed + 1, ...);
    # benchmarks/train_speed.py measured the default (both cores busy)
    num_envs: int = 8
    backend: str = "native"  # native: c2t_env's TorchRL env; pettingzoo: PettingZooWrapper path


#: The recipes' env options where they differ from the env's defaults, and why:
#: ``decision=fixed``: every agent acts every delta_time (ATT 317.0 vs 330.0 s for the
#: paper's phase-switch decisions on jinan_1, benchmarks/ppo_settings.py);
#: ``observation=phase_pressure`` (pressure_queue + per-phase pressure and queue) learns far
#: sooner than pressure_queue: on jinan_1, ATT 363 s vs 380 s after 12,000 frames.
RECIPE_ENV: dict[str, str] = {"decision": "fixed", "observation": "phase_pressure"}


def recipe_env() -> EnvConfig:
    """The recipes' env config: :class:`EnvConfig` with :data:`RECIPE_ENV`."""
    return EnvConfig(**RECIPE_ENV)


@dataclass
class RewardConfig:
    """How the TLC rewards are formed: the env's reward alone, or the C2T mix (paper eq. 7-8)."""

    name: str = "ext"  # ext: env reward only; c2t: external + intrinsic + safety streams
    scorer: str | None = None  # path of a trained scorer (c2t fit-scorer); required for c2t
    # scorer fusion (instead of `scorer`): r_phi = sum_i scorer_weights[i] * r_phi^i, fused
    # before the intrinsic stream's z-score (c2t_reward.shape.fusion); e.g. [source, target]
    scorers: list[str] = field(default_factory=list)
    scorer_weights: list[float] = field(default_factory=list)  # one per scorers (empty: 1/n)
    ttc_min: float = 1.5  # safety mask: TTC P10 threshold tau_ttc (s)
    a_max: float = 3.0  # safety mask: |a_near| threshold (m/s^2)
    use_mask: bool = True  # ablation switch: apply the safety mask
    use_intrinsic: bool = True  # ablation switch: add the intrinsic stream r_phi
    red_light: bool = True  # safety mask: a red-light risk makes the step unsafe
    harsh_brakes_max: float | None = None  # safety mask: most harsh-brake onsets (null: unused)
    kappa_unsafe: float = 1.0  # unsafe penalty kappa (weighted mix: in units of z(r_ext))
    # weighted: r = z(r_ext) + lambda * m * z(r_phi) - kappa * (1 - m) (lambda, kappa are
    # weights); paper_literal: the three streams z-scored one by one (eqs. mix_reward, zscore)
    mix: str = "weighted"
    lambda_after_norm: bool = False  # paper_literal only: lambda after the z-score
    schedule: str = "warmup"  # lambda(t): constant, warmup, warmup_decay, gated
    lambda_max: float = 1.0  # schedule's largest lambda
    warmup_frac: float = 0.2  # fraction of the frame budget to reach lambda_max
    # gated schedule: episodes per window of the return comparison (null: one iteration's)
    gate_window: int | None = None
    normalize: bool = True  # per-stream z-score normalisation (ext: z-score r_ext alone)
    clip: float | None = 5.0  # clip c of the (normalised) streams; null: no clip
    stats: str = "shared"  # normalisation statistics: shared by all agents, or per_agent
    epsilon: float = 1e-8  # epsilon of the z-score


@dataclass
class AlgoConfig:
    """PPO with parameter sharing (paper section 5.3, LLMLight's settings)."""

    name: str = "mappo"  # mappo or ippo
    centralised_critic: bool = True  # MAPPO: the critic sees all agents' observations
    lr: float = 1e-3  # Adam learning rate
    # transitions kept for minibatch sampling; 0: on-policy (Algorithm 3), the default since it
    # learned better on jinan_1 (benchmarks/ppo_settings.py: ATT 317.0 vs 323.9 s with 12,000)
    replay_buffer: int = 0
    sample_size: int = 3000  # env steps collected per iteration (rounded up to whole episodes)
    hidden_size: int = 20  # width of the policy and critic MLPs
    depth: int = 2  # hidden layers of the MLPs
    clip_epsilon: float = 0.2  # PPO clip
    batch_size: int = 128  # minibatch size
    minibatches: int = 16  # minibatch updates per pass over the buffer
    epochs: int = 8  # passes of `minibatches` updates per iteration (the paper leaves it open)
    entropy_coef: float = 1e-3  # entropy bonus
    gae_lambda: float = 0.95  # GAE lambda
    gamma: float = 0.99  # discount
    max_grad_norm: float = 1.0  # gradient clipping
    # env.decision=phase_switch: learn from each agent's decisions only, a semi-MDP (discount
    # per delta_time of the decision interval; recipes.smdp); false: every step a transition
    semi_mdp: bool = True
    # local: TorchRL's Collector over the learner's env; ray: ray.num_workers Ray actors, each
    # with its own batched env, the weights broadcast every iteration (recipes/collectors.py)
    collector: str = "local"


#: The ``algo`` options of :mod:`recipes.mappo` (the others are :class:`DQNAlgoConfig`'s).
PPO_ALGOS: tuple[str, ...] = ("mappo", "ippo")


@dataclass
class DQNAlgoConfig:
    """A DQN-family baseline (:mod:`recipes.dqn`) with its paper's state, reward and network.

    The defaults are the authors' shared settings (usail-hkust/LLMTSCS and
    LiangZhang1996/Advanced_XLight ``utils/config.py``, ``DIC_BASE_AGENT_CONF``); each
    ``conf/algo/<name>.yaml`` sets its own state, reward and network.
    """

    # mplight, presslight, colight, efficient_colight, advanced_colight or attendlight
    name: str = "colight"
    network: str = "colight"  # frap (MPLight), mlp (PressLight), colight, attendlight
    observation: str | None = None  # the paper's state (env observation name); null: env's
    env_reward: str | None = None  # the paper's reward (env reward name); null: env.reward
    reward_scale: float = 0.0125  # factor on the reward (authors: weight 0.25 / NORMAL_FACTOR 20)
    lr: float = 1e-3  # Adam learning rate (LEARNING_RATE)
    gamma: float = 0.8  # discount per decision (GAMMA)
    # env steps collected per iteration, rounded up to whole episodes (1: the authors' round,
    # one episode per env copy)
    sample_size: int = 1
    buffer_size: int = 12000  # env steps kept (MAX_MEMORY_LEN; each holds every agent's step)
    replay_sample: int = 3000  # env steps drawn from the buffer per iteration (SAMPLE_SIZE)
    batch_size: int = 20  # minibatch of the fit (BATCH_SIZE)
    epochs: int = 100  # passes over the sample per iteration, at most (EPOCHS)
    patience: int = 10  # stop the passes after this many without a better val loss (PATIENCE)
    validation_split: float = 0.3  # share of the sample held out for that loss (Keras' 0.3)
    # the target network is the online one of this many iterations ago (UPDATE_Q_BAR_FREQ)
    target_lag: int = 5
    double_dqn: bool = False  # double DQN targets (the authors: plain max over the target)
    loss: str = "l2"  # l2 (the authors' mean squared error) or smooth_l1
    eps_init: float = 0.8  # epsilon of the first iteration (EPSILON)
    eps_decay: float = 0.95  # epsilon factor per iteration (EPSILON_DECAY)
    eps_min: float = 0.2  # smallest epsilon (MIN_EPSILON)
    # per_agent: an epsilon draw per agent; joint: one draw per env copy and step for all its
    # agents (LLMTSCS's MPLight and CoLight family choose_action)
    exploration: str = "per_agent"
    hidden_size: int = 20  # width of the MLP / FRAP layers (D_DENSE)
    depth: int = 2  # hidden layers of the mlp network
    # colight: neighbours attended to, the agent itself included (TOP_K_ADJACENCY)
    top_k: int = 5
    heads: int = 5  # colight: attention heads (CNN_heads)
    max_grad_norm: float = 0.0  # gradient clipping (0: none, as the authors)


@dataclass
class ExperimentConfig:
    """Seeds, budget, evaluation and checkpoints."""

    seed: int = 0  # seeds python, numpy, torch, the env and the collector
    iterations: int = 20  # training iterations
    eval_every: int = 5  # evaluate every N iterations (and at the end)
    # also evaluate after each of the last N iterations; eval.json's eval_last holds their mean
    # (LLMTSCS reports its baselines' mean test result over the last 10 of 100 rounds)
    eval_last: int = 0
    eval_seeds: list[int] = field(default_factory=lambda: [0])  # env seeds of the evaluation
    eval_scenarios: list[str] = field(default_factory=list)  # extra scenarios (default: env's)
    checkpoint_every: int = 5  # write a checkpoint every N iterations (0: never)
    resume: bool = False  # continue from the last checkpoint in the output directory
    # resume even if the config changed in a key that alters training (the keys are named)
    allow_config_change: bool = False
    out_dir: str = "."  # where logs, checkpoints and eval.json go (Hydra's run dir by default)
    threads: int = 1  # torch CPU threads


@dataclass
class LoggerConfig:
    """Where metrics go."""

    name: str = "csv"  # csv (metrics.csv) or tensorboard
    progress: bool = True  # a progress bar over iterations


@dataclass
class RayConfig:
    """The Ray cluster of ``algo.collector=ray`` (recipes/collectors.py)."""

    address: str | None = None  # null: a local Ray for the run on 127.0.0.1; auto / host:port: join
    num_workers: int = 2  # collecting actors (each env.num_envs copies); frames split over them
    num_cpus: int | None = None  # CPUs of the local Ray (null: one per worker); unused with address
    cpus_per_worker: float = 1.0  # CPUs Ray reserves for each worker actor


@dataclass
class Config:
    """The full config of ``python -m recipes.mappo`` and ``python -m recipes.dqn``."""

    env: EnvConfig = field(default_factory=recipe_env)
    reward: RewardConfig = field(default_factory=RewardConfig)
    # the schema of the chosen option: AlgoConfig (mappo, ippo) or DQNAlgoConfig (the baselines)
    algo: Any = MISSING
    experiment: ExperimentConfig = field(default_factory=ExperimentConfig)
    logger: LoggerConfig = field(default_factory=LoggerConfig)
    ray: RayConfig = field(default_factory=RayConfig)


def register_configs() -> None:
    """Register the schemas (``base_<group>``) that the YAML options under ``conf/`` extend."""
    cs = ConfigStore.instance()
    cs.store(name="base_config", node=Config)
    cs.store(group="env", name="base_env", node=recipe_env())
    cs.store(group="reward", name="base_reward", node=RewardConfig)
    cs.store(group="algo", name="base_algo", node=AlgoConfig)
    cs.store(group="algo", name="base_dqn_algo", node=DQNAlgoConfig)
    cs.store(group="experiment", name="base_experiment", node=ExperimentConfig)
    cs.store(group="logger", name="base_logger", node=LoggerConfig)


def compose_config(overrides: list[str] | tuple[str, ...] = ()):
    """The recipe config (``conf/config.yaml``) with Hydra ``overrides``, outside a Hydra app."""
    from hydra import compose, initialize_config_dir

    register_configs()
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        cfg = compose(config_name="config", overrides=list(overrides))
    validate_config(cfg)
    return cfg


def validate_config(cfg) -> None:
    """Check the choices that the schema's types cannot (``env.decision``, ...).

    Raises:
        ConfigError: Naming the key (``env.decision must be one of ...``).
    """
    EnvOptions.of(cfg.env, prefix="env.")
    from recipes.collectors import collector_workers

    collector_workers(cfg)  # algo.collector and ray.num_workers
