"""The DQN-family baselines (recipes.dqn): they compose, learn, resume and take the C2T reward."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from omegaconf import OmegaConf

from recipes.config import DQNAlgoConfig, compose_config
from recipes.dqn import (
    TARGET_KEY,
    CoLightQNet,
    FRAPQNet,
    _with_targets,
    make_env,
    make_loss,
    make_network,
    make_qnet,
    run_config,
    signal_neighbours,
    train,
)
from recipes.mappo import GROUP, RecipeError, evaluate_controller

ALGOS = (
    "mplight",
    "mplight_llmtscs",
    "presslight",
    "colight",
    "efficient_colight",
    "advanced_colight",
    "attendlight",
)

#: Two iterations of two 300 s copies, a few updates: enough to exercise every code path.
SMOKE = [
    "experiment=smoke",
    "env.horizon=300",
    "logger.progress=false",
    "env.num_envs=2",
    "algo.replay_sample=40",
    "algo.epochs=2",
]


def tiny_cfg(*overrides: str):
    """:data:`SMOKE` plus ``overrides``, composed."""
    return compose_config([*SMOKE, *overrides])


#: A budget in which each baseline beats Random on grid_3x4 (20 min episodes, fixed seed; the
#: authors' settings but a faster epsilon decay, a target one iteration old and fewer passes).
LEARN = [
    "experiment.eval_every=0",
    "experiment.checkpoint_every=0",
    "env.horizon=1200",
    "logger.progress=false",
    "env.num_envs=2",
    "algo.replay_sample=400",
    "algo.epochs=30",
    "algo.patience=0",
    "algo.eps_decay=0.3",
    "algo.target_lag=1",
]


@pytest.mark.parametrize("algo", ALGOS)
def test_every_baseline_composes_with_its_schema(algo):
    cfg = compose_config([f"algo={algo}"])
    assert OmegaConf.get_type(cfg.algo) is DQNAlgoConfig
    assert cfg.algo.name == algo
    run = run_config(cfg)
    assert run.env.observation == cfg.algo.observation != cfg.env.observation
    assert run.env.reward == cfg.algo.env_reward
    assert cfg.env.observation == "phase_pressure"  # the composed config is left as it was


def test_mappo_keeps_its_schema_and_refuses_dqn():
    from recipes.config import AlgoConfig

    assert OmegaConf.get_type(compose_config([]).algo) is AlgoConfig
    with pytest.raises(RecipeError, match=r"recipes\.mappo"):
        run_config(compose_config(["algo=mappo"]))
    with pytest.raises(Exception, match="top_k"):
        compose_config(["algo=colight", "algo.top_k=many"])


def test_bad_options_fail_clearly(tmp_path):
    with pytest.raises(RecipeError, match=r"env\.decision=fixed"):
        run_config(compose_config(["algo=colight", "env.decision=phase_switch"]))
    with pytest.raises(RecipeError, match=r"algo\.network=frap"):
        env, _ = make_env(compose_config(["algo=mplight", "algo.observation=lane_counts"]), seed=0)
        make_network(env, compose_config(["algo=mplight"]).algo)
    with pytest.raises(RecipeError, match=r"algo\.replay_sample"):
        train(tiny_cfg("algo=colight", "algo.replay_sample=0"), tmp_path)


def test_llmlight_protocol_gives_fixed_30s_decisions():
    run = run_config(compose_config(["algo=colight", "env.protocol=llmlight", "env.decision=null"]))
    assert run.env.decision is None  # the protocol's: fixed (checked by run_config)
    env, _ = make_env(compose_config(["algo=colight", "env.protocol=llmlight"]), seed=0)
    assert env.base_env.vector.settings.protocol.name == "llmlight"


def test_colight_neighbours_are_the_nearest_including_self():
    env, _ = make_env(compose_config(["algo=colight", "env.num_envs=1"]), seed=0)
    nbr = signal_neighbours(env, 5)
    assert nbr.shape == (12, 5)
    assert np.array_equal(nbr[:, 0], np.arange(12))
    engine = env.base_env.vector.engines[0]
    xy = engine.network.intersection_xy[engine.signal_intersections]
    d = np.linalg.norm(xy[:, None] - xy[None], axis=-1)
    for i in range(12):
        others = np.sort(d[i][np.arange(12) != i])
        np.testing.assert_allclose(np.sort(d[i, nbr[i, 1:]]), others[:4])


def test_colight_attends_only_to_its_neighbours():
    """Moving an intersection outside an agent's top-k leaves the agent's Q-values alone."""
    torch.manual_seed(0)
    nbr = np.array([[0, 1], [1, 0], [2, 1]])
    net = CoLightQNet(nbr, obs_dim=4, n_actions=3, hidden=8, heads=2)
    obs = torch.rand(1, 3, 4)
    moved = obs.clone()
    moved[0, 2] += 1.0
    q, q_moved = net(obs), net(moved)
    assert torch.equal(q[0, :2], q_moved[0, :2])
    assert not torch.equal(q[0, 2], q_moved[0, 2])


def test_colight_projects_each_neighbour_as_the_gathered_embedding():
    """Keys and values projected per agent then gathered equal projecting the gathered
    embeddings (CoLight's ``MultiHeadsAttModel`` order)."""
    torch.manual_seed(0)
    nbr = np.array([[0, 1, 2], [1, 0, 2], [2, 1, 0], [3, 2, 1]])
    net = CoLightQNet(nbr, obs_dim=5, n_actions=4, hidden=8, heads=2)
    obs = torch.rand(3, 4, 5)
    h = net.embed(obs)
    gathered = h[..., torch.as_tensor(nbr), :]
    q = torch.relu(net.query(h)).unflatten(-1, (2, 8))
    k = torch.relu(net.key(gathered)).unflatten(-1, (2, 8))
    v = torch.relu(net.value(gathered)).unflatten(-1, (2, 8))
    att = torch.softmax(torch.einsum("...nhc,...nkhc->...nhk", q, k), dim=-1)
    mixed = torch.einsum("...nhk,...nkhc->...nhc", att, v).mean(-2)
    torch.testing.assert_close(net(obs), net.q(torch.relu(net.out(mixed))))


@pytest.mark.parametrize("algo", ["mplight", "advanced_colight"])
def test_targets_computed_once_give_the_per_minibatch_loss(algo):
    """fit's one forward pass of the target network over the sample gives each minibatch the
    loss DQNLoss computes with the target network on that minibatch; double DQN keeps the
    per-minibatch path."""
    cfg = tiny_cfg(f"algo={algo}")
    env, _ = make_env(cfg, seed=0)
    qnet = make_qnet(env, cfg.algo)
    loss = make_loss(qnet, env, cfg.algo)
    with torch.no_grad():  # a target network unlike the online one
        for x in loss.target_value_network_params.values(True, True):
            if x.is_floating_point():
                x.add_(0.05 * torch.randn_like(x))
        sample = env.rollout(6, qnet).reshape(-1)
    fast = _with_targets(loss, sample)
    assert TARGET_KEY in fast.keys(True)
    for lo in (0, 4, 8):
        slow_loss = loss(sample[lo : lo + 4])["loss"]
        fast_loss = loss(fast[lo : lo + 4])["loss"]
        torch.testing.assert_close(fast_loss, slow_loss)
        assert float(slow_loss.detach()) > 0
    double = make_loss(qnet, env, OmegaConf.merge(cfg.algo, {"double_dqn": True}))
    assert _with_targets(double, sample) is sample


@pytest.mark.parametrize(
    "algo, extra",
    [
        ("mplight", ()),
        ("presslight", ("algo.loss=smooth_l1",)),
        ("advanced_colight", ("algo.max_grad_norm=0.5",)),
        ("attendlight", ()),
    ],
)
def test_direct_fit_is_the_loss_modules_bit_for_bit(algo, extra):
    """fit's direct path (targets once, each loss from plain tensors) with the recipe's
    multi-tensor Adam gives the very losses, passes and weights of calling DQNLoss on every
    minibatch with a loop-per-parameter Adam, early stop included; double DQN keeps the loss
    module's path."""
    import copy

    from torchrl.data import LazyTensorStorage, ReplayBuffer

    from recipes import dqn

    cfg = tiny_cfg(f"algo={algo}", *extra)
    env, _ = make_env(cfg, seed=0)
    qnet = make_qnet(env, cfg.algo)
    loss = make_loss(qnet, env, cfg.algo)
    assert dqn._direct_loss_applies(loss)
    with torch.no_grad():
        for x in loss.target_value_network_params.values(True, True):
            if x.is_floating_point():
                x.add_(0.05 * torch.randn_like(x))
        batch = env.rollout(30, qnet).reshape(-1)
    buffer = ReplayBuffer(storage=LazyTensorStorage(100))
    buffer.extend(batch.exclude(("next", GROUP, "episode_reward")))
    algo_cfg = OmegaConf.merge(
        cfg.algo, {"replay_sample": 30, "batch_size": 4, "epochs": 12, "patience": 2}
    )
    state = copy.deepcopy(loss.state_dict())
    start = {k: v.clone() for k, v in loss.value_network_params.items(True, True)}
    results = {}
    algo_cfg.lr = 0.01
    for direct in (False, True):  # the loss module and a loop-per-parameter Adam, or the recipe's
        loss.load_state_dict(state)
        optimizer = dqn.make_optimizer(loss, algo_cfg, foreach=direct)
        torch.manual_seed(3)
        metrics = dqn.fit(loss, optimizer, buffer, algo_cfg, direct=direct)
        weights = {k: v.clone() for k, v in loss.value_network_params.items(True, True)}
        results[direct] = metrics, weights
    (old, old_w), (new, new_w) = results[False], results[True]
    assert new == old and old["charts/passes"] > 1
    assert old_w.keys() == new_w.keys()
    for key in old_w:
        assert torch.equal(old_w[key], new_w[key]), key
    assert any(not torch.equal(old_w[k], v) for k, v in start.items())  # it learnt
    double = make_loss(qnet, env, OmegaConf.merge(cfg.algo, {"double_dqn": True}))
    assert not dqn._direct_loss_applies(double)


def test_frap_is_equivariant_to_phase_order():
    """FRAP scores a phase by its own movements: swapping two phases' movements swaps their Q."""
    torch.manual_seed(0)
    slots = np.array([[[0, 1], [2, 3], [4, 5], [6, 7]]])
    net = FRAPQNet(slots, n_features=1, hidden=8)
    phase = torch.tensor([1.0, 0, 0, 0, 0])
    moves = torch.rand(8)
    q = net(torch.cat([phase, moves])[None, None])
    swapped = moves.clone()
    swapped[[0, 1, 2, 3]] = moves[[2, 3, 0, 1]]
    q_sw = net(torch.cat([torch.tensor([0.0, 1, 0, 0, 0]), swapped])[None, None])
    torch.testing.assert_close(q_sw[0, 0, [1, 0, 2, 3]], q[0, 0])


@pytest.mark.parametrize("algo", ALGOS)
def test_smoke(tmp_path, algo):
    result = train(tiny_cfg(f"algo={algo}"), tmp_path)
    assert result.frames == 2 * 20
    row = result.history[-1]
    for key in ("losses/loss", "charts/epsilon", "charts/SPS", "eval/att"):
        assert key in row
    assert [r["charts/epsilon"] for r in result.history] == pytest.approx([0.8, 0.76])
    summary = json.loads((tmp_path / "eval.json").read_text())
    assert summary["eval"]["att"] > 0
    assert summary["eval_last"] is None  # experiment.eval_last=0


@pytest.fixture(scope="module")
def random_att():
    cfg = run_config(compose_config(["algo=colight", *LEARN]))
    return evaluate_controller("random", cfg, [0])["att"]


#: Iterations of :data:`LEARN` per baseline: the CoLight family, a 2-layer embedding before its
#: attention, learns slower and needs 8-9 here where the others pass after 4 (measured ATT with
#: this seed: MPLight 293.3, PressLight 288.6, AttendLight 286.7, CoLight 336.1, Efficient-CoLight
#: 320.7, Advanced-CoLight 309.5 s; Random 380.9 s).
ITERATIONS = {"colight": 9, "efficient_colight": 8, "advanced_colight": 8}


@pytest.mark.slow
@pytest.mark.parametrize("algo", ALGOS)
def test_each_baseline_beats_random(tmp_path, algo, random_att):
    iterations = ITERATIONS.get(algo, 4)
    cfg = compose_config([f"algo={algo}", *LEARN, f"experiment.iterations={iterations}"])
    result = train(cfg, tmp_path)
    assert result.eval["att"] < 0.95 * random_att, (result.eval["att"], random_att)


def test_updates_run_on_experiment_threads(tmp_path, monkeypatch):
    """The env's numba kernel leaves OpenMP (shared with torch) at its own thread count; every
    fit still runs on ``experiment.threads``."""
    import recipes.dqn as dqn

    seen, real_fit = [], dqn.fit

    def fit(*args, **kwargs):
        seen.append(torch.get_num_threads())
        return real_fit(*args, **kwargs)

    monkeypatch.setattr(dqn, "fit", fit)
    train(tiny_cfg("algo=mplight", "experiment.threads=1"), tmp_path)
    assert seen == [1, 1]


def test_resume_continues_like_an_uninterrupted_run(tmp_path):
    over = ("algo=advanced_colight", "algo.target_lag=1")
    train(tiny_cfg(*over), tmp_path / "full")
    part = tmp_path / "part"
    train(tiny_cfg(*over, "experiment.iterations=1"), part)
    train(tiny_cfg(*over, "experiment.resume=true"), part)
    a = torch.load(tmp_path / "full" / "policy.pt")
    b = torch.load(part / "policy.pt")
    assert a.keys() == b.keys()
    for key in a:
        assert torch.equal(a[key], b[key]), key
    ckpt = torch.load(part / "checkpoint.pt", weights_only=False)
    assert len(ckpt["target_lag"]) == 1 and ckpt["iteration"] == 1


@pytest.fixture(scope="module")
def c2t_scorer(tmp_path_factory):
    """The scorer the tiny pipeline fits (as tests/recipes/test_pipeline.py)."""
    from recipes.pipeline import run_pipeline

    out = tmp_path_factory.mktemp("pipeline")
    run_pipeline(out, budget="tiny", progress=False, log=lambda _: None)
    return next((out / "cache").glob("scorer-*/scorer.pt"))


@pytest.mark.parametrize("algo", ["mplight", "advanced_colight"])
def test_c2t_reward_with_the_dqn_learners(tmp_path, algo, c2t_scorer):
    result = train(tiny_cfg(f"algo={algo}", "reward=c2t", f"reward.scorer={c2t_scorer}"), tmp_path)
    row = result.history[-1]
    assert 0 < row["c2t/lambda"] <= 1
    assert result.eval["att"] > 0
    ckpt = torch.load(tmp_path / "checkpoint.pt", weights_only=False)
    assert ckpt["wrapper"] is not None


def test_reward_scale_moves_the_updates(tmp_path):
    a = train(tiny_cfg("algo=presslight"), tmp_path / "a")
    b = train(tiny_cfg("algo=presslight", "algo.reward_scale=1.0"), tmp_path / "b")
    assert a.history[-1]["losses/loss"] != b.history[-1]["losses/loss"]
    env, _ = make_env(tiny_cfg("algo=presslight"), seed=0)
    assert env.observation_spec[GROUP, "observation"].shape[-1] == 5 + 3 * 12 + 12


def test_evaluations_after_the_last_rounds_are_averaged_across_a_resume(tmp_path):
    """``experiment.eval_last``: an evaluation after each of the last N iterations and their
    mean in eval.json (LLMTSCS's reported figure); a resumed run counts the ones before it."""
    over = ("algo=advanced_colight", "algo.target_lag=1", "experiment.eval_every=0")
    last = ("experiment.iterations=3", "experiment.eval_last=2")
    full = train(tiny_cfg(*over, *last), tmp_path / "full")
    evaluated = [r for r in full.history if r.get("eval/att") is not None]
    assert [r["charts/iteration"] for r in evaluated] == [1, 2]
    summary = json.loads((tmp_path / "full" / "eval.json").read_text())["eval_last"]
    assert summary["iterations"] == [2, 3]
    assert summary["mean"]["att"] == pytest.approx(np.mean([r["eval/att"] for r in evaluated]))

    part = tmp_path / "part"
    train(tiny_cfg(*over, "experiment.iterations=2", "experiment.eval_last=2"), part)
    train(tiny_cfg(*over, *last, "experiment.resume=true"), part)
    resumed = json.loads((part / "eval.json").read_text())["eval_last"]
    assert resumed == summary


def test_eval_due_every_n_each_of_the_last_and_the_end():
    from omegaconf import OmegaConf

    from recipes.mappo import eval_due

    def due(**exp):
        cfg = OmegaConf.create({"iterations": 10, "eval_every": 4, "eval_last": 0, **exp})
        return [it + 1 for it in range(10) if eval_due(cfg, it)]

    assert due() == [4, 8, 10]
    assert due(eval_last=3) == [4, 8, 9, 10]
    assert due(eval_every=0) == [10]
    assert due(eval_every=0, eval_last=10) == list(range(1, 11))


@pytest.mark.parametrize("kind", ["per_agent", "joint"])
def test_exploration_draws_per_agent_or_once_per_copy(kind):
    """``algo.exploration=joint``: an env copy's agents all explore or all act greedily (the
    authors' MPLight and CoLight), ``per_agent``: each draws alone."""
    from tensordict.nn import TensorDictModule
    from torchrl.envs.utils import ExplorationType, set_exploration_type

    from recipes.dqn import make_policy

    cfg = tiny_cfg("algo=mplight", f"algo.exploration={kind}", "env.num_envs=2")
    env, _ = make_env(cfg, seed=0, total_frames=40)
    zeros = TensorDictModule(  # a greedy action 0 for every agent
        lambda obs: torch.zeros(obs.shape[:-1], dtype=torch.int64),
        in_keys=[(GROUP, "observation")],
        out_keys=[(GROUP, "action")],
    )
    policy, greedy = make_policy(zeros, env, cfg.algo)
    greedy.eps.fill_(0.5)
    torch.manual_seed(0)
    td = env.reset()
    all_greedy = sum(int((policy(td)[GROUP, "action"] == 0).all(-1).sum()) for _ in range(200))
    if kind == "joint":  # half the copies act greedily; an exploring one is all 0 w.p. 4^-12
        assert 150 < all_greedy < 250, all_greedy
    else:  # each of 12 agents keeps 0 with probability 5/8: (5/8)^12 = 0.4 % of copies
        assert all_greedy < 20, all_greedy
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        assert (policy(td)[GROUP, "action"] == 0).all()
    with pytest.raises(RecipeError, match=r"algo\.exploration must be one of"):
        make_policy(zeros, env, tiny_cfg("algo=mplight", "algo.exploration=nope").algo)
