"""The traffic env as a TorchRL ``EnvBase``: ``B`` copies of a scenario behind one tensordict.

:class:`TrafficTorchEnv` is the tensor face of :class:`~c2t_env.vector.VectorTrafficEnv`: one
kernel call steps every copy, and the arrays it returns become the tensors of the step (no
dictionary per agent, no spec look-up per step). Its keys are those TorchRL's
``PettingZooWrapper`` gives the PettingZoo env, so the same policy, loss and collector run on
both:

* ``("tls", "observation")`` ``float32[B, n, dim]`` and ``"state"`` ``float32[B, n * dim]``
  (all agents' observations, the centralised critic's input);
* ``("tls", "action")`` ``int64[B, n]`` (categorical: the green phase, or keep/switch);
* ``("tls", "reward")`` ``float32[B, n, 1]``: paid to the agents that act at the new time, 0
  for the others (as the PettingZoo env);
* ``done`` / ``terminated`` / ``truncated`` ``bool[B, 1]`` and their ``("tls", ...)`` copies
  ``bool[B, n, 1]``: a copy is truncated at the horizon; nothing terminates;
* ``("tls", "info", key)`` ``float32[B, n]``: the PettingZoo env's infos
  (:data:`~c2t_env.vector.INFO_KEYS`: ``acting`` is 1 where the agent acts at the new time)
  and, with a reward mix, its ``c2t/*`` columns.

A reward mix (``reward_mix=``) is any object with ``mix(r_ext, records, rows) -> float64[k,
11]``, ``blank_info(lam)``, ``lam`` and ``info_keys``, e.g.
:class:`c2t_reward.shape.wrapper.RewardMix`
(``c2t_env`` imports nothing from ``c2t_reward``): it gets the acting agents of all copies in one
call per step.

Partial resets follow TorchRL's ``"_reset"`` key (``bool[B, 1]``): a copy whose episode ended is
restarted with its seed (or the seeds given to :meth:`set_seed`), the others run on.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from c2t_env.errors import ConfigError
from c2t_env.vector import INFO_KEYS, VectorTrafficEnv

GROUP = "tls"  # the agent group, as PettingZooWrapper names C2T's agents tls_0, tls_1, ...


def _keeping_torch_threads(call, *args, **kwargs):
    """``call(*args, **kwargs)`` (the batched kernel's reset or step), then torch's CPU thread
    count put back: the kernel runs on numba's OpenMP layer, whose runtime torch shares, and
    each launch leaves it at numba's thread count (2 here) whatever ``torch.set_num_threads``
    said, so the policy and the learner between steps would run on that many threads."""
    threads = torch.get_num_threads()
    try:
        return call(*args, **kwargs)
    finally:
        torch.set_num_threads(threads)


class TrafficTorchEnv(EnvBase):
    """``B`` copies of the traffic env as one TorchRL env (``batch_size=[B]``).

    Args:
        scenario: As :class:`~c2t_env.vector.VectorTrafficEnv` (ignored when ``vector`` is given).
        num_envs: The number of copies ``B``.
        vector: A ready :class:`~c2t_env.vector.VectorTrafficEnv` to wrap.
        reward_mix: Mixes the acting agents' rewards (see the module doc), or ``None`` for the
            env's reward.
        device: The tensors' device (the simulation runs on the CPU).
        **options: :class:`~c2t_env.vector.VectorTrafficEnv` options (seeds, decision,
            observation, reward, ...).

    Raises:
        ConfigError: Options the vector env rejects, or agents with different numbers of
            actions (use ``action_mode='keep_switch'``).
    """

    batch_locked = True

    def __init__(
        self,
        scenario: Any = "grid_3x4",
        num_envs: int = 1,
        *,
        vector: VectorTrafficEnv | None = None,
        reward_mix: Any = None,
        device: str | torch.device = "cpu",
        **options: Any,
    ) -> None:
        vec = vector if vector is not None else VectorTrafficEnv(scenario, num_envs, **options)
        n_act = np.unique(vec.n_actions)
        if len(n_act) != 1:
            raise ConfigError(
                f"TrafficTorchEnv needs every agent to have the same number of actions, got "
                f"{sorted(n_act.tolist())} on {vec.scenario.name!r}: use action_mode='keep_switch'"
            )
        super().__init__(device=device, batch_size=torch.Size([vec.num_envs]))
        self.vector = vec
        self.reward_mix = reward_mix
        b, n = vec.num_envs, vec.n_agents
        mixed = tuple(reward_mix.info_keys) if reward_mix is not None else ()
        self._info_keys: tuple[str, ...] = (*INFO_KEYS, *mixed)
        obs = vec.observation.batch(vec.engines)
        dim = obs.shape[-1]
        self._agents = np.arange(n, dtype=np.int64)
        info_spec = Composite(
            {k: Unbounded((b, n), dtype=torch.float32) for k in self._info_keys}, shape=(b, n)
        )
        self.observation_spec = Composite(
            {
                GROUP: Composite(
                    {
                        "observation": Unbounded((b, n, dim), dtype=torch.float32),
                        "info": info_spec,
                    },
                    shape=(b, n),
                ),
                "state": Unbounded((b, n * dim), dtype=torch.float32),
            },
            shape=(b,),
        )
        self.action_spec = Composite(
            {
                GROUP: Composite(
                    {"action": Categorical(int(n_act[0]), shape=(b, n), dtype=torch.int64)},
                    shape=(b, n),
                )
            },
            shape=(b,),
        )
        self.reward_spec = Composite(
            {GROUP: Composite({"reward": Unbounded((b, n, 1), dtype=torch.float32)}, shape=(b, n))},
            shape=(b,),
        )
        flag = {
            key: Categorical(2, (b, 1), dtype=torch.bool)
            for key in ("done", "terminated", "truncated")
        }
        agent_flag = {
            key: Categorical(2, (b, n, 1), dtype=torch.bool)
            for key in ("done", "terminated", "truncated")
        }
        self.done_spec = Composite({**flag, GROUP: Composite(agent_flag, shape=(b, n))}, shape=(b,))
        self._seeds: list[int] | None = None
        self._blank = self._blank_table()

    # ------------------------------------------------------------------ helpers
    @property
    def num_envs(self) -> int:
        """The number of copies ``B``."""
        return self.vector.num_envs

    @property
    def n_agents(self) -> int:
        """Agents per copy."""
        return self.vector.n_agents

    def _blank_table(self) -> np.ndarray:
        """``float32[len(mix.info_keys)]``: the mix's infos of an agent that does not act."""
        if self.reward_mix is None:
            return np.zeros(0, dtype=np.float32)
        blank = self.reward_mix.blank_info(self.reward_mix.lam)
        return np.array([blank[k] for k in self.reward_mix.info_keys], dtype=np.float32)

    def _infos(self, mixed: np.ndarray | None = None, acting: np.ndarray | None = None):
        """``float32[B, n, n_info]``: the env's info columns, then the mix's (blank where an
        agent does not act, ``mixed`` rows where it does)."""
        env_info = self.vector.info_table()
        info = np.empty((*env_info.shape[:2], len(self._info_keys)), dtype=np.float32)
        k = env_info.shape[-1]
        info[..., :k] = env_info
        if self.reward_mix is not None:
            info[..., k:] = self._blank
            if mixed is not None:
                info[acting, k:] = mixed
        return info

    def _output(
        self,
        obs: np.ndarray,
        reward: np.ndarray | None,
        info: np.ndarray,
        truncated: np.ndarray,
    ) -> TensorDictBase:
        b, n = self.num_envs, self.n_agents
        trunc = torch.from_numpy(truncated.reshape(b, 1))
        agent_trunc = trunc[:, None, :].expand(b, n, 1)
        false = torch.zeros((b, 1), dtype=torch.bool)
        agent_false = false[:, None, :].expand(b, n, 1)
        obs_t = torch.from_numpy(obs)
        info_t = torch.from_numpy(info)
        agents = torch.Size([b, n])
        group: dict[str, Any] = {
            "observation": obs_t,
            "info": TensorDict(
                {k: info_t[..., j] for j, k in enumerate(self._info_keys)}, batch_size=agents
            ),
            "done": agent_trunc.clone(),
            "terminated": agent_false.clone(),
            "truncated": agent_trunc.clone(),
        }
        if reward is not None:
            group["reward"] = torch.from_numpy(reward.astype(np.float32)[..., None])
        return TensorDict(
            {
                GROUP: TensorDict(group, batch_size=agents),
                "state": obs_t.reshape(b, -1),
                "done": trunc.clone(),
                "terminated": false,
                "truncated": trunc,
            },
            batch_size=self.batch_size,
            device=self.device,
        )

    # ------------------------------------------------------------------ EnvBase
    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs: Any) -> TensorDictBase:
        mask = None
        if tensordict is not None and "_reset" in tensordict:
            mask = tensordict.get("_reset").reshape(self.num_envs).cpu().numpy()
        which = np.ones(self.num_envs, dtype=bool) if mask is None else mask
        seeds = None
        if self._seeds is not None:
            seeds = [self._seeds[b] for b in np.flatnonzero(which).tolist()]
        obs = _keeping_torch_threads(self.vector.reset, seeds=seeds, mask=which)
        self._blank = self._blank_table()
        return self._output(obs, None, self._infos(), np.zeros(self.num_envs, dtype=bool))

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        actions = tensordict.get((GROUP, "action")).cpu().numpy()
        out = _keeping_torch_threads(self.vector.step, actions)
        reward = out.reward
        mix = self.reward_mix
        if mix is None:
            return self._output(out.observation, reward, self._infos(), out.truncated)
        lam = mix.lam
        if self._blank[list(mix.info_keys).index("c2t/lambda")] != np.float32(lam):
            self._blank = self._blank_table()
        acting = out.acting
        table = None
        if acting.any():
            rows = np.broadcast_to(self._agents, acting.shape)[acting]
            table = mix.mix(reward[acting], self.vector.records()[acting], rows, lam)
            reward = np.zeros_like(reward)
            reward[acting] = table[:, -1]
        info = self._infos(table, acting)
        return self._output(out.observation, reward, info, out.truncated)

    def _set_seed(self, seed: int | None) -> None:
        """Seeds ``seed, seed + 1, ...`` for the copies' next resets (``None``: keep)."""
        if seed is None:
            self._seeds = None
        else:
            self._seeds = [int(seed) + b for b in range(self.num_envs)]

    def __repr__(self) -> str:
        return (
            f"TrafficTorchEnv({self.vector.scenario.name!r}, copies={self.num_envs}, "
            f"agents={self.n_agents})"
        )


__all__ = ["GROUP", "TrafficTorchEnv"]
