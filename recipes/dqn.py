"""The field's DQN-family baselines for traffic-signal control with TorchRL, launched with Hydra.

``algo=`` picks the baseline; each brings its paper's state (an env observation), reward (an env
reward), network and hyper-parameters (``conf/algo/<name>.yaml``, :class:`~recipes.config.
DQNAlgoConfig`):

* ``mplight`` (Chen et al. 2020, AAAI, "Toward A Thousand Lights"): FRAP's phase-competition
  network (:class:`FRAPQNet`) over per-movement pressure (``movement_pressure``), pressure
  reward, one network shared by all intersections;
* ``mplight_llmtscs``: MPLight with the state and reward of its authors' code, the run behind
  LLMLight's Table 2 (``movement_pressure_counts``, ``queue_pressure``; see below);
* ``presslight`` (Wei et al. 2019, KDD): an MLP Q-network (:class:`MLPQNet`) over the vehicles
  in three segments of every incoming lane, the outgoing lanes' vehicles and the phase
  (``lane_segments``), pressure reward;
* ``colight`` (Wei et al. 2019, CIKM): graph attention over the ``top_k`` nearest intersections,
  itself included (:class:`CoLightQNet`), over the phase and vehicles per incoming lane
  (``lane_counts``), queue reward;
* ``efficient_colight`` (Wu et al. 2021, "Efficient Pressure"): CoLight over the phase and the
  movements' efficient pressure (``efficient_pressure``), queue reward;
* ``advanced_colight`` (Zhang et al. 2022, ICML, "Expression might be enough"): CoLight over the
  advanced traffic state, efficient pressure and the running vehicles within the effective range
  (``advanced_state``), queue reward;
* ``attendlight`` (Oroojlooy et al. 2020, NeurIPS): attention over the lanes of each phase, then
  over the phases (:class:`AttendLightQNet`), over ``lane_segments``, pressure reward.

What follows the authors (their code: usail-hkust/LLMTSCS, the implementation behind LLMLight's
Table 2, and LiangZhang1996/Advanced_XLight; ``models/colight_agent.py``,
``models/mplight_agent.py``, ``models/attendlight_agent.py``, ``models/network_agent.py``,
``utils/config.py`` ``DIC_BASE_AGENT_CONF``, ``run_<model>.py``): an iteration is one of their
"rounds": one episode per env copy collected with epsilon-greedy exploration (epsilon
``eps_init * eps_decay ** iteration``, at least ``eps_min``), its transitions added to a buffer of
the last ``buffer_size`` steps, ``replay_sample`` of them drawn, their last
``validation_split`` held out, and up to ``epochs`` in-order passes of ``batch_size`` minibatches
(Adam, mean squared TD error), stopped after ``patience`` passes without a lower held-out loss
(Keras' ``EarlyStopping``); the target network is the online network of ``target_lag``
iterations before (their ``q_network_bar`` of round ``max(r - UPDATE_Q_BAR_FREQ, 0)``), the target
``r * reward_scale + gamma * max_a Q_target(s', a)`` (``NORMAL_FACTOR`` 20 and the reward weight
0.25 in ``reward_scale``; ``algo.double_dqn=true`` for double DQN). The loss is TorchRL's
``DQNLoss``.

Where this differs from the authors (each named in the code too):

* epsilon-greedy draws per agent (TorchRL's ``EGreedyModule``) by default; CoLight's and
  MPLight's code draws once per step for all intersections (``algo.exploration=joint``),
  AttendLight's and PressLight's per intersection;
* the loss is the TD error of the taken action; Keras' MSE over the target vector also averages
  the zero errors of the other actions (a constant factor, ``1 / n_actions``, on the gradient,
  which Adam's per-parameter normalisation cancels up to its epsilon; the early stopping compares
  losses of one scale either way);
* features are scaled by the lanes' jam capacity (:mod:`c2t_env.observations`), the authors feed
  raw vehicle counts; for MPLight, ``algo.observation=movement_pressure_counts`` is their state
  as their code computes it (the incoming lane's count minus the sum over the outgoing road's
  lanes, where ``movement_pressure`` takes per-lane means of both sides);
* MPLight's, PressLight's and AttendLight's ``pressure`` reward is the paper's eq. 1 (minus the
  vehicles on the incoming lanes less those on the outgoing lanes); LLMTSCS's ``pressure``
  reward is minus ``|stopped on the incoming lanes - stopped on the outgoing lanes|``
  (``algo.env_reward=queue_pressure``);
* ``attendlight`` learns by DQN, as LLMTSCS's ``AttendLightAgent`` does (and so the published
  AttendLight numbers of LLMLight); the paper trains the same network as a policy with
  REINFORCE and a baseline, which this recipe does not implement.

The env is ``env.num_envs`` copies of the scenario (:class:`c2t_env.torch_env.TrafficTorchEnv`),
every agent deciding every ``env.delta_time`` seconds (``env.decision=fixed``: a Q-learner needs
a transition per agent and step). ``env.protocol=llmlight`` gives LLMLight's timing (30 s
decisions with the 5 s yellow inside, lane changing), the one its published numbers use.
``reward=c2t`` trains on the C2T reward mixed from the env's reward
(:func:`recipes.mappo.make_env`).

Usage::

    python -m recipes.dqn algo=advanced_colight env=jinan_1 env.protocol=llmlight
    python -m recipes.dqn algo=mplight env=jinan_1 reward=c2t reward.scorer=scorer.pt

Outputs in the run directory as :mod:`recipes.mappo`'s: ``metrics.csv``, ``eval.json``,
``checkpoint.pt`` (resume with ``experiment.resume=true experiment.out_dir=<that dir>``),
``policy.pt`` (the Q-network).
"""

from __future__ import annotations

import collections
import functools
import json
import logging
import math
import time
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf

from recipes import mappo
from recipes.config import PPO_ALGOS, DQNAlgoConfig, register_configs
from recipes.mappo import (
    EVAL_KEYS,
    GROUP,
    MetricLogger,
    RecipeError,
    TrainResult,
    batch_frames,
    episode_ext_returns,
    evaluate_policy,
    load_checkpoint,
    seed_everything,
)

# DQNLoss warns that no target updater is attached: the target is set by hand each iteration
warnings.filterwarnings("ignore", message="No target network updater", category=UserWarning)

#: The Q-networks by ``algo.network``.
NETWORKS = ("mlp", "frap", "colight", "attendlight")


# ----------------------------------------------------------------------------- the env
def run_config(cfg: DictConfig) -> DictConfig:
    """``cfg`` with the algo's state and reward in ``env`` (``algo.observation`` and
    ``algo.env_reward`` win over ``env.observation`` and ``env.reward`` where set): the config
    the env, the evaluation and the baselines run under. ``cfg`` itself is left as composed.

    Raises:
        RecipeError: ``algo`` is not a DQN-family option, or the env does not decide every
            ``delta_time`` for every agent.
    """
    if cfg.algo.name in PPO_ALGOS or OmegaConf.get_type(cfg.algo) is not DQNAlgoConfig:
        raise RecipeError(
            f"algo={cfg.algo.name} is not a DQN-family baseline: run it with "
            "python -m recipes.mappo, or pick algo=mplight, mplight_llmtscs, presslight, "
            "colight, efficient_colight, advanced_colight or attendlight"
        )
    env = {}
    if cfg.algo.observation:
        env["observation"] = cfg.algo.observation
    if cfg.algo.env_reward:
        env["reward"] = cfg.algo.env_reward
    out = OmegaConf.merge(cfg, {"env": env})
    decision = out.env.decision or ("fixed" if out.env.protocol == "llmlight" else "phase_switch")
    if decision != "fixed":
        raise RecipeError(
            f"recipes.dqn needs env.decision=fixed (every agent acts every env.delta_time), got "
            f"{decision!r}"
        )
    if out.env.backend != "native":
        raise RecipeError(f"recipes.dqn runs on env.backend=native, got {out.env.backend!r}")
    return out


def make_env(cfg: DictConfig, *, seed: int, total_frames: int = 1):
    """The TorchRL env of :func:`recipes.mappo.make_env` under :func:`run_config`.

    Returns:
        ``(torchrl_env, reward_mix_or_None)``.
    """
    return mappo.make_env(run_config(cfg), seed=seed, total_frames=total_frames)


def _vector(env):
    """The :class:`~c2t_env.vector.VectorTrafficEnv` inside a TorchRL env of :func:`make_env`."""
    return env.base_env.vector


# ----------------------------------------------------------------------------- Q-networks
class MLPQNet(torch.nn.Module):
    """PressLight's Q-network: an MLP from each agent's observation to its Q-values (ReLU,
    shared weights: ``obs[..., n, d] -> q[..., n, n_actions]``)."""

    def __init__(self, obs_dim: int, n_actions: int, hidden: int, depth: int) -> None:
        super().__init__()
        from torchrl.modules import MLP

        self.mlp = MLP(
            in_features=obs_dim,
            out_features=n_actions,
            depth=depth,
            num_cells=hidden,
            activation_class=torch.nn.ReLU,
        )

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """``obs[..., n, d]`` -> Q-values ``[..., n, n_actions]``."""
        return self.mlp(obs)


class FRAPQNet(torch.nn.Module):
    """MPLight's Q-network: FRAP's phase competition (Zheng et al. 2019), shared by all agents.

    Per movement, its features (``Dense(4, sigmoid)``) and whether it is green now
    (``Embedding(2, 4)``, sigmoid) make a 16-wide ReLU embedding; a phase's demand is the sum over
    its own movements. For every ordered pair of phases ``(i, j)``, ``i != j``, the two demands
    (a 1x1 convolution to ``hidden`` channels) are multiplied by the embedding of whether the
    two phases share a movement (``Embedding(2, 4)`` then a 1x1 convolution); a further 1x1
    convolution and a linear one give a score, and ``Q_i`` is the sum of phase i's scores over
    its competitors ``j``. As LLMTSCS ``models/mplight_agent.py`` (``build_network``, ``relation``
    in ``models/network_agent.py``; D_DENSE is ``hidden``).

    Args:
        phase_slots: ``int64[n_agents, n_phases, k]``: movement slots of each phase, -1 padded
            (:class:`~c2t_env.observations.MovementObservation`).
        n_features: Features per movement.
        hidden: FRAP's D_DENSE.
    """

    def __init__(self, phase_slots: np.ndarray, n_features: int, hidden: int) -> None:
        super().__init__()
        slots = torch.as_tensor(phase_slots, dtype=torch.int64)
        n_agents, n_phases, _ = slots.shape
        if n_phases < 2:
            raise RecipeError("algo.network=frap needs at least 2 green phases per signal")
        n_moves = int(slots.max()) + 1
        self.n_phases = n_phases
        self.n_features = n_features
        valid = slots >= 0
        member = torch.zeros(n_agents, n_phases, n_moves)
        for a, p, k in torch.nonzero(valid).tolist():
            member[a, p, slots[a, p, k]] = 1.0
        pairs = [(i, j) for i in range(n_phases) for j in range(n_phases) if i != j]
        shares = torch.stack(
            [((member[:, i] * member[:, j]).sum(-1) > 0).long() for i, j in pairs], dim=-1
        )  # [n_agents, P * (P - 1)]
        self.register_buffer("slots", slots.clamp(min=0), persistent=False)
        self.register_buffer("valid", valid.float(), persistent=False)
        self.register_buffer("member", member, persistent=False)
        self.register_buffer("shares", shares, persistent=False)
        self.register_buffer("pair_i", torch.tensor([i for i, _ in pairs]), persistent=False)
        self.register_buffer("pair_j", torch.tensor([j for _, j in pairs]), persistent=False)
        self.n_moves = n_moves
        self.feature = torch.nn.Linear(n_features, 4)
        self.green = torch.nn.Embedding(2, 4)
        self.lane = torch.nn.Linear(8, 16)
        self.relation = torch.nn.Embedding(2, 4)
        self.pair_conv = torch.nn.Linear(32, hidden)
        self.relation_conv = torch.nn.Linear(4, hidden)
        self.combine = torch.nn.Linear(hidden, hidden)
        self.score = torch.nn.Linear(hidden, 1)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """``obs[..., n, d]`` (phase one-hot, changing flag, movement features) -> Q-values
        ``[..., n, n_phases]``."""
        p = self.n_phases
        phase = obs[..., :p]
        moves = obs[..., p + 1 :].unflatten(-1, (-1, self.n_features))[..., : self.n_moves, :]
        green_now = torch.einsum("...np,npm->...nm", phase, self.member)  # movement green now
        lead = moves.shape[:-3]
        idx = self.slots.expand(*lead, *self.slots.shape)  # [..., n, P, k]
        flat = idx.flatten(-2)  # [..., n, P*k]
        feats = torch.gather(moves, -2, flat.unsqueeze(-1).expand(*flat.shape, self.n_features))
        green = torch.gather(green_now, -1, flat).round().long()
        lane = torch.cat(
            [torch.sigmoid(self.feature(feats)), torch.sigmoid(self.green(green))], dim=-1
        )
        lane = torch.relu(self.lane(lane)).unflatten(-2, idx.shape[-2:])  # [..., n, P, k, 16]
        demand = (lane * self.valid.unsqueeze(-1)).sum(-2)  # [..., n, P, 16]
        pair = torch.cat([demand[..., self.pair_i, :], demand[..., self.pair_j, :]], dim=-1)
        rel = torch.relu(self.relation_conv(self.relation(self.shares)))  # [n, pairs, hidden]
        hidden = torch.relu(self.combine(torch.relu(self.pair_conv(pair)) * rel))
        scores = self.score(hidden).squeeze(-1)  # [..., n, pairs]
        q = torch.zeros(*scores.shape[:-1], p, dtype=scores.dtype, device=scores.device)
        return q.index_add(-1, self.pair_i, scores)


class CoLightQNet(torch.nn.Module):
    """CoLight's Q-network (Wei et al. 2019): each agent's observation embedded by a 2-layer
    ReLU MLP (32, 32), one multi-head graph-attention layer over its ``top_k`` nearest
    intersections (itself included), a ReLU layer, then the Q-values; weights shared by all
    agents. As LLMTSCS ``models/colight_agent.py`` (``MLP_layers [32, 32]``, ``CNN_layers
    [[32, 32]]``, 5 heads; ``MultiHeadsAttModel``: ReLU projections of the agent (query), its
    neighbours (keys) and again the neighbours (values), softmax over the neighbours, the
    heads averaged).

    Args:
        neighbours: ``int64[n_agents, k]``, each agent's attended intersections.
        obs_dim, n_actions: Sizes.
        hidden: Width of the embedding, of each head and of the output layer (32).
        heads: Attention heads (5).
    """

    def __init__(
        self, neighbours: np.ndarray, obs_dim: int, n_actions: int, hidden: int, heads: int
    ) -> None:
        super().__init__()
        self.register_buffer(
            "neighbours", torch.as_tensor(neighbours, dtype=torch.int64), persistent=False
        )
        self.heads = int(heads)
        self.hidden = int(hidden)
        self.embed = torch.nn.Sequential(
            torch.nn.Linear(obs_dim, hidden),
            torch.nn.ReLU(),
            torch.nn.Linear(hidden, hidden),
            torch.nn.ReLU(),
        )
        self.query = torch.nn.Linear(hidden, hidden * heads)
        self.key = torch.nn.Linear(hidden, hidden * heads)
        self.value = torch.nn.Linear(hidden, hidden * heads)
        self.out = torch.nn.Linear(hidden, hidden)
        self.q = torch.nn.Linear(hidden, n_actions)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """``obs[..., n, d]`` -> Q-values ``[..., n, n_actions]``."""
        h = self.embed(obs)  # [..., n, hidden]
        heads = (self.heads, self.hidden)
        n, k = self.neighbours.shape
        flat = self.neighbours.reshape(-1)
        q = torch.relu(self.query(h)).unflatten(-1, heads)  # [..., n, H, c]
        # keys and values projected once per agent, then gathered for each agent's neighbours
        # (the rows of projecting the gathered embeddings, k times fewer); the attention as
        # products and sums: einsum's batched matmuls of 1 x c by c x k are several times slower
        keys = torch.index_select(torch.relu(self.key(h)), -2, flat)
        values = torch.index_select(torch.relu(self.value(h)), -2, flat)
        keys = keys.unflatten(-2, (n, k)).unflatten(-1, heads)  # [..., n, k, H, c]
        values = values.unflatten(-2, (n, k)).unflatten(-1, heads)
        att = torch.softmax((q.unsqueeze(-3) * keys).sum(-1), dim=-2)  # [..., n, k, H]
        mixed = (att.unsqueeze(-1) * values).sum(-3).mean(-2)  # heads averaged: [..., n, c]
        return self.q(torch.relu(self.out(mixed)))


class AttendLightQNet(torch.nn.Module):
    """AttendLight's network (Oroojlooy et al. 2020), as LLMTSCS ``models/attendlight_agent.py``:
    each incoming lane's segment counts embedded (``Dense(32, relu)``); per phase, multi-head
    attention (4 heads of 8) from the mean of its lanes' embeddings over those lanes; then
    multi-head self-attention over the phases; two ReLU layers of 20 and one output per phase.

    Args:
        phase_lanes: ``int64[n_agents, n_phases, m]``: incoming-lane slots of each phase, -1
            padded (:class:`~c2t_env.observations.LaneSegments`).
        lane_offset: Index of the first lane feature in the observation.
        segments: Features per incoming lane.
        n_lanes: Incoming lane slots.
        hidden: Width of the lane and phase embeddings (32).
        heads: Attention heads (4).
        head_hidden: Width of the two output layers (20).
    """

    def __init__(
        self,
        phase_lanes: np.ndarray,
        lane_offset: int,
        segments: int,
        n_lanes: int,
        hidden: int = 32,
        heads: int = 4,
        head_hidden: int = 20,
    ) -> None:
        super().__init__()
        lanes = torch.as_tensor(phase_lanes, dtype=torch.int64)
        self.register_buffer("lanes", lanes.clamp(min=0), persistent=False)
        self.register_buffer("pad", lanes < 0, persistent=False)  # True where no lane
        self.lane_offset, self.segments, self.n_lanes = int(lane_offset), int(segments), n_lanes
        self.embed = torch.nn.Linear(segments, hidden)
        self.lane_attention = torch.nn.MultiheadAttention(hidden, heads, batch_first=True)
        self.phase_attention = torch.nn.MultiheadAttention(hidden, heads, batch_first=True)
        self.head = torch.nn.Sequential(
            torch.nn.Linear(hidden, head_hidden),
            torch.nn.ReLU(),
            torch.nn.Linear(head_hidden, head_hidden),
            torch.nn.ReLU(),
            torch.nn.Linear(head_hidden, 1),
        )

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """``obs[..., n, d]`` -> one value per phase ``[..., n, n_phases]``."""
        lo = self.lane_offset
        lane_feats = obs[..., lo : lo + self.segments * self.n_lanes].unflatten(
            -1, (self.n_lanes, self.segments)
        )
        emb = torch.relu(self.embed(lane_feats))  # [..., n, L, hidden]
        lead = emb.shape[:-3]
        n, p, m = self.lanes.shape
        idx = self.lanes.expand(*lead, n, p, m).flatten(-2)  # [..., n, P*m]
        per_phase = torch.gather(emb, -2, idx.unsqueeze(-1).expand(*idx.shape, emb.shape[-1]))
        per_phase = per_phase.unflatten(-2, (p, m)).reshape(-1, m, emb.shape[-1])
        pad = self.pad.expand(*lead, n, p, m).reshape(-1, m)
        keep = (~pad).unsqueeze(-1).float()
        query = (per_phase * keep).sum(-2, keepdim=True) / keep.sum(-2, keepdim=True).clamp(min=1)
        phase_feat, _ = self.lane_attention(query, per_phase, per_phase, key_padding_mask=pad)
        phase_feat = phase_feat.reshape(-1, p, emb.shape[-1])
        mixed, _ = self.phase_attention(phase_feat, phase_feat, phase_feat)
        return self.head(mixed).squeeze(-1).reshape(*lead, n, p)


def signal_neighbours(env, k: int) -> np.ndarray:
    """``int64[n_agents, min(k, n_agents)]``: each signal and its nearest other signals by the
    distance between intersection centres (the roadnet's points), nearest first, as CoLight's
    ``TOP_K_ADJACENCY`` (the agent itself first, at distance 0)."""
    engine = _vector(env).engines[0]
    xy = engine.network.intersection_xy[engine.signal_intersections]
    dist = np.linalg.norm(xy[:, None, :] - xy[None, :, :], axis=-1)
    np.fill_diagonal(dist, -1.0)  # the agent itself first, even where two centres coincide
    k = min(int(k), len(xy))
    return np.argsort(dist, axis=1, kind="stable")[:, :k]


def make_network(env, algo: DQNAlgoConfig | DictConfig) -> torch.nn.Module:
    """The algo's Q-network (``algo.network``) for the env's agents and observation.

    Raises:
        RecipeError: An unknown network, or an observation that lacks the structure the network
            reads (FRAP: a movement observation; AttendLight: ``lane_segments``).
    """
    from c2t_env.observations import OBSERVATIONS, LaneSegments, MovementObservation

    shape = env.observation_spec[GROUP, "observation"].shape
    obs_dim = int(shape[-1])
    n_actions = int(env.full_action_spec[GROUP, "action"].space.n)
    obs_fn = _vector(env).observation
    if algo.network == "mlp":
        return MLPQNet(obs_dim, n_actions, int(algo.hidden_size), int(algo.depth))
    if algo.network == "colight":
        neighbours = signal_neighbours(env, int(algo.top_k))
        return CoLightQNet(neighbours, obs_dim, n_actions, int(algo.hidden_size), int(algo.heads))
    if algo.network == "frap":
        if not isinstance(obs_fn, MovementObservation):
            movement = sorted(
                n for n, c in OBSERVATIONS.items() if issubclass(c, MovementObservation)
            )
            raise RecipeError(
                "algo.network=frap reads per-movement features: set algo.observation to one of "
                f"{', '.join(movement)} (got {obs_fn.name!r})"
            )
        return FRAPQNet(obs_fn.phase_slots, obs_fn.movement_features, int(algo.hidden_size))
    if algo.network == "attendlight":
        if not isinstance(obs_fn, LaneSegments):
            raise RecipeError(
                f"algo.network=attendlight reads lane segments: set "
                f"algo.observation=lane_segments (got {obs_fn.name!r})"
            )
        return AttendLightQNet(
            obs_fn.phase_lanes, obs_fn.max_phases + 1, obs_fn.segments, obs_fn.max_lanes
        )
    raise RecipeError(f"algo.network must be one of {', '.join(NETWORKS)}, got {algo.network!r}")


def make_qnet(env, algo: DQNAlgoConfig | DictConfig):
    """The greedy Q-value actor: the network's ``(tls, action_value)`` then the argmax action,
    ``(tls, action)``, and its value, ``(tls, chosen_action_value)``."""
    from tensordict.nn import TensorDictModule, TensorDictSequential
    from torchrl.modules import QValueModule

    net = TensorDictModule(
        make_network(env, algo),
        in_keys=[(GROUP, "observation")],
        out_keys=[(GROUP, "action_value")],
    )
    select = QValueModule(
        action_value_key=(GROUP, "action_value"),
        out_keys=[(GROUP, "action"), (GROUP, "action_value"), (GROUP, "chosen_action_value")],
        action_space="categorical",  # no spec: it would fix the batch shape of the collection
    )
    return TensorDictSequential(net, select)


EXPLORATIONS = ("per_agent", "joint")


@functools.cache
def _joint_egreedy():
    """TorchRL's ``EGreedyModule`` with one draw per env copy and step: with probability
    epsilon every agent of that copy takes a random action, else every one its greedy action
    (LLMTSCS ``models/mplight_agent.py`` and ``colight_agent.py`` ``choose_action``: one
    ``random.random()`` for all intersections)."""
    from torchrl.data import Composite
    from torchrl.envs.utils import ExplorationType, exploration_type
    from torchrl.modules import EGreedyModule

    class JointEGreedyModule(EGreedyModule):
        def forward(self, tensordict):
            if exploration_type() not in (ExplorationType.RANDOM, None):
                return tensordict
            group = tensordict.get(self.action_key[:-1])
            action = group.get(self.action_key[-1])  # [*copies, agents]
            spec = self.spec
            if isinstance(spec, Composite):
                spec = spec[self.action_key]
            explore = torch.rand(group.shape[:-1], device=self.eps.device) < self.eps
            rand = spec.rand(action.shape[: action.ndim - spec.ndim]).to(action.device)
            chosen = torch.where(explore[..., None].expand_as(action), rand, action)
            group.set(self.action_key[-1], chosen)
            return tensordict

    return JointEGreedyModule


def make_policy(qnet, env, algo: DQNAlgoConfig | DictConfig):
    """The exploring policy: ``qnet`` then epsilon-greedy, a draw per agent (TorchRL's
    ``EGreedyModule``) or, with ``algo.exploration=joint``, one per env copy for all its agents
    (:func:`_joint_egreedy`); its epsilon is set per iteration by :func:`epsilon`."""
    from tensordict.nn import TensorDictSequential
    from torchrl.modules import EGreedyModule

    kind = str(algo.exploration)
    if kind not in EXPLORATIONS:
        raise RecipeError(
            f"algo.exploration must be one of {', '.join(EXPLORATIONS)}, got {kind!r}"
        )
    module = EGreedyModule if kind == "per_agent" else _joint_egreedy()
    greedy = module(
        spec=env.full_action_spec[GROUP, "action"],
        eps_init=float(algo.eps_init),
        eps_end=float(algo.eps_min),
        annealing_num_steps=1,
        action_key=(GROUP, "action"),
    )
    return TensorDictSequential(qnet, greedy), greedy


def epsilon(algo: DQNAlgoConfig | DictConfig, iteration: int) -> float:
    """The authors' schedule: ``max(eps_init * eps_decay ** iteration, eps_min)``."""
    return max(float(algo.eps_init) * float(algo.eps_decay) ** iteration, float(algo.eps_min))


#: Where :func:`fit` stores ``max_a Q_target(s', a)`` of a sample, computed once per
#: iteration (the target network does not change during an iteration's passes).
TARGET_KEY = ("next", GROUP, "target_value")


@functools.cache
def _frozen_target_td0():
    """TorchRL's ``TD0Estimator`` that takes the bootstrap value from :data:`TARGET_KEY` when a
    batch carries it, instead of running the target network on every minibatch."""
    from torchrl.objectives.value import TD0Estimator

    class FrozenTargetTD0(TD0Estimator):
        def _next_value(self, tensordict, target_params, kwargs):
            value = tensordict.get(TARGET_KEY, None)
            if value is not None:
                return value
            return super()._next_value(tensordict, target_params, kwargs)

    return FrozenTargetTD0


def make_loss(qnet, env, algo: DQNAlgoConfig | DictConfig):
    """``DQNLoss`` over the agent group's keys with a delayed target network (one-step TD).

    Its value estimator is TD(0) that reads a precomputed target value (:data:`TARGET_KEY`,
    set by :func:`fit`) when the batch has one, as the authors' ``prepare_Xs_Y`` computes the
    targets once before Keras' ``fit``; without it the target network runs per minibatch.
    """
    from torchrl.objectives import DQNLoss

    if algo.loss not in ("l2", "smooth_l1"):
        raise RecipeError(f"algo.loss must be 'l2' or 'smooth_l1', got {algo.loss!r}")
    loss = DQNLoss(
        qnet,
        loss_function=str(algo.loss),
        delay_value=True,
        double_dqn=bool(algo.double_dqn),
        action_space="categorical",
    )
    loss.set_keys(
        reward=(GROUP, "reward"),
        action=(GROUP, "action"),
        done=(GROUP, "done"),
        terminated=(GROUP, "terminated"),
        action_value=(GROUP, "action_value"),
        value=(GROUP, "chosen_action_value"),
        priority=(GROUP, "td_error"),
    )
    estimator = _frozen_target_td0()(
        gamma=float(algo.gamma), value_network=loss.value_network, differentiable=True
    )
    keys = loss.tensor_keys
    estimator.set_keys(
        value=keys.value, reward=keys.reward, done=keys.done, terminated=keys.terminated
    )
    loss.make_value_estimator(estimator)
    return loss


def _with_targets(loss_module, sample):
    """``sample`` (keys the loss reads only) with :data:`TARGET_KEY`: the target network's
    ``max_a Q(s', a)`` in one forward pass. Double DQN's argmax moves with the online network
    during the passes, so it keeps the per-minibatch path (``sample`` returned as is)."""
    from torchrl.envs.utils import step_mdp

    if loss_module.double_dqn:
        return sample
    tk = loss_module.tensor_keys
    keys = [*loss_module.value_network.in_keys, tk.action]
    keys += [("next", *_nested(k)) for k in (tk.reward, tk.done, tk.terminated)]
    with torch.no_grad():
        step = step_mdp(sample, keep_other=False)
        with loss_module.target_value_network_params.to_module(
            loss_module.value_network, preserve_module_state=False
        ):
            loss_module.value_network(step)
        out = sample.select(*keys)
        out.set(TARGET_KEY, step.get(tk.value))
    return out


def _nested(key) -> tuple:
    return key if isinstance(key, tuple) else (key,)


# ----------------------------------------------------------------------------- training
def _check(algo: DictConfig) -> None:
    for key in ("replay_sample", "batch_size", "buffer_size", "target_lag"):
        if int(algo[key]) < 1:
            raise RecipeError(f"algo.{key} must be >= 1, got {algo[key]}")
    if int(algo.epochs) < 1 or int(algo.patience) < 0:
        raise RecipeError(
            f"algo.epochs must be >= 1 and algo.patience >= 0, got {algo.epochs}, {algo.patience}"
        )
    if not 0.0 <= float(algo.validation_split) < 1.0:
        raise RecipeError(f"algo.validation_split must be in [0, 1), got {algo.validation_split}")


def fit(
    loss_module,
    optimizer,
    buffer,
    algo: DictConfig,
    *,
    precompute_targets: bool = True,
    direct: bool = True,
) -> dict[str, float]:
    """One iteration's updates, as the authors' ``train_network``: ``replay_sample``
    transitions drawn without replacement, the last ``validation_split`` of them held out, up to
    ``epochs`` in-order passes of ``batch_size`` minibatches, stopped after ``patience`` passes
    without a lower held-out loss (0: all passes).

    ``precompute_targets`` computes the sample's TD targets once (the target network is fixed
    for the iteration; :func:`_with_targets`); ``False`` runs the target network on every
    minibatch, the slower path kept for comparison (``benchmarks/dqn_fit.py``). ``direct``
    (with precomputed targets and without double DQN) also computes the TD(0) targets once and
    each minibatch's loss from plain tensors (:func:`_td_loss`), the same operations as
    ``DQNLoss`` on the same tensors without its per-call TensorDict work: the same losses and
    weights bit for bit (``tests/recipes/test_dqn.py``); ``False`` calls the loss module on each
    minibatch.
    """
    n = len(buffer)
    take = min(int(algo.replay_sample), n)
    sample = buffer.storage[torch.randperm(n)[:take]]
    if precompute_targets:
        sample = _with_targets(loss_module, sample)
    n_val = int(take * float(algo.validation_split))
    n_train = take - n_val
    batch = min(int(algo.batch_size), max(n_train, 1))
    if direct and precompute_targets and _direct_loss_applies(loss_module, sample):
        return _fit_direct(loss_module, optimizer, sample, n_train, batch, algo)
    train, val = sample[:n_train], sample[n_train:]
    return _passes(
        loss_module,
        optimizer,
        algo,
        range(0, n_train, batch),
        lambda lo: loss_module(train[lo : lo + batch])["loss"],
        (lambda: loss_module(val.clone())["loss"]) if n_val else None,
    )


def _passes(loss_module, optimizer, algo, starts, minibatch_loss, held_out_loss) -> dict:
    """:func:`fit`'s passes: per pass, an update on the minibatch loss at each of ``starts``,
    then the held-out loss (None: no held-out part) for the early stop."""
    best, stale, passes, losses = math.inf, 0, 0, []
    for _ in range(int(algo.epochs)):
        passes += 1
        for lo in starts:
            loss = minibatch_loss(lo)
            optimizer.zero_grad()
            loss.backward()
            if float(algo.max_grad_norm) > 0:
                torch.nn.utils.clip_grad_norm_(loss_module.parameters(), float(algo.max_grad_norm))
            optimizer.step()
            losses.append(float(loss.detach()))
        if held_out_loss is None or int(algo.patience) == 0:
            continue
        with torch.no_grad():
            val_loss = float(held_out_loss())
        if val_loss < best:
            best, stale = val_loss, 0
        else:
            stale += 1
            if stale >= int(algo.patience):
                break
    return {
        "losses/loss": float(np.mean(losses)) if losses else math.nan,
        "losses/val_loss": best,
        "charts/passes": passes,
    }


def make_optimizer(loss_module, algo: DQNAlgoConfig | DictConfig, *, foreach: bool = True):
    """Adam over the online network's parameters at ``algo.lr``. ``foreach`` updates all the
    parameters in a few multi-tensor operations instead of a loop per parameter: the same
    arithmetic in the same order, so the same weights bit for bit (``tests/recipes/test_dqn.py``),
    and fewer operator calls for these small networks."""
    params = loss_module.value_network_params.values(True, True)
    return torch.optim.Adam(params, lr=float(algo.lr), foreach=foreach)


def _direct_loss_applies(loss_module, sample=None) -> bool:
    """Whether :func:`_fit_direct` computes what ``loss_module`` does (on ``sample``, where
    given): one-step targets from a fixed target network (no double DQN), rewards as they are,
    a mean over the batch, and no loss mask in the sample."""
    estimator = loss_module.value_estimator
    masked = sample is not None and any(
        key in sample.keys(True) for key in loss_module._loss_mask_keys()
    )
    return (
        not loss_module.double_dqn
        and not getattr(estimator, "average_rewards", False)
        and loss_module.reduction == "mean"
        and loss_module.action_space == "categorical"
        and not masked
    )


def _td_loss(net, loss_function: str, obs, action, target) -> torch.Tensor:
    """``DQNLoss``'s loss of a minibatch from plain tensors: the Q-value of the taken action
    against its TD target, ``loss_function``'s distance, the mean."""
    from torchrl.objectives.utils import _select_action_value, distance_loss

    pred = _select_action_value("categorical", action, net(obs))
    return distance_loss(pred, target, loss_function).mean()


def _fit_direct(loss_module, optimizer, sample, n_train: int, batch: int, algo) -> dict:
    """:func:`fit`'s passes with the TD(0) targets computed once for the whole sample (they
    depend on the rewards, the done flags and the fixed target values only) and each loss by
    :func:`_td_loss` on slices of the sample's tensors, inside one swap of the online
    parameters into the network (``DQNLoss`` swaps them in on every call)."""
    tk = loss_module.tensor_keys
    with torch.no_grad():
        target = loss_module.value_estimator.value_estimate(sample.clone(False)).squeeze(-1)
    obs = sample.get(loss_module.value_network.in_keys[0])
    action = sample.get(tk.action)
    parts = [(x[:n_train], x[n_train:]) for x in (obs, action, target)]
    (obs_t, obs_v), (act_t, act_v), (tgt_t, tgt_v) = parts
    net = loss_module.value_network[0].module  # the Q-network (make_qnet's first module)
    how = loss_module.loss_function
    with loss_module.value_network_params.to_module(
        loss_module.value_network, preserve_module_state=False
    ):
        return _passes(
            loss_module,
            optimizer,
            algo,
            range(0, n_train, batch),
            lambda lo: _td_loss(
                net, how, obs_t[lo : lo + batch], act_t[lo : lo + batch], tgt_t[lo : lo + batch]
            ),
            (lambda: _td_loss(net, how, obs_v, act_v, tgt_v)) if len(obs_v) else None,
        )


def train(cfg: DictConfig, out_dir: str | Path | None = None) -> TrainResult:
    """Train one seed of the baseline ``cfg.algo``; returns the final evaluation and history.

    Args:
        cfg: The composed config (an ``algo`` of :class:`~recipes.config.DQNAlgoConfig`).
        out_dir: Output directory (default: ``experiment.out_dir``).
    """
    from torchrl.collectors import Collector
    from torchrl.data import LazyTensorStorage, ReplayBuffer

    logging.getLogger("torchrl").setLevel(logging.WARNING)
    run_cfg = run_config(cfg)
    exp, algo = cfg.experiment, cfg.algo
    _check(algo)
    torch.set_num_threads(int(exp.threads))
    out_dir = Path(out_dir if out_dir is not None else exp.out_dir).resolve()
    out_dir.mkdir(parents=True, exist_ok=True)
    seed_everything(int(exp.seed))

    frames_per_batch = batch_frames(run_cfg)
    total_frames = frames_per_batch * int(exp.iterations)
    env, wrapper = make_env(cfg, seed=int(exp.seed), total_frames=total_frames)
    qnet = make_qnet(env, algo)
    policy, greedy = make_policy(qnet, env, algo)
    loss_module = make_loss(qnet, env, algo)
    optimizer = make_optimizer(loss_module, algo)
    buffer = ReplayBuffer(storage=LazyTensorStorage(int(algo.buffer_size)))
    # the online parameters at the start of the last target_lag iterations; the oldest is the
    # target (the authors' q_network_bar of round max(r - UPDATE_Q_BAR_FREQ, 0))
    lagged: collections.deque = collections.deque(maxlen=int(algo.target_lag))
    logger = MetricLogger(cfg.logger.name, out_dir, bool(exp.resume))
    ckpt_path = out_dir / "checkpoint.pt"
    start_iter, frames = 0, 0
    if exp.resume:
        ckpt = load_checkpoint(ckpt_path, cfg)
        try:
            qnet.load_state_dict(ckpt["policy"])
            optimizer.load_state_dict(ckpt["optimizer"])
            buffer.load_state_dict(ckpt["buffer"])
            lagged.extend(ckpt["target_lag"])
            if wrapper is not None and ckpt.get("wrapper") is not None:
                wrapper.load_state_dict(ckpt["wrapper"])
        except (RuntimeError, KeyError, ValueError) as exc:
            raise RecipeError(
                f"{ckpt_path}: does not fit this config's networks/buffers ({exc})"[:2000]
            ) from None
        for group in optimizer.param_groups:
            group["lr"] = float(algo.lr)
        start_iter, frames = int(ckpt["iteration"]) + 1, int(ckpt["frames"])
        logger.keep_until(frames)
    if start_iter >= int(exp.iterations):
        summary = out_dir / "eval.json"
        final = json.loads(summary.read_text()).get("eval", {}) if summary.exists() else {}
        return TrainResult(out_dir, final, logger.rows, qnet, frames)

    greedy.eps.fill_(epsilon(algo, start_iter))
    collector = Collector(
        env,
        policy,
        frames_per_batch=frames_per_batch,
        total_frames=frames_per_batch * (int(exp.iterations) - start_iter),
        reset_at_each_iter=True,
        auto_register_policy_transforms=False,
    )
    if exp.resume:
        mappo._set_rng_state(ckpt["rng"])
    eval_seeds = list(exp.eval_seeds)
    final_eval: dict[str, Any] = {}
    progress = None
    if cfg.logger.progress:
        from tqdm import tqdm

        progress = tqdm(
            total=int(exp.iterations),
            initial=start_iter,
            desc=f"{algo.name} rounds",
            unit="it",
            disable=None,  # a bar on a terminal only, never in a log file
        )
    t_start = t_iter = time.perf_counter()
    for offset, batch in enumerate(collector):
        it = start_iter + offset
        frames += batch.numel()
        if wrapper is not None:
            for ret in episode_ext_returns(batch):
                wrapper.report_return(ret)
            wrapper.set_progress(frames)
        done = batch["next", "done"].reshape(-1)
        ep_reward = batch["next", GROUP, "episode_reward"].mean(-2).reshape(-1)[done]
        # the authors' reward weight and NORMAL_FACTOR (the returns above are unscaled)
        batch["next", GROUP, "reward"] = batch["next", GROUP, "reward"] * float(algo.reward_scale)
        buffer.extend(batch.reshape(-1).exclude(("next", GROUP, "episode_reward")))
        lagged.append(loss_module.value_network_params.data.clone())
        loss_module.target_value_network_params.data.update_(lagged[0])
        metrics = fit(loss_module, optimizer, buffer, algo)
        metrics["charts/epsilon"] = float(greedy.eps)
        metrics["train/episode_reward"] = float(ep_reward.mean()) if ep_reward.numel() else math.nan
        metrics["charts/SPS"] = batch.numel() / max(time.perf_counter() - t_iter, 1e-9)
        metrics["charts/iteration"] = it
        if wrapper is not None:
            metrics["c2t/lambda"] = float(wrapper.lam)
        greedy.eps.fill_(epsilon(algo, it + 1))  # the next iteration's collection
        last = it == int(exp.iterations) - 1
        if mappo.eval_due(exp, it):
            ev = evaluate_policy(qnet, run_cfg, eval_seeds)
            # and LLMLight's travel time, the ATT its Table 2 reports for these baselines
            metrics.update({f"eval/{k}": ev[k] for k in (*EVAL_KEYS, "llm_att") if k in ev})
            final_eval = ev
        logger.log(metrics, frames)
        if (exp.checkpoint_every and (it + 1) % int(exp.checkpoint_every) == 0) or last:
            mappo._save_checkpoint(
                ckpt_path,
                {
                    "policy": qnet.state_dict(),
                    "critic": None,  # a Q-learner has none; the key keeps the checkpoint format
                    "target_lag": list(lagged),
                    "optimizer": optimizer.state_dict(),
                    "buffer": buffer.state_dict(),
                    "wrapper": wrapper.state_dict() if wrapper is not None else None,
                    "rng": mappo._rng_state(),
                    "iteration": it,
                    "frames": frames,
                    "config": OmegaConf.to_container(cfg, resolve=True),
                },
            )
        t_iter = time.perf_counter()
        if progress is not None:
            progress.update(1)
            progress.set_postfix(att=f"{final_eval.get('att', math.nan):.1f}")
    if progress is not None:
        progress.close()
    collector.shutdown()
    summary = {
        "eval": final_eval,
        "eval_last": mappo.last_evals_mean(logger.rows, exp),
        "eval_seeds": eval_seeds,
        "frames": frames,
        "wall_s": time.perf_counter() - t_start,
        "config": OmegaConf.to_container(cfg, resolve=True),
    }
    mappo.atomic_write_text(out_dir / "eval.json", json.dumps(summary, indent=2, default=float))
    mappo.atomic_write(out_dir / "policy.pt", lambda tmp: torch.save(qnet.state_dict(), tmp))
    return TrainResult(out_dir, final_eval, logger.rows, qnet, frames)


# ----------------------------------------------------------------------------- entry point
register_configs()


def main() -> None:
    """``python -m recipes.dqn algo=<baseline> [overrides]`` (Hydra)."""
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
