"""Beyond one process: Hydra's joblib and submitit launchers, and Ray collection."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from tiny_config import TINY, tiny_cfg

from c2t_env.errors import C2TError
from recipes.config import CONF, register_configs

ROOT = Path(__file__).resolve().parents[2]


def _multirun(tmp_path: Path, *overrides: str) -> subprocess.CompletedProcess:
    """``python -m recipes.mappo -m`` with the tiny config, in the repository root."""
    cmd = [sys.executable, "-m", "recipes.mappo", "-m", *TINY, *overrides]
    cmd.append(f"hydra.sweep.dir={tmp_path}")
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return proc


def _runs(sweep: Path) -> dict[int, dict]:
    """``{seed: eval.json}`` of a sweep directory."""
    out = {}
    for path in sweep.glob("*/eval.json"):
        summary = json.loads(path.read_text())
        out[summary["config"]["experiment"]["seed"]] = summary
    return out


@pytest.mark.slow
def test_joblib_launcher_runs_two_seeds_at_once(tmp_path):
    proc = _multirun(
        tmp_path, "hydra/launcher=joblib", "hydra.launcher.n_jobs=2", "experiment.seed=0,1"
    )
    assert "Joblib.Parallel(n_jobs=2" in proc.stdout + proc.stderr
    runs = _runs(tmp_path)
    assert sorted(runs) == [0, 1]
    assert all(r["frames"] == 40 and r["eval"]["att"] > 0 for r in runs.values())
    # at once: each run had started (Hydra wrote its config) before the other one ended
    dirs = [p.parent for p in tmp_path.glob("*/eval.json")]
    started = [(d / ".hydra" / "config.yaml").stat().st_mtime for d in dirs]
    ended = [(d / "eval.json").stat().st_mtime for d in dirs]
    assert max(started) < min(ended)


def test_launcher_configs_compose():
    """conf/hydra/launcher/*: each composes with the recipe schema; local is the default."""
    from hydra import compose, initialize_config_dir

    register_configs()
    options = sorted(p.stem for p in (CONF / "hydra" / "launcher").glob("*.yaml"))
    assert options == ["local", "ray", "slurm"]
    targets = {}
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        default = compose(config_name="config", return_hydra_config=True)
        for name in options:
            cfg = compose(
                config_name="config", overrides=[f"hydra/launcher={name}"], return_hydra_config=True
            )
            targets[name] = cfg.hydra.launcher._target_
    assert default.hydra.launcher._target_ == targets["local"]
    assert targets["local"].endswith("JoblibLauncher")
    assert targets["slurm"].endswith("SlurmLauncher")
    assert targets["ray"].endswith("RayLauncher")


def test_slurm_config_writes_an_sbatch_file(tmp_path):
    """conf/hydra/launcher/slurm.yaml's values reach the sbatch file submitit writes for a
    100-run array (no cluster needed to write it)."""
    from hydra import compose, initialize_config_dir
    from omegaconf import OmegaConf
    from submitit.slurm.slurm import SlurmExecutor, _convert_mem, _make_sbatch_string

    register_configs()
    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        cfg = compose(
            config_name="config",
            overrides=["hydra/launcher=slurm", f"hydra.sweep.dir={tmp_path}"],
            return_hydra_config=True,
        )
    params = OmegaConf.to_container(cfg.hydra.launcher)
    for key in ("_target_", "submitit_folder", "max_num_timeout", "stderr_to_stdout"):
        params.pop(key)  # the executor's own settings, not sbatch flags
    params["name"] = "mappo"  # ${hydra.job.name}: set by Hydra when it runs the app
    # SlurmLauncher.launch hands these to SlurmExecutor.update_parameters, which renames the
    # generic keys (timeout_min -> time, ...); its constructor refuses to run without srun,
    # so the rename and the job file are asked of submitit's own functions directly
    rename = SlurmExecutor._equivalence_dict()
    sbatch = {rename.get(k, k): v for k, v in params.items()}
    sbatch["mem"] = _convert_mem(sbatch["mem"])
    text = _make_sbatch_string(
        command="python -u -m submitit.core._submit x", folder=tmp_path, map_count=100, **sbatch
    )
    for line in (
        "#SBATCH --time=240",
        "#SBATCH --cpus-per-task=4",
        "#SBATCH --mem=8GB",
        "#SBATCH --array=0-99%64",
        "#SBATCH --job-name=mappo",
        "source .venv/bin/activate",
    ):
        assert line in text, line


@pytest.mark.slow
def test_submitit_local_executor_runs_a_sweep(tmp_path):
    """The submitit launcher end to end with its local executor (the SLURM path without sbatch)."""
    _multirun(tmp_path, "hydra/launcher=submitit_local", "hydra.launcher.timeout_min=10")
    assert sorted(_runs(tmp_path)) == [0]
    assert list((tmp_path / ".submitit").glob("*/*_submitted.pkl"))


@pytest.mark.slow
def test_ray_collector_two_workers(tmp_path):
    """A 2-worker local Ray cluster on 127.0.0.1: frames of both workers, weights broadcast
    and acknowledged as the learner's version after every iteration."""
    pytest.importorskip("ray")
    from recipes.mappo import train

    result = train(tiny_cfg("algo.collector=ray", "ray.num_workers=2"), tmp_path)
    # per iteration: 2 workers x 2 copies x one 10-step episode (sample_size 20 rounded up)
    assert result.frames == 2 * 40
    rows = result.history
    assert [r["ray/policy_version"] for r in rows] == [1.0, 2.0]
    assert [r["ray/worker_version_min"] for r in rows] == [1.0, 2.0]
    assert [r["ray/worker_version_max"] for r in rows] == [1.0, 2.0]
    assert all(r["ray/workers"] == 2 for r in rows)
    summary = json.loads((tmp_path / "eval.json").read_text())
    assert summary["frames"] == 80 and summary["eval"]["att"] > 0
    import ray

    assert not ray.is_initialized()  # the run stopped the Ray it started


def test_bad_collector_options_fail_when_composed():
    with pytest.raises(C2TError, match=r"algo\.collector must be one of local, ray"):
        tiny_cfg("algo.collector=spark")
    with pytest.raises(C2TError, match=r"ray\.num_workers must be >= 1"):
        tiny_cfg("algo.collector=ray", "ray.num_workers=0")
