"""The main job end to end on a tiny budget, its cache, and the c2t recipe runs it enables."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from tiny_config import tiny_cfg

from recipes.config import compose_config
from recipes.mappo import train
from recipes.pipeline import BUDGETS, PipelineError, StageLock, run_pipeline, scorer_stages


@pytest.fixture(scope="module")
def pipeline_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("pipeline")
    logs: list[str] = []
    results = run_pipeline(out, budget="tiny", progress=False, log=logs.append)
    return out, results, logs


@pytest.fixture(scope="module")
def scorer(pipeline_run) -> Path:
    """The scorer the tiny pipeline fitted (not one another test fits beside it)."""
    out, _, _ = pipeline_run
    return scorer_stages(out, budget="tiny", progress=False, log=lambda _: None).scorer_path


def test_pipeline_outputs(pipeline_run):
    out, results, logs = pipeline_run
    assert (out / "results.json").exists() and (out / "curves.png").stat().st_size > 1000
    on_disk = json.loads((out / "results.json").read_text())
    assert on_disk["table"].keys() == {"FixedTime", "MaxPressure", "MAPPO ext", "MAPPO c2t"}
    for row in on_disk["table"].values():
        assert row["att"] > 0 and row["aql"] >= 0
    assert results["records"] > 0 and results["labels"]["decisive"] > 10
    assert 0.0 <= results["scorer"]["val_accuracy"] <= 1.0
    assert sum("cached" in line for line in logs) == 0
    for reward in ("ext", "c2t"):  # the evaluation rows of the learning curves
        curve = on_disk["curves"][reward]
        assert curve and all(r["eval/att"] > 0 and r["frames"] > 0 for r in curve)
        assert curve[-1]["eval/att"] == pytest.approx(on_disk["table"][f"MAPPO {reward}"]["att"])


def test_rerun_is_served_from_the_cache(pipeline_run):
    out, first, _ = pipeline_run
    logs: list[str] = []
    again = run_pipeline(out, budget="tiny", progress=False, log=logs.append)
    assert sum("cached" in line for line in logs) == 6
    assert again["table"] == first["table"]
    stages = scorer_stages(out, budget="tiny", progress=False, log=lambda _: None)
    assert stages.computed == ()  # all three from the cache


def test_scorer_stages_say_which_stages_they_computed(pipeline_run, tmp_path):
    out, _, _ = pipeline_run
    # another scorer over the cached records and labels: only stage 3 runs
    stages = scorer_stages(
        out, budget="tiny", progress=False, log=lambda _: None, scorer_options={"lr": 3e-4}
    )
    assert stages.computed == ("scorer",)
    fresh = scorer_stages(tmp_path, budget="tiny", progress=False, log=lambda _: None)
    assert fresh.computed == ("collect", "label", "scorer")


def test_a_stage_another_process_is_computing_is_waited_for_not_redone(pipeline_run, tmp_path):
    """Two commands that need one new scorer share it: the later one waits on the stage's lock
    (a real flock, in another process) and takes what the holder finished, computing nothing."""
    import shutil
    import subprocess
    import sys

    out, _, _ = pipeline_run
    done = scorer_stages(out, budget="tiny", progress=False, log=lambda _: None)
    folders = [done.buffer_path.parent, done.labels_path.parent, done.scorer_path.parent]
    fresh = tmp_path / "fresh"
    code = (
        "from recipes.pipeline import scorer_stages; "
        f"s = scorer_stages({str(fresh)!r}, budget='tiny', progress=False); "
        "print('computed', list(s.computed), flush=True)"
    )
    with StageLock(fresh / "cache" / folders[0].name, "the test's collect", log=print):
        proc = subprocess.Popen(
            [sys.executable, "-u", "-c", code], stdout=subprocess.PIPE, text=True
        )
        lines = []
        while not lines or not lines[-1].startswith("[wait]"):
            line = proc.stdout.readline()
            assert line, f"the other process ended before it waited: {lines}"
            lines.append(line)
        assert "collect stage" in lines[-1] and not (fresh / "cache" / folders[0].name).exists()
        # meanwhile this process "finishes" the stages the other one needs
        for folder in folders:
            shutil.copytree(folder, fresh / "cache" / folder.name)
    rest, _ = proc.communicate(timeout=300)
    assert proc.returncode == 0, rest
    assert rest.strip().splitlines()[-1] == "computed []"  # none of collect, label, scorer
    assert "collecting records" not in rest and "[1/5] collect: cached" in rest
    assert sorted(p.name for p in (fresh / "cache").iterdir()) == sorted(
        [f.name for f in folders] + [f".{folders[0].name}.lock"]
    )


def test_other_code_collects_labels_and_fits_afresh(pipeline_run, tmp_path, monkeypatch):
    """A stage's key includes the source of the code that ran it: a cache filled by other code
    (the same package version) is not reused, and the pipeline's trainings rerun too."""
    import shutil

    import recipes.pipeline as pipeline

    out = tmp_path / "copy"
    shutil.copytree(pipeline_run[0], out)
    quiet = {"budget": "tiny", "progress": False, "log": lambda _: None}
    before = scorer_stages(out, **quiet)
    assert before.computed == ()
    monkeypatch.setattr(pipeline, "source_digest", lambda parts=pipeline.SOURCE_PARTS: "other")
    other = scorer_stages(out, **quiet)
    assert other.computed == ("collect", "label", "scorer")
    assert other.scorer_key != before.scorer_key
    logs: list[str] = []
    run_pipeline(out, budget="tiny", progress=False, log=logs.append)
    assert sum("cached" in line for line in logs) == 3  # stages 1-3 just made; both trainings ran
    assert not any("train" in line and "cached" in line for line in logs)


def test_the_source_digest_follows_the_files(tmp_path, monkeypatch):
    from recipes.pipeline import SOURCE_PARTS, source_digest

    package = tmp_path / "c2t_digest_probe"
    package.mkdir()
    (package / "__init__.py").write_text("X = 1\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    first = source_digest(("c2t_digest_probe",))
    assert source_digest(("c2t_digest_probe",)) == first
    (package / "notes.md").write_text("not source")  # only .py, .yaml and .txt count
    assert source_digest(("c2t_digest_probe",)) == first
    (package / "__init__.py").write_text("X = 2\n")
    assert source_digest(("c2t_digest_probe",)) != first
    assert source_digest(SOURCE_PARTS) != source_digest(("c2t_env",))


def test_judge_options_label_and_fit_afresh(pipeline_run, capsys):
    out, _, _ = pipeline_run
    quiet = {"budget": "tiny", "progress": False, "log": lambda _: None}
    gate = scorer_stages(out, judge_options={"ttc_threshold": 1.0}, **quiet)
    assert gate.computed == ("label", "scorer")  # the records are the default run's
    assert "ttc_threshold=1," in gate.judge_model_id
    assert gate.scorer_path != scorer_stages(out, **quiet).scorer_path
    again = scorer_stages(out, judge_options={"ttc_threshold": 1.0}, **quiet)
    assert again.computed == () and again.scorer_path == gate.scorer_path
    with pytest.raises(PipelineError, match=r"judge_options of the rubric judge: .*nope"):
        scorer_stages(out, judge_options={"nope": 1}, **quiet)
    from c2t_reward.prefer.judges.rubric import RubricError

    with pytest.raises(RubricError, match="ttc_threshold"):
        scorer_stages(out, judge_options={"ttc_threshold": -1.0}, **quiet)
    from recipes.pipeline import main

    assert main(["--out", str(out), "--budget", "tiny", "--judge-option", "nope"]) == 2
    assert "--judge-option: expected KEY=VALUE, got 'nope'" in capsys.readouterr().err


def test_reward_diagnostics_on_the_pipelines_files(pipeline_run, tmp_path):
    """benchmarks/reward_diagnostics.py: the labels re-judged by the rubric agree with the
    store's, and a checkpoint's episode is its training's final evaluation."""
    import sys

    sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "benchmarks"))
    import reward_diagnostics

    from c2t_reward.observe.buffer import ObservationBuffer

    out, results, _ = pipeline_run
    cache = out / "cache"
    # the default run's stages (other tests add label and scorer folders beside them)
    default = scorer_stages(out, budget="tiny", progress=False, log=lambda _: None)
    buffer, labels, scorer = default.buffer_path, default.labels_path, default.scorer_path
    ckpts = [next(cache.glob(f"train_{r}-*/checkpoint.pt")) for r in ("ext", "c2t")]
    path = tmp_path / "diag.json"
    argv = ["--buffer", str(buffer), "--labels", str(labels), "--scorer", str(scorer)]
    argv += ["--checkpoint", *map(str, ckpts), "--results", str(path), "--no-write"]
    assert reward_diagnostics.main(argv) == 0
    got = json.loads(path.read_text())["rows"][0]
    records = ObservationBuffer.load(buffer).records
    ttc = records["ttc_p10"]
    assert got["records"]["no_closing_pair"] == pytest.approx(np.isnan(ttc).mean())
    assert got["records"]["ttc_below"] == pytest.approx((ttc < 1.5).mean())
    from c2t_reward.distil.scorer import Scorer

    score = np.asarray(Scorer.load(scorer).score(records))
    assert got["records"]["r_phi"] == pytest.approx(score.mean())
    assert got["records"]["r_phi_p95"] == pytest.approx(np.quantile(score, 0.95))
    assert got["labels"]["decisive"] == results["labels"]["decisive"]
    assert got["labels"]["rubric_agrees"] == 1.0  # the rubric's own labels, same options
    assert 0.0 <= got["labels"]["gate_decided"] <= 1.0
    names = [row["run"] for row in got["policies"]]
    assert names[0] == "maxpressure" and names[1:] == [
        f"{c.parent.name} ({r})" for c, r in zip(ckpts, ("ext", "c2t"), strict=True)
    ]
    assert got["policies"][0]["att"] == pytest.approx(results["table"]["MaxPressure"]["att"])
    for row, reward in zip(got["policies"][1:], ("ext", "c2t"), strict=True):
        assert row["att"] == pytest.approx(results["table"][f"MAPPO {reward}"]["att"])
        assert np.isfinite(row["r_phi"]) and row["stopped_per_intersection"] >= 0.0
    # other rubric options re-judge the same labels: with the TTC gate at 0.01 s only red-light
    # risks still go through the gate, and some labels go the other way
    argv[argv.index("--results") + 1] = str(tmp_path / "off.json")
    off_argv = [*argv[:4], "--judge-option", "ttc_threshold=0.01", *argv[-3:]]
    assert reward_diagnostics.main(off_argv) == 0
    off = json.loads((tmp_path / "off.json").read_text())["rows"][0]["labels"]
    assert "ttc_threshold=0.01," in off["model_id"]
    assert off["gate_decided"] <= got["labels"]["gate_decided"] and off["rubric_agrees"] < 1.0
    # calibrated to itself at 2 s, the threshold keeps the share of closing-pair decisions
    # under it; another reference share moves it
    finite = np.asarray(records["ttc_p10"], dtype=np.float64)
    finite = finite[~np.isnan(finite)]
    share = (finite < 2.0).mean()
    cal = reward_diagnostics.calibrated_ttc(records, records, 2.0)
    assert cal["reference_share"] == pytest.approx(share)
    assert (finite < cal["ttc"]).mean() <= share < (finite <= cal["ttc"]).mean()
    assert cal["share"] == pytest.approx((finite < cal["ttc"]).mean())
    lower = reward_diagnostics.calibrated_ttc(records, records, float(finite.min()))
    assert lower["reference_share"] == 0.0 and lower["ttc"] == finite.min()
    cal_path = tmp_path / "cal.json"
    argv = ["--buffer", str(buffer), "--calibrate-to", str(buffer), "--ttc", "2"]
    assert reward_diagnostics.main([*argv, "--results", str(cal_path), "--no-write"]) == 0
    assert json.loads(cal_path.read_text())["rows"][0]["calibration"]["ttc"] == cal["ttc"]
    with pytest.raises(SystemExit, match="--calibrate-to needs --buffer"):
        reward_diagnostics.main(["--checkpoint", str(ckpts[0]), "--calibrate-to", str(buffer)])
    no_pair = records.copy()
    no_pair["ttc_p10"] = np.nan
    with pytest.raises(SystemExit, match="without one closing vehicle pair"):
        reward_diagnostics.calibrated_ttc(no_pair, records, 2.0)


def test_bad_budget_is_a_clear_error(tmp_path):
    with pytest.raises(PipelineError, match="--budget"):
        run_pipeline(tmp_path, budget="huge", progress=False, log=lambda _: None)
    assert set(BUDGETS) >= {"demo", "tiny"}


@pytest.mark.parametrize("algo", ["mappo", "ippo"])
def test_c2t_smoke_with_the_pipelines_scorer(scorer, tmp_path, algo):
    cfg = compose_config(
        [
            "experiment=smoke",
            "env.horizon=300",
            "algo.sample_size=20",
            "algo.batch_size=8",
            "algo.minibatches=2",
            "logger.progress=false",
            f"algo={algo}",
            "reward=c2t",
            f"reward.scorer={scorer}",
        ]
    )
    result = train(cfg, tmp_path)
    last = result.history[-1]
    assert last["c2t/lambda"] > 0
    assert any(k.startswith("c2t/") and k != "c2t/lambda" for k in last)
    assert result.eval["att"] > 0


def _c2t_cfg(scorer, *overrides: str):
    return tiny_cfg("reward=c2t", f"reward.scorer={scorer}", *overrides)


def test_ppo_batch_reward_is_the_mixed_reward(scorer):
    """What PPO's batch holds as the reward is the wrapper's c2t/reward of the same step."""
    from torchrl.collectors import Collector

    from recipes.mappo import GROUP, make_env, make_policy

    for backend, copies in (("native", 2), ("pettingzoo", 1)):
        cfg = _c2t_cfg(scorer, f"env.backend={backend}", f"env.num_envs={copies}")
        env, mix = make_env(cfg, seed=0, total_frames=100)
        mix.set_progress(100)  # lambda at its top, so the intrinsic term is in the reward
        collector = Collector(
            env,
            make_policy(env, cfg.algo),
            frames_per_batch=20,
            total_frames=20,
            auto_register_policy_transforms=False,
        )
        batch = next(iter(collector))
        collector.shutdown()
        reward = batch["next", GROUP, "reward"][..., 0]
        info = batch["next", GROUP, "info"]
        assert torch.equal(reward, info["c2t/reward"].to(reward.dtype)), backend
        assert (info["c2t/r_int_norm"] != 0).any(), backend
        total = info["c2t/r_ext_norm"] + info["c2t/r_int_norm"] + info["c2t/r_unsafe_norm"]
        torch.testing.assert_close(total.to(reward.dtype), reward, rtol=0, atol=1e-6)


@pytest.mark.parametrize(
    ("preset", "flags"),
    [
        ("c2t", {"intrinsic": True, "normalize": True, "clip": 5.0, "schedule": "LinearWarmup"}),
        ("c2t_no_intrinsic", {"intrinsic": False}),
        ("c2t_no_mask", {"mask": None}),
        ("c2t_no_norm", {"normalize": False, "clip": None}),
        ("c2t_const_lambda", {"schedule": "ConstantSchedule"}),
        ("c2t_literal", {"mix": "paper_literal"}),
    ],
)
def test_each_ablation_preset_sets_the_flags_it_names(scorer, preset, flags):
    from recipes.mappo import make_env

    cfg = compose_config(["env.horizon=300", f"reward={preset}", f"reward.scorer={scorer}"])
    _, mix = make_env(cfg, seed=0, total_frames=100)
    got = {
        "intrinsic": mix.intrinsic,
        "normalize": mix.normalize,
        "clip": mix.clip,
        "mask": mix.mask,
        "mix": mix.mix_mode,
        "schedule": type(mix.schedule).__name__,
    }
    for key, value in flags.items():
        assert got[key] == value, (preset, key)
    if preset != "c2t_no_mask":
        assert mix.mask is not None and mix.mask.ttc_min == cfg.reward.ttc_min


def test_gated_schedule_gets_the_episode_returns(scorer, tmp_path):
    from recipes.mappo import batch_frames, episode_steps

    cfg = _c2t_cfg(scorer, "reward.schedule=gated", "reward.gate_window=50", "env.horizon=120")
    result = train(cfg, tmp_path)
    state = torch.load(tmp_path / "checkpoint.pt", weights_only=False)["wrapper"]["schedule"]
    episodes = result.frames // episode_steps(cfg.env)  # every episode of every copy, reported
    assert episodes >= 4 and len(state["returns"]) == episodes
    assert all(np.isfinite(state["returns"])) and len(set(state["returns"])) > 1
    assert batch_frames(cfg) % episode_steps(cfg.env) == 0
