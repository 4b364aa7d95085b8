"""The TorchRL env: TorchRL's spec check, and the same tensors as PettingZooWrapper on the
PettingZoo env with the same seed and actions; partial resets of the copies that end."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import check_env_specs

import c2t_env
from c2t_env.errors import ConfigError
from c2t_env.torch_env import GROUP, TrafficTorchEnv

OPTIONS = {"horizon": 300.0, "observation": "phase_pressure", "reward": "pressure_delay"}


@pytest.mark.parametrize("decision", ["fixed", "phase_switch"])
def test_check_env_specs(decision):
    env = TrafficTorchEnv("grid_3x4", 3, decision=decision, **OPTIONS)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env_specs(env, seed=4)
    assert env.batch_size == torch.Size([3])
    assert env.full_action_spec[GROUP, "action"].shape == (3, 12)


def _pettingzoo_twin(seed, decision):
    from torchrl.envs.libs.pettingzoo import PettingZooWrapper

    warnings.filterwarnings("ignore", message="PettingZoo in TorchRL is tested")
    par = c2t_env.parallel_env("grid_3x4", seed=seed, decision=decision, **OPTIONS)
    return PettingZooWrapper(
        par, categorical_actions=True, use_mask=False, return_state=True, seed=seed
    )


@pytest.mark.parametrize("decision", ["fixed", "phase_switch"])
def test_same_tensors_as_pettingzoo_wrapper(decision):
    seeds = (3, 8)
    env = TrafficTorchEnv("grid_3x4", 2, seeds=seeds, decision=decision, **OPTIONS)
    twins = [_pettingzoo_twin(s, decision) for s in seeds]
    td = env.reset()
    tds = [t.reset() for t in twins]
    keys = [k for k in tds[0].keys(True, True) if k not in ("done", "terminated", "truncated")]
    assert set(keys) <= set(td.keys(True, True))
    rng = np.random.default_rng(0)
    for _ in range(200):
        for b, twin_td in enumerate(tds):
            for key in keys:
                assert torch.equal(td[b][key], twin_td[key].to(td[b][key].dtype)), key
        actions = torch.from_numpy(rng.integers(0, 4, size=(2, 12)))
        td.set((GROUP, "action"), actions)
        td = env.step(td)
        nxt = td["next"]
        tds = []
        for b, twin in enumerate(twins):
            out = twin.step(TensorDict({(GROUP, "action"): actions[b]}))["next"]
            for key in (*keys, (GROUP, "reward"), "done", (GROUP, "done")):
                assert torch.equal(nxt[b][key], out[key].to(nxt[b][key].dtype)), key
            tds.append(out)
        if nxt["done"].any():
            break
        td = nxt
    assert nxt["done"].any()  # the loop reached a horizon


def test_copies_that_end_are_reset_and_the_others_run_on():
    env = TrafficTorchEnv("grid_3x4", 3, seeds=(0, 1, 2), decision="phase_switch", **OPTIONS)
    first = env.reset()
    rng = np.random.default_rng(1)
    td = first
    ended_once = np.zeros(3, dtype=bool)
    for _ in range(400):
        td.set((GROUP, "action"), torch.from_numpy(rng.integers(0, 4, size=(3, 12))))
        step, td = env.step_and_maybe_reset(td)
        done = step["next", "done"].reshape(-1).numpy()
        for b in np.flatnonzero(done):  # restarted: the first observation of its episode
            assert torch.equal(td[b][GROUP, "observation"], first[b][GROUP, "observation"])
        live = ~done
        times = td[GROUP, "info", "time"][:, 0].numpy()
        assert (times[live] > 0).all()
        ended_once |= done
        if ended_once.all():
            break
    assert ended_once.all()


def test_set_seed_reseeds_the_copies():
    env = TrafficTorchEnv("grid_3x4", 2, decision="fixed", **OPTIONS)
    env.set_seed(10)
    env.reset()
    assert env.vector.batch.seeds == [10, 11]


def test_unequal_action_counts_are_refused():
    from c2t_env.vector import VectorTrafficEnv

    vec = VectorTrafficEnv("grid_3x4", 1, horizon=60.0)
    vec.n_actions = vec.n_actions.copy()
    vec.n_actions[0] = 2
    with pytest.raises(ConfigError, match="same number of actions"):
        TrafficTorchEnv(vector=vec)
