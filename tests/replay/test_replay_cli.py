"""``c2t replay`` as a plugin command: discovery through its entry point, record (controller and
policy checkpoint), export, and the errors a user can cause."""

from __future__ import annotations

import importlib.metadata
import re
import tomllib
from pathlib import Path

import pytest

from c2t_env.replay.format import ReplayReader
from recipes.replay import main as replay_main

ROOT = Path(__file__).resolve().parents[2]


def test_pyproject_declares_the_plugin():
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())
    plugins = project["project"]["entry-points"]["c2t.commands"]
    assert plugins["replay"] == "recipes.replay:register"
    assert "replay/static/*" in project["tool"]["setuptools"]["package-data"]["c2t_env"]


@pytest.fixture
def replay_plugin_installed(tmp_path, monkeypatch):
    """The ``replay`` entry point visible to ``importlib.metadata``: the installed metadata's
    where the package was installed from this tree, else a distribution that declares only it
    (what ``pip install -e .`` writes for it)."""
    names = {ep.name for ep in importlib.metadata.entry_points(group="c2t.commands")}
    if "replay" not in names:
        info = tmp_path / "c2t_replay_plugin-0.0.dist-info"
        info.mkdir()
        (info / "METADATA").write_text("Metadata-Version: 2.1\nName: c2t-replay-plugin\n")
        (info / "entry_points.txt").write_text("[c2t.commands]\nreplay = recipes.replay:register\n")
        monkeypatch.syspath_prepend(str(tmp_path))
        importlib.invalidate_caches()


def test_c2t_finds_the_replay_command(replay_plugin_installed, tmp_path, capsys):
    from c2t_env.cli import main

    assert main(["replay", "--help"]) == 0
    out = capsys.readouterr().out
    assert "record" in out and "serve" in out and "export" in out
    path = tmp_path / "mp.c2treplay"
    argv = ["replay", "record", "--scenario", "grid_3x4", "--controller", "maxpressure"]
    assert main([*argv, "--seconds", "30", "--out", str(path)]) == 0
    r = ReplayReader(path)
    assert r.complete and r.n_steps == 31 and r.header["run"]["controller"] == "maxpressure"
    assert main(["replay", "export", "--cityflow", str(path), "--out", str(tmp_path / "cf")]) == 0
    assert len((tmp_path / "cf" / "replayLogFile.txt").read_text().splitlines()) == 30


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["record", "--out", "x.c2treplay"], "give --controller NAME or --policy"),
        (
            ["record", "--controller", "nope", "--seconds", "10", "--out", "x.c2treplay"],
            "unknown controller 'nope'",
        ),
        (["record", "--policy", "missing.pt", "--out", "x.c2treplay"], "no checkpoint at"),
        (
            ["record", "--controller", "fixedtime", "--seconds", "10", "--out", "x.gif"],
            r"must end in \.c2treplay",
        ),
        (["serve", "missing.c2treplay"], "cannot read replay"),
        (["export", "--cityflow", "missing.c2treplay", "--out", "d"], "cannot read replay"),
    ],
)
def test_user_errors_exit_2_with_the_reason(argv, message, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert replay_main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ")
    assert re.search(message, err), err


def _checkpoint(path: Path) -> Path:
    """A recipe checkpoint of an untrained MAPPO policy (what ``recipes/mappo.py`` saves)."""
    import torch
    from omegaconf import OmegaConf

    from recipes.config import compose_config
    from recipes.mappo import make_env, make_policy

    cfg = compose_config(["experiment=smoke", "env.horizon=60", "env.num_envs=1"])
    env, mix = make_env(cfg, seed=0)
    policy = make_policy(env, cfg.algo)
    state = {
        "policy": policy.state_dict(),
        "wrapper": mix.state_dict() if mix is not None else None,
        "iteration": 0,
        "config": OmegaConf.to_container(cfg, resolve=True),
    }
    torch.save(state, path)
    return path


def test_record_a_policy_checkpoint_with_its_reward_streams(tmp_path, capsys):
    ckpt = _checkpoint(tmp_path / "checkpoint.pt")
    out = tmp_path / "policy.c2treplay"
    assert replay_main(["record", "--policy", str(ckpt), "--out", str(out)]) == 0
    assert "decisions" in capsys.readouterr().out
    r = ReplayReader(out)
    assert r.complete and r.n_steps == 61 and r.header["run"]["policy"] == str(ckpt)
    records = r.records()
    assert records and all(x["caption"].startswith("phase ") for x in records)
    for x in records:
        streams = x["streams"]
        assert {"c2t/r_ext", "c2t/r_ext_norm", "c2t/reward", "c2t/mask"} <= streams.keys()
        # the external reward alone, normalised (reward=ext): the reward is its z-score
        assert streams["c2t/reward"] == pytest.approx(streams["c2t/r_ext_norm"])
    assert len({x["streams"]["c2t/r_ext"] for x in records}) > 1
