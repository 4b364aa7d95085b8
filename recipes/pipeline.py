"""The main job, end to end: collect -> captions -> pairs -> labels -> scorer -> MAPPO -> tables.

``c2t pipeline`` (and ``make demo``) runs, on one scenario (default: the embedded ``grid_3x4``):

1. **collect**: 1-hour episodes under Random, FixedTime and MaxPressure; every decision point's
   intersection record and its caption go into an observation buffer;
2. **label**: caption pairs sampled by congestion contrast, safety contrast and short time shifts,
   labelled in both orders by the judge (default: the deterministic rubric) through the SQLite
   label store; decisive labels with template-frequency weights;
3. **scorer**: a Bradley-Terry scorer r_phi (caption tokens + numerics) fit on the labels;
4. **train**: MAPPO with the external reward only (``ext``) and with the C2T mix (``c2t``);
5. **evaluate**: both policies beside FixedTime and MaxPressure on the same env protocol.

It prints the comparison table, writes ``results.json`` and ``curves.png`` (eval ATT and TTC P10
versus frames for both rewards) into the output folder and says where they went. Every stage is
cached under ``<out>/cache/`` by a hash of its inputs (and of the stages before it), the source
of the code that runs them included (:func:`source_digest`), so a rerun skips work already done,
a killed run resumes at the stage it was in, and a stage built by other code is never reused.
Two runs at once that need the same stage share it: one computes it under its lock
(:class:`StageLock`), the other waits, then takes it from the cache.
"""

from __future__ import annotations

import argparse
import contextlib
import hashlib
import json
import math
import shutil
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from c2t_env.errors import C2TError
from c2t_env.files import atomic_write, atomic_write_text

# recipes.config (Hydra) and recipes.mappo (torch) are imported where they are used, so that
# registering the `c2t pipeline` command costs the `c2t` CLI nothing


@dataclass(frozen=True)
class Budget:
    """How much work each stage does."""

    seconds: float  # episode length (s) for collection, training and evaluation
    collect_controllers: tuple[str, ...]  # one collection episode per controller
    n_pairs: int  # caption pairs to label
    scorer_epochs: int  # most scorer epochs (early stopping may end sooner)
    iterations: int  # PPO iterations per reward
    sample_size: int  # frames per iteration (rounded up to whole episodes of all copies)
    eval_every: int  # evaluate the policy every N iterations (learning curve)
    eval_seeds: tuple[int, ...]  # env seeds of the evaluations


BUDGETS: dict[str, Budget] = {
    # make demo: 61,440 frames per reward (16 iterations of 8 copies x 4 episodes), about
    # 9 minutes in all on 2 cores for grid_3x4
    "demo": Budget(3600.0, ("random", "fixedtime", "maxpressure"), 2000, 40, 16, 3840, 4, (0,)),
    # the CI test of the whole pipeline
    "tiny": Budget(300.0, ("random", "maxpressure"), 200, 5, 2, 20, 1, (0,)),
    # the paper tables' run on 2 cores: 153,600 frames, about 4 min per reward on jinan_1
    "table": Budget(3600.0, ("random", "fixedtime", "maxpressure"), 4000, 60, 40, 3840, 5, (0,)),
    # a longer run (384,000 frames, about 10 min per reward on grid_3x4)
    "full": Budget(3600.0, ("random", "fixedtime", "maxpressure"), 6000, 60, 100, 3840, 10, (0,)),
}


class PipelineError(C2TError, ValueError):
    """A pipeline option that cannot be used (the message names it)."""


def _digest(*parts: Any) -> str:
    blob = json.dumps(parts, sort_keys=True, default=str).encode()
    return hashlib.sha256(blob).hexdigest()[:16]


#: The folders whose source a stage's key includes (:func:`source_digest`).
SOURCE_PARTS = ("c2t_env", "c2t_reward", "recipes", "conf")


def source_digest(parts: tuple[str, ...] = SOURCE_PARTS) -> str:
    """A hash of the source files (``.py``, ``.yaml``, ``.txt``) of the given folders as this
    process runs them (the packages' own folders, ``conf`` beside ``recipes``): the code
    revision of a cached stage. The package version alone stays the same across commits, so
    without this a cache filled by older code (records, labels, a scorer, a training) would be
    reused under the same key; with it a code change re-derives them."""
    import importlib

    h = hashlib.sha256()
    for part in parts:
        if part == "conf":
            from recipes.config import CONF

            folder = CONF
        else:
            folder = Path(importlib.import_module(part).__file__).resolve().parent
        for path in sorted(folder.rglob("*")):
            if path.suffix in (".py", ".yaml", ".txt") and "__pycache__" not in path.parts:
                h.update((part + "/" + path.relative_to(folder).as_posix()).encode())
                h.update(path.read_bytes())
    return h.hexdigest()[:16]


class StageLock:
    """An exclusive lock on one cached stage, across processes on this machine.

    Held while the stage is computed, as ``.<folder>.lock`` beside the stage's folder (hidden:
    no ``train-*`` listing of the cache takes it for a stage), an ``flock`` that the kernel
    releases when its process dies, however it dies: a stale lock file locks nothing. A second
    process asking for the same stage logs that it waits, then finds it finished and takes it
    from the cache, instead of computing into the same folder (where its
    :meth:`Stage.start` would delete what the other is writing; in the paper suite, add its
    own time to the same ``AttemptClock``). :meth:`Stage.claim` takes it for the pipeline's
    stages, so two ``c2t pipeline`` commands, or two paper-suite commands that need one new
    scorer, share the collection, labelling and fit; the paper suite's trainings take it
    too."""

    def __init__(self, folder: Path, name: str, log: Callable[[str], Any] = print) -> None:
        self.path = folder.with_name(f".{folder.name}.lock")
        self.name = name
        self.log = log
        self._handle: Any = None

    def __enter__(self) -> StageLock:
        import fcntl

        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._handle = self.path.open("a")
        try:
            fcntl.flock(self._handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            self.log(f"[wait] {self.name}: another process is computing it ({self.path})")
            try:
                fcntl.flock(self._handle, fcntl.LOCK_EX)
            except BaseException:  # Ctrl-C while waiting: nothing was computed here
                self._handle.close()
                raise
        return self

    def __exit__(self, *exc: object) -> None:
        import fcntl

        fcntl.flock(self._handle, fcntl.LOCK_UN)
        self._handle.close()


class Stage:
    """A cached stage folder: ``<cache>/<name>-<key>/`` with ``done.json`` once complete."""

    def __init__(self, cache: Path, name: str, key: str) -> None:
        self.name = name
        self.key = key
        self.dir = cache / f"{name}-{key}"

    @property
    def done(self) -> bool:
        """True when the stage finished before (its outputs can be reused)."""
        return (self.dir / "done.json").exists()

    @contextlib.contextmanager
    def claim(self, log: Callable[[str], Any] = print, name: str | None = None) -> Iterator[bool]:
        """``with stage.claim() as todo:``: ``todo`` is True when this process is to compute
        the stage, under its :class:`StageLock` for the ``with`` block; False when it is done
        (before, or by the process this one waited for): take it from the cache. ``name`` is
        what a wait's log line calls the stage (default: ``<name> stage <key>``)."""
        if self.done:
            yield False
            return
        with StageLock(self.dir, name or f"{self.name} stage {self.key}", log):
            yield not self.done

    def compute(
        self,
        fn: Callable[[Path], dict],
        cached_line: str,
        log: Callable[[str], Any] = print,
        fresh: bool = True,
    ) -> bool:
        """Compute the stage unless it is done (under :meth:`claim`): ``fn(folder)`` writes its
        outputs into the stage's folder (cleared first; kept, for a resume, with ``fresh``
        False) and returns what :meth:`finish` records, with its wall time added as
        ``seconds``. A done stage logs ``cached_line`` and its folder's name instead. True when
        this process computed it."""
        with self.claim(log) as todo:
            if not todo:
                log(f"{cached_line} ({self.dir.name})")
                return False
            t = time.perf_counter()
            if fresh:
                self.start()
            else:
                self.dir.mkdir(parents=True, exist_ok=True)
            info = fn(self.dir)
            self.finish({**info, "seconds": time.perf_counter() - t})
        return True

    def start(self) -> Path:
        """A clean folder for a (re)run of the stage."""
        if self.dir.exists():
            shutil.rmtree(self.dir)
        self.dir.mkdir(parents=True)
        return self.dir

    def finish(self, info: dict) -> dict:
        """Mark the stage complete with ``info`` (written atomically)."""
        atomic_write_text(self.dir / "done.json", json.dumps(info, indent=2, default=float))
        return info

    def info(self) -> dict:
        """What :meth:`finish` recorded."""
        return json.loads((self.dir / "done.json").read_text())


@dataclass
class ScorerStages:
    """What stages 1-3 (collect, label, scorer) produced; see :func:`scorer_stages`."""

    scorer_path: Path  # the fitted scorer (``scorer.pt``)
    scorer_key: str  # the scorer stage's cache key (trainings depending on it use it)
    records: int  # records collected
    labels: dict  # pairs, decisive labels and judge statistics
    metrics: dict  # the scorer's fit metrics
    judge_model_id: str
    timings: dict[str, float]  # seconds of each stage (as first computed)
    computed: tuple[str, ...] = ()  # the stages this call computed (the others: from the cache)
    buffer_path: Path | None = None  # stage 1's records (``buffer.npz``)
    labels_path: Path | None = None  # stage 2's decisive labels (``labels.npz``)


def scorer_stages(
    out_dir: str | Path,
    *,
    scenario: str = "grid_3x4",
    budget: str | Budget = "demo",
    seed: int = 0,
    judge: str = "rubric",
    judge_options: dict[str, Any] | None = None,
    prompt: str = "default",
    scorer_options: dict[str, Any] | None = None,
    progress: bool = True,
    log=print,
) -> ScorerStages:
    """Run (or resume from ``<out_dir>/cache``) the pipeline's stages 1-3 and return the scorer.

    The same stages and cache keys as :func:`run_pipeline`, which calls this; experiments that
    need one fixed scorer (``benchmarks/c2t_sweep.py``) call it alone. ``scorer_options`` are
    further :class:`~c2t_reward.distil.scorer.ScorerConfig` fields of stage 3 (e.g. the caption
    ablation's ``variant`` and ``caption_variant``): the scorers of several options share stages
    1-2, and each has its own stage 3. ``judge_options`` are the judge's keyword arguments (the
    rubric's ``ttc_threshold``, ``margin``, ...; ``c2t label --judge-option``); they are part of
    the judge's model id, so other options label (and fit) afresh.
    """
    from c2t_reward.distil.preferences import fit_labels
    from c2t_reward.distil.scorer import ScorerConfig
    from c2t_reward.observe.buffer import ObservationBuffer
    from c2t_reward.observe.collect import RECORD_INSTANT, c2t_version, collect
    from c2t_reward.prefer.judges import make_judge
    from c2t_reward.prefer.labels import LabelSet, LabelStore, label_pairs
    from c2t_reward.prefer.pairs import PairConfig, sample_pairs
    from c2t_reward.prefer.prompts import load_prompt
    from recipes.config import compose_config
    from recipes.mappo import env_options

    budget = _budget(budget)[1]
    try:  # before any stage runs: a bad option fails at once
        the_judge = make_judge(judge, **(judge_options or {}))
    except TypeError as exc:
        raise PipelineError(f"judge_options of the {judge} judge: {exc}") from None
    out = Path(out_dir).resolve()
    cache = out / "cache"
    cache.mkdir(parents=True, exist_ok=True)
    version = c2t_version()
    source = source_digest()  # labels and scorer keys chain from the collect key
    timings: dict[str, float] = {}
    computed: list[str] = []

    # 1. collect ---------------------------------------------------------------------------
    st_collect = Stage(
        cache,
        "collect",
        _digest("collect", scenario, asdict(budget), seed, version, RECORD_INSTANT, source),
    )

    def collect_records(folder: Path) -> dict:
        log(f"[1/5] collecting records on {scenario}: {', '.join(budget.collect_controllers)}")
        # the records at the training env's decision points, as the reward wrapper sees them
        env = compose_config([f"env.scenario={scenario}"]).env
        options = {k: v for k, v in env_options(env).items() if k not in ("horizon", "dt")}
        buffers = [
            collect(
                scenario,
                ctl,
                episodes=1,
                seed=seed + k,
                seconds=budget.seconds,
                dt=env.dt,
                env_options=options,
            )
            for k, ctl in enumerate(budget.collect_controllers)
        ]
        buffer = ObservationBuffer.concatenate(buffers)
        buffer.save(folder / "buffer.npz")
        return {"records": len(buffer.records)}

    if st_collect.compute(collect_records, "[1/5] collect: cached", log):
        computed.append("collect")
    buffer = ObservationBuffer.load(st_collect.dir / "buffer.npz")
    timings["collect"] = st_collect.info()["seconds"]

    # 2. pairs + labels --------------------------------------------------------------------
    the_prompt = load_prompt(prompt)
    pair_cfg = PairConfig()
    st_label = Stage(
        cache,
        "label",
        _digest(
            st_collect.key,
            budget.n_pairs,
            asdict(pair_cfg),
            seed,
            the_judge.model_id,
            the_prompt.sha256,
        ),
    )

    def label(folder: Path) -> dict:
        log(f"[2/5] labelling {budget.n_pairs} caption pairs with the {judge} judge ({prompt})")
        pairs = sample_pairs(buffer, budget.n_pairs, pair_cfg, seed=seed)
        # the label store lives beside the cache so that a rerun never asks a judge twice
        labels = label_pairs(
            buffer,
            pairs,
            the_judge,
            the_prompt,
            LabelStore(out / "labels.sqlite"),
            progress=progress,
        )
        labels.save(folder / "labels.npz")
        stats = labels.stats
        return {
            "pairs": len(pairs.a),
            "decisive": len(labels.a_idx),
            "stats": asdict(stats) if stats is not None else {},
        }

    if st_label.compute(label, "[2/5] label: cached", log):
        computed.append("label")
    labels = LabelSet.load(st_label.dir / "labels.npz")
    timings["label"] = st_label.info()["seconds"]
    if len(labels.a_idx) < 10:
        raise PipelineError(
            f"only {len(labels.a_idx)} decisive labels: too few to fit a scorer (more pairs?)"
        )

    # 3. scorer ----------------------------------------------------------------------------
    try:
        scorer_cfg = ScorerConfig(
            epochs=budget.scorer_epochs, seed=seed, progress=False, **(scorer_options or {})
        )
    except TypeError as exc:
        raise PipelineError(f"scorer_options: {exc}") from None
    st_scorer = Stage(cache, "scorer", _digest(st_label.key, scorer_cfg.to_dict()))

    def fit(folder: Path) -> dict:
        log(f"[3/5] fitting the Bradley-Terry scorer on {len(labels.a_idx)} decisive labels")
        result = fit_labels(buffer, labels, scorer_cfg)
        result.scorer.save(folder / "scorer.pt")
        return {"metrics": result.metrics}

    if st_scorer.compute(fit, "[3/5] scorer: cached", log):
        computed.append("scorer")
    scorer_path = st_scorer.dir / "scorer.pt"
    timings["scorer"] = st_scorer.info()["seconds"]

    return ScorerStages(
        scorer_path=scorer_path,
        scorer_key=st_scorer.key,
        records=st_collect.info()["records"],
        labels={k: v for k, v in st_label.info().items() if k != "seconds"},
        metrics=st_scorer.info()["metrics"],
        judge_model_id=the_judge.model_id,
        timings=timings,
        computed=tuple(computed),
        buffer_path=st_collect.dir / "buffer.npz",
        labels_path=st_label.dir / "labels.npz",
    )


def _budget(budget: str | Budget) -> tuple[str, Budget]:
    if isinstance(budget, str):
        if budget not in BUDGETS:
            raise PipelineError(f"--budget must be one of {', '.join(BUDGETS)}, got {budget!r}")
        return budget, BUDGETS[budget]
    return "custom", budget


def run_pipeline(
    out_dir: str | Path = "outputs/pipeline",
    *,
    scenario: str = "grid_3x4",
    budget: str | Budget = "demo",
    seed: int = 0,
    judge: str = "rubric",
    judge_options: dict[str, Any] | None = None,
    prompt: str = "default",
    progress: bool = True,
    log=print,
) -> dict:
    """Run (or resume) the whole pipeline; returns the results written to ``results.json``."""
    from c2t_reward.observe.collect import c2t_version
    from recipes.config import compose_config
    from recipes.mappo import EVAL_KEYS, evaluate_controller

    budget_name, budget = _budget(budget)
    out = Path(out_dir).resolve()
    cache = out / "cache"
    version = c2t_version()
    source = source_digest()  # the trainings' and baselines' keys include it
    t0 = time.perf_counter()
    stages = scorer_stages(
        out,
        scenario=scenario,
        budget=budget,
        seed=seed,
        judge=judge,
        judge_options=judge_options,
        prompt=prompt,
        progress=progress,
        log=log,
    )
    scorer_path = stages.scorer_path
    timings = dict(stages.timings)

    # 4. train MAPPO with ext and with c2t ---------------------------------------------------
    common = [
        f"env.scenario={scenario}",
        f"env.horizon={budget.seconds}",
        f"experiment.seed={seed}",
        f"experiment.iterations={budget.iterations}",
        f"experiment.eval_every={budget.eval_every}",
        f"experiment.eval_seeds=[{','.join(str(s) for s in budget.eval_seeds)}]",
        f"experiment.checkpoint_every={max(1, budget.iterations // 4)}",
        f"algo.sample_size={budget.sample_size}",
        f"logger.progress={str(progress).lower()}",
    ]
    runs: dict[str, dict] = {}
    for reward in ("ext", "c2t"):
        overrides = [*common, f"reward={reward}"]
        if reward == "c2t":
            overrides.append(f"reward.scorer={scorer_path}")
        cfg = compose_config(overrides)
        from omegaconf import OmegaConf

        plain = OmegaConf.to_container(cfg, resolve=True)
        key_cfg = {k: v for k, v in plain.items() if k != "reward"}
        key_reward = {k: v for k, v in plain["reward"].items() if k != "scorer"}
        st_train = Stage(
            cache,
            f"train_{reward}",
            _digest(
                key_cfg,
                key_reward,
                stages.scorer_key if reward == "c2t" else None,
                version,
                source,
            ),
        )

        def train_mappo(folder: Path, reward: str = reward, overrides: list = overrides) -> dict:
            from recipes.mappo import train

            log(f"[4/5] training MAPPO with reward={reward} ({budget.iterations} iterations)")
            # a killed training resumes from its checkpoint
            resume = (folder / "checkpoint.pt").exists()
            result = train(
                compose_config([*overrides, f"experiment.resume={str(resume).lower()}"]), folder
            )
            return {"eval": result.eval, "history": result.history, "frames": result.frames}

        st_train.compute(train_mappo, f"[4/5] train {reward}: cached", log, fresh=False)
        runs[reward] = st_train.info()
        timings[f"train_{reward}"] = runs[reward]["seconds"]

    # 5. baselines ---------------------------------------------------------------------------
    cfg = compose_config([*common, "reward=ext"])
    st_base = Stage(cache, "baselines", _digest(common, version, source))

    def evaluate_baselines(folder: Path) -> dict:
        log("[5/5] evaluating FixedTime and MaxPressure on the same protocol")
        names = ("fixedtime", "maxpressure")
        return {"eval": {n: evaluate_controller(n, cfg, list(budget.eval_seeds)) for n in names}}

    st_base.compute(evaluate_baselines, "[5/5] baselines: cached", log)
    baselines = st_base.info()["eval"]
    timings["baselines"] = st_base.info()["seconds"]

    table = {
        "FixedTime": baselines["fixedtime"],
        "MaxPressure": baselines["maxpressure"],
        "MAPPO ext": runs["ext"]["eval"],
        "MAPPO c2t": runs["c2t"]["eval"],
    }
    results = {
        "scenario": scenario,
        "budget": budget_name,
        "budget_settings": asdict(budget),
        "seed": seed,
        "judge": judge,
        "judge_options": dict(judge_options or {}),
        "judge_model_id": stages.judge_model_id,
        "prompt": prompt,
        "records": stages.records,
        "labels": stages.labels,
        "scorer": stages.metrics,
        "table": {m: {k: row.get(k) for k in EVAL_KEYS} for m, row in table.items()},
        # evaluation rows of the learning curves (frames, eval/att, eval/ttc_p10, ...)
        "curves": {
            reward: [
                {k: v for k, v in row.items() if k == "frames" or k.startswith("eval/")}
                for row in run["history"]
                if row.get("eval/att") is not None
            ]
            for reward, run in runs.items()
        },
        "stage_seconds": timings,
        "wall_seconds": time.perf_counter() - t0,
        "c2t_version": version,
    }
    atomic_write_text(out / "results.json", json.dumps(results, indent=2, default=_json_default))
    plot_curves(
        {reward: [rows] for reward, rows in results["curves"].items()},
        baselines,
        out / "curves.png",
        f"C2T pipeline on {scenario}: learning curves",
    )
    return results


def _json_default(value: Any) -> Any:
    try:
        value = float(value)
    except (TypeError, ValueError):
        return str(value)
    return None if math.isnan(value) or math.isinf(value) else value


def plot_curves(
    curves: dict[str, list[list[dict]]], baselines: dict, path: Path, title: str
) -> Path:
    """Eval ATT and TTC P10 versus frames for each reward, baselines as dashed lines.

    Args:
        curves: Per reward (``ext``, ``c2t``), one list of evaluation rows (``frames``,
            ``eval/att``, ``eval/ttc_p10``) per seed; several seeds draw their mean and a
            min-max band over the frames all of them have.
        baselines: ``{controller: eval metrics}``; ``fixedtime`` / ``maxpressure`` (or
            ``FixedTime`` / ``MaxPressure``) are drawn when present.
        path: The PNG to write.
        title: The figure title.
    """
    import matplotlib
    import numpy as np

    matplotlib.use("Agg", force=False)
    from matplotlib.figure import Figure

    fig = Figure(figsize=(10, 4), dpi=100)
    axes = fig.subplots(1, 2)
    for ax, key, label in (
        (axes[0], "att", "ATT (s, lower is better)"),
        (axes[1], "ttc_p10", "TTC P10 (s, higher is better)"),
    ):
        for reward, style in (("ext", "o-"), ("c2t", "s-")):
            series = [
                {float(r["frames"]): float(r[f"eval/{key}"]) for r in rows if r.get(f"eval/{key}")}
                for rows in curves.get(reward, [])
            ]
            frames = sorted(set.intersection(*(set(x) for x in series))) if series else []
            if not frames:
                continue
            values = np.array([[x[f] for f in frames] for x in series])
            line = ax.plot(frames, values.mean(axis=0), style, label=f"MAPPO {reward}")[0]
            if len(series) > 1:
                ax.fill_between(
                    frames,
                    values.min(axis=0),
                    values.max(axis=0),
                    color=line.get_color(),
                    alpha=0.2,
                )
        for names, color in (
            (("fixedtime", "FixedTime"), "0.5"),
            (("maxpressure", "MaxPressure"), "tab:red"),
        ):
            row = next((baselines[n] for n in names if n in baselines), {})
            value = row.get(key)
            if value is not None and not math.isnan(value):
                ax.axhline(value, ls="--", color=color, label=names[0])
        ax.set_xlabel("frames (env steps)")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle(title)
    fig.tight_layout()
    atomic_write(path, lambda tmp: fig.savefig(tmp, format="png"))
    return path


def print_table(results: dict, console=None) -> None:
    """The comparison table of a pipeline run, with rich."""
    from rich.console import Console
    from rich.table import Table

    from recipes.mappo import EVAL_KEYS

    console = console or Console()
    table = Table(title=f"C2T pipeline on {results['scenario']} (budget {results['budget']})")
    table.add_column("method")
    units = {
        "att": "s",
        "aql": "veh",
        "awt": "s",
        "ttc_p10": "s",
        "ttc_p25": "s",
        "harsh_brakes_per_km": "/km",
        "oscillation": "",
    }
    for key in EVAL_KEYS:
        table.add_column(f"{key} ({units[key]})" if units[key] else key, justify="right")
    for method, row in results["table"].items():
        table.add_row(method, *(_fmt(row.get(k)) for k in EVAL_KEYS))
    console.print(table)
    lab = results["labels"]
    sc = results["scorer"]
    console.print(
        f"records {results['records']}, pairs {lab.get('pairs')}, decisive labels "
        f"{lab.get('decisive')}; scorer val accuracy {_fmt(sc.get('val_accuracy'))}, AUC "
        f"{_fmt(sc.get('val_auc'))}, Spearman {_fmt(sc.get('val_spearman'))}"
    )
    stages = ", ".join(f"{k} {v:.0f} s" for k, v in results["stage_seconds"].items())
    console.print(f"stage wall times: {stages}; total {results['wall_seconds']:.0f} s")


def _fmt(value: Any) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "-"
    return f"{value:.3f}" if abs(value) < 10 else f"{value:.1f}"


# ----------------------------------------------------------------------------- CLI
def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``pipeline`` to the ``c2t`` command parser."""
    p = subparsers.add_parser(
        "pipeline",
        help="the main job: collect, label, fit the scorer, train MAPPO ext and c2t, compare",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--scenario", default="grid_3x4", help="scenario name (default grid_3x4)")
    p.add_argument(
        "--budget", default="demo", choices=sorted(BUDGETS), help="work per stage (default demo)"
    )
    p.add_argument("--out", default="outputs/pipeline", help="output folder (default %(default)s)")
    p.add_argument("--seed", type=int, default=0, help="seed of every stage")
    p.add_argument("--judge", default="rubric", help="rubric (default), llama_cpp or openai")
    p.add_argument(
        "--judge-option",
        action="append",
        metavar="KEY=VALUE",
        help="a judge keyword argument, repeatable (e.g. ttc_threshold=1.0 for the rubric's "
        "safety gate; as `c2t label --judge-option`)",
    )
    p.add_argument(
        "--prompt", default="default", help="prompt: default, efficiency, safety, energy"
    )
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    p.set_defaults(handler=cmd_pipeline)


def cmd_pipeline(args: argparse.Namespace) -> int:
    """``c2t pipeline``."""
    from rich.console import Console

    from c2t_reward.cli.reward import parse_judge_options

    console = Console() if sys.stdout.isatty() else Console(width=130)
    results = run_pipeline(
        args.out,
        scenario=args.scenario,
        budget=args.budget,
        seed=args.seed,
        judge=args.judge,
        judge_options=parse_judge_options(args.judge_option),
        prompt=args.prompt,
        progress=not args.quiet,
        log=console.print,
    )
    print_table(results, console)
    out = Path(args.out).resolve()
    console.print(f"outputs: {out / 'results.json'}, {out / 'curves.png'} (cache: {out / 'cache'})")
    return 0


def main(argv: list[str] | None = None) -> int:
    """``python -m recipes.pipeline``."""
    from c2t_env.cli import run_parser

    parser = argparse.ArgumentParser(prog="c2t")
    register(parser.add_subparsers(dest="command", required=True))
    return run_parser(parser, ["pipeline", *(argv if argv is not None else sys.argv[1:])])


if __name__ == "__main__":
    raise SystemExit(main())
