"""Every experiment of the paper from one command, beside the paper's own numbers.

    python benchmarks/paper_suite.py --suite all --budget paper
    python benchmarks/paper_suite.py --suite main --budget paper --seeds 0 1   # part of a suite
    python benchmarks/paper_suite.py --suite all --budget quick                # minutes: plumbing

Suites (``--suite``, several allowed; ``all`` is every one, in this order):

* ``main`` (Table main_jh): FixedTime, MaxPressure, Efficient-/Advanced-MaxPressure, the RL
  baselines of ``recipes.dqn`` where it exists (and Advanced-CoLight with the C2T reward, as the
  paper's New York rows), MAPPO ext and MAPPO c2t on each main scenario;
  ATT, AQL, AWT, TTC P10/P25, harsh brakes/km, stops per vehicle and speed variance, mean +- std
  over the seeds.
* ``scale`` (Table main_ny): MAPPO ext and c2t trained on the large networks, and the policies
  trained on the first main scenario evaluated zero-shot on them (where the observation shapes
  agree).
* ``transfer`` (Table transfer): the source scenario's scorer used on the target: ext-only,
  C2T zero-shot, C2T with a fraction of target preferences, and the fusion of the source and
  target scorers (the last two where ``c2t_reward`` has them); the paper's "Steps" as the frames
  each needs to reach MaxPressure's ATT on the target (the threshold is printed).
* ``stress`` (Table stress): FixedTime, MaxPressure and the main suite's policies on the
  ``<scenario>_surge`` (x4 arrivals for 5 minutes) and ``<scenario>_24h`` variants; ATT, AWT,
  oscillation, and the safety mask's activation over time (a plot) where evaluation gives it.
* ``ablation`` (Figure ablation_bars): no r_phi, no mask, no normalisation, constant lambda, and
  no mask + no normalisation, beside the full C2T reward; a bar chart with error bars.
* ``captions`` (Table caption_ablation): scorers fitted on the same labels with numeric-only,
  caption-only and fusion models and with shuffled, unit-less captions: offline AUC and Spearman
  (held-out pairs), and downstream ATT/AWT of MAPPO c2t with each.
* ``curves`` (Figure curves): evaluation ATT and TTC P10 against frames, mean and range over
  seeds, for ext and c2t on each main scenario (from the main suite's runs).

Every run (a scorer's stages, a training, an evaluation) is cached under ``--out``/cache by a
content hash of what defines it, the code revision of the parts it ran included (the bytes of
``c2t_env`` for a controller's evaluation; of ``c2t_env``, ``c2t_reward``, ``recipes`` and
``conf`` for a training): a rerun resumes, a killed training resumes from its checkpoint, and
runs shared by suites (the main suite's c2t run is the ablation's and the caption ablation's
full row) run once. Configs are composed by Hydra (``recipes.config.compose_config``) from the
same overrides a ``python -m recipes.mappo`` command line takes; each run's overrides are kept
in its cache folder's ``done.json``, with its wall time summed over every attempt (a killed
run's rerun counts the killed part too; ``elapsed.json`` keeps it, :class:`AttemptClock`).
A stage is computed by one process at a time (:class:`recipes.pipeline.StageLock`, which the
pipeline's own stages take too): a command that asks for a training or a scorer another
process is computing waits for it and takes its result.

Outputs: ``--out``/<suite>.md and .json, figures as PNG beside them; with ``--budget paper``
also a dated block per suite in ``benchmarks/RESULTS.md`` (date, machine, commit, budget,
seeds, wall time per run) and ``benchmarks/results/paper_suite_<suite>.json`` (``--no-write``
keeps them out; ``--write`` puts a quick run in, or a ``--methods`` run without
``--combine-with``, whose tables hold only its methods and so stay in ``--out`` by default).
The paper's own number is shown beside ours wherever the paper gives one: its values come from
a different simulator setting (its ATTs of about 60 s are not CityFlow's published ATTs of
these datasets, about 250-480 s), so the comparison is of direction and order, not of level.

``--budget quick`` maps every dataset to the synthetic grids (``grid_3x4``; ``grid_4x4`` for
scale and as the transfer target) with 5-minute episodes, 2 iterations and a tiny scorer: the
whole suite in minutes, for tests. ``--budget paper`` is the real one (hours per suite on two
cores); run seeds of one suite in separate processes if there are cores to spare (they share the
cache).

``--combine-with benchmarks/results`` adds a stored run's seeds to this one's (main, scale,
curves and ablation):
``--seeds 3 4`` beside a stored run of seeds 0-2 trains 3 and 4 and shows seeds 0-4, but only if
every controller and at least one stored training come out identical here: a stored seed also
in ``--seeds``, or any stored training this ``--out``'s cache holds at this code (train one first,
e.g. ``--suite main --main-scenarios jinan_1 --seeds 0``). Runs found in the cache are compared
before anything trains; a run that differs stops it, naming the row, seed and metric (this code
no longer reproduces the stored runs). The stored rows this run does not make (another
scenario, a method left out) are kept, and this run's rows the stored run lacks are added: each
row keeps its own seeds (the main and scale tables' ``seeds`` column). ``--replace-stored
'MAPPO c2t'`` puts this run's rows of those methods in the place of the stored ones, uncompared,
where the stored ones are not reproduced (the rest is still checked; a stored row of theirs that
this run did not make stays; the results name the rows replaced and those kept).

``--methods 'Advanced-CoLight' 'MAPPO c2t'`` trains only those methods of the main and scale
suites, ``--suite ablation --methods 'no mask'`` only that arm of the ablation (the controllers
always run); ``--from-cache`` trains nothing, and the main, scale, curves
and ablation tables hold the trainings the cache has (each row with the seeds found), e.g. those
run by separate processes through :class:`Runner`; both combine with ``--combine-with``.

``--plan`` trains and writes nothing: the trainings of the suites named (``all``: every suite)
that the cache lacks at ``--seeds`` (less what a ``--combine-with`` run holds), each with its
wall time estimated from the cache's like runs and a ``--no-write`` command that trains it alone
(run several at once: they share the cache), then the commands that write the tables: the main,
scale, curves and ablation ones ``--from-cache``, the transfer, stress and caption ones by a run
that finds its trainings cached and evaluates what it lacks (:func:`plan_suites`). ``--jobs N``
trains that list N at a time, a process each (longest first; logs in ``--out``/logs), then
writes the tables the same way: ``--suite all --budget paper --jobs 8`` is the whole suite on
eight cores (:func:`execute_plan`).
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import hashlib
import importlib.util
import json
import math
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

from _common import HERE, _plain, append_block, mean_std, replace_section, run_meta, write_results

ROOT = HERE.parent
SUITES = ("main", "scale", "transfer", "stress", "ablation", "captions", "curves")
#: The ``SuiteScenarios`` field each suite runs on.
SUITE_SCENARIOS = {
    "main": "main",
    "scale": "scale",
    "transfer": "transfer",
    "stress": "stress",
    "ablation": "ablation",
    "captions": "captions",
    "curves": "main",
}
METRICS = (
    "att",
    "aql",
    "awt",
    "ttc_p10",
    "ttc_p25",
    "harsh_brakes_per_km",
    "stops_per_vehicle",
    "speed_variance",
    "oscillation",
)
HEAD = {
    "att": "ATT (s)",
    "aql": "AQL",
    "awt": "AWT (s)",
    "ttc_p10": "TTC P10 (s)",
    "ttc_p25": "TTC P25 (s)",
    "harsh_brakes_per_km": "harsh/km",
    "stops_per_vehicle": "stops/veh",
    "speed_variance": "speed var",
    "oscillation": "oscillation",
    "auc": "AUC",
    "spearman": "Spearman",
}
CONTROLLERS = {
    "FixedTime": "fixedtime",
    "MaxPressure": "maxpressure",
    "Efficient-MP": "efficient_maxpressure",
    "Advanced-MP": "advanced_maxpressure",
}
#: RL baselines of ``recipes.dqn`` (issue 13), run where that recipe exists: label -> algo.
RL_BASELINES = {
    "MPLight": "mplight",
    "PressLight": "presslight",
    "CoLight": "colight",
    "Efficient-CoLight": "efficient_colight",
    "Advanced-CoLight": "advanced_colight",
    "AttendLight": "attendlight",
}
#: C2T on top of an RL baseline (the paper's New York rows): label -> algo.
RL_C2T = {"Advanced-CoLight + c2t": "advanced_colight"}
#: The trained methods of the main suite, in the table's order (``--methods`` picks some).
MAIN_METHODS = (*RL_BASELINES, *RL_C2T, "MAPPO ext", "MAPPO c2t")
#: The trained methods of the scale suite (the zero-shot rows follow MAPPO ext and c2t).
SCALE_METHODS = ("Advanced-CoLight", *RL_C2T, "MAPPO ext", "MAPPO c2t")
#: The methods trained on the C2T reward (the others on the env's own).
C2T_METHODS = {*RL_C2T, "MAPPO c2t"}
#: The ablation's arms: label -> reward config overrides.
ABLATIONS = {
    "C2T (full)": ["reward=c2t"],
    "no r_phi": ["reward=c2t_no_intrinsic"],
    "no mask": ["reward=c2t_no_mask"],
    "no norm": ["reward=c2t_no_norm"],
    "constant lambda": ["reward=c2t_const_lambda"],
    "no mask + no norm": ["reward=c2t_no_mask", "reward.normalize=false", "reward.clip=null"],
}
#: The caption ablation's scorers: label -> ScorerConfig options (None: the default scorer).
CAPTION_ARMS = {
    "Numeric-only": {"variant": "numeric_only"},
    "Caption-only": {"variant": "caption_only"},
    "Fusion": {"variant": "fusion"},
    "Shuffled / No-units": {"variant": "fusion", "caption_variant": "shuffled_no_units"},
    "C2T (full)": None,
}
#: The transfer suite's arms, in its table's order: label -> its reward overrides, from the
#: runner and the source and target scorers (:func:`_transfer_arms` calls the wanted ones).
TRANSFER_REWARDS = {
    "ext-only": lambda r, src, tgt: ["reward=ext"],
    "C2T zero-shot": lambda r, src, tgt: _c2t(src),
    "C2T target scorer": lambda r, src, tgt: _c2t(tgt),
    "C2T (1% prefs)": lambda r, src, tgt: _fine_tuned(r, src, tgt),
    "Fusion (50/50)": lambda r, src, tgt: _fusion(src, tgt),
}
TRANSFER_ARMS = tuple(TRANSFER_REWARDS)
#: What ``--methods`` picks from in each suite that takes it: its trained rows' labels.
METHODS_OF = {
    "main": MAIN_METHODS,
    "scale": SCALE_METHODS,
    "ablation": ("MAPPO ext", *ABLATIONS),
    "transfer": TRANSFER_ARMS,
    "captions": tuple(CAPTION_ARMS),
}

# The paper's numbers (../shared/spec/c2t-paper.tex), by table.
PAPER_MAIN = {  # scenario -> {"ext": (ATT, AQL, AWT), "c2t": (...)}; "Baseline" taken as ext
    "jinan_1": {"ext": (62.30, 14.80, 21.50), "c2t": (56.10, 13.10, 19.40)},
    "jinan_2": {"ext": (58.90, 13.10, 19.70), "c2t": (53.00, 11.80, 17.90)},
    "hangzhou_1": {"ext": (71.40, 16.30, 24.20), "c2t": (65.10, 14.90, 22.00)},
    "hangzhou_2": {"ext": (68.10, 15.40, 23.10), "c2t": (62.40, 13.90, 21.10)},
}
PAPER_SCALE = {"Advanced-CoLight": (95.0, 22.6, 38.4), "Advanced-CoLight + c2t": (87.9, 20.3, 34.5)}
PAPER_TRANSFER = {  # ATT, AQL, AWT, steps
    "ext-only": (72.5, 17.2, 25.8, "100k"),
    "C2T zero-shot": (68.9, 16.4, 24.6, "80k"),
    "C2T (1% prefs)": (67.3, 16.0, 23.9, "70k"),
    "Fusion (50/50)": (66.1, 15.6, 23.5, "65k"),
}
PAPER_STRESS = {  # ATT, AWT, oscillation; "baseline" taken as MAPPO ext
    ("surge", "MAPPO ext"): (105.0, 44.2, 1.00),
    ("surge", "MAPPO c2t"): (96.8, 40.1, 0.86),
    ("24h", "MAPPO ext"): (78.5, 29.4, 0.76),
    ("24h", "MAPPO c2t"): (72.2, 26.9, 0.65),
}
PAPER_CAPTIONS = {  # AUC, Spearman, ATT, AWT
    "Numeric-only": (0.67, 0.41, 64.8, 22.4),
    "Caption-only": (0.73, 0.49, 63.1, 22.1),
    "Fusion": (0.78, 0.56, 61.9, 21.6),
    "Shuffled / No-units": (0.60, 0.30, 66.1, 23.9),
    "C2T (full)": (0.78, 0.56, 59.3, 20.8),
}


class SuiteError(Exception):
    """A suite option that cannot be used (the message names it)."""


# ----------------------------------------------------------------------------- budgets
@dataclass(frozen=True)
class SuiteBudget:
    """How much work each run of the suite does (every field has a one-line meaning)."""

    seconds: float  # episode length (s) of training and evaluation
    iterations: int  # PPO iterations per training
    sample_size: int  # frames per iteration
    eval_every: int  # evaluate every N iterations (learning curves)
    eval_seeds: tuple[int, ...]  # env seeds of each evaluation
    seeds: tuple[int, ...]  # training seeds (mean +- std over them)
    scorer_budget: str  # the pipeline budget of stages 1-3 (records, labels, scorer)
    surge_seconds: float  # episode length of the surge variant's evaluation (window 1200-1500 s)
    day_seconds: float  # episode length of the 24 h variant's evaluation
    transfer_fraction: float  # share of the target's decisive labels the source scorer is tuned on
    dqn_iterations: int  # iterations (rounds: an episode per env copy) of the DQN baselines
    extra: tuple[str, ...] = ()  # further overrides of every training (e.g. fewer env copies)
    dqn_extra: tuple[str, ...] = ()  # further overrides of the DQN baselines' trainings
    ppo_extra: tuple[str, ...] = ()  # further overrides of the MAPPO trainings


BUDGETS = {
    # the paper's protocol at the budget of the Jinan 1 table (153,600 frames per run), 5 seeds
    "paper": SuiteBudget(
        3600.0, 40, 3840, 5, (0,), (0, 1, 2, 3, 4), "table", 3600.0, 86400.0, 0.01, 100
    ),
    # plumbing only: every suite in minutes on two cores
    "quick": SuiteBudget(
        300.0,
        2,
        40,
        1,
        (0,),
        (0,),
        "tiny",
        1500.0,
        1800.0,
        0.1,
        2,
        ("env.num_envs=2",),
        ("algo.replay_sample=60", "algo.epochs=3"),
        ("algo.minibatches=4", "algo.epochs=2"),  # 8 updates per iteration, not 128
    ),
}


@dataclass(frozen=True)
class SuiteScenarios:
    """Which scenario each suite runs on."""

    main: tuple[str, ...]
    scale: tuple[str, ...]
    transfer: tuple[str, str]  # (source of the scorer, target of the training)
    stress: tuple[str, ...]
    ablation: str
    captions: str


SCENARIOS = {
    "paper": SuiteScenarios(
        main=("jinan_1", "jinan_2", "jinan_3", "hangzhou_1", "hangzhou_2"),
        scale=("newyork_16x3", "grid_28x7"),
        transfer=("jinan_1", "hangzhou_1"),
        stress=("jinan_1",),
        ablation="jinan_1",
        captions="jinan_1",
    ),
    "quick": SuiteScenarios(
        main=("grid_3x4",),
        scale=("grid_4x4",),
        transfer=("grid_3x4", "grid_4x4"),
        stress=("grid_3x4",),
        ablation="grid_3x4",
        captions="grid_3x4",
    ),
}


def _short(override: str) -> str:
    """``reward.scorer=<cache>/scorer-<key>/scorer.pt`` shown as its stage key (and a list of
    scorers as their keys)."""
    key, value = override.split("=", 1)
    paths = [v.strip(" '\"") for v in value.strip("[]").split(",")]
    return f"{key.split('.')[-1]} " + ",".join(Path(v).parent.name for v in paths)


def _digest(*parts: Any) -> str:
    blob = json.dumps(parts, sort_keys=True, default=str).encode()
    return hashlib.sha256(blob).hexdigest()[:16]


# ----------------------------------------------------------------------------- runner
@dataclass
class PlannedRun:
    """A training a suite needs that the cache lacks (:func:`plan_suites`)."""

    name: str  # as the wall-time tables show it
    key: str  # its cache key
    recipe: str
    scenario: str
    seed: int
    overrides: list[str]
    reward: list[str] = field(default_factory=list)  # :meth:`Runner.train`'s reward argument
    # the table rows it is for: row names (:attr:`Combinable.ident`) as the suite's rows asked,
    # then (suite, row name) once :func:`plan_suites` knows the suite
    rows: list[tuple] = field(default_factory=list)
    command: str = ""  # a paper_suite command line that trains it (and what else it lacks)
    estimate: float | None = None  # its wall time (s): the median of the cache's like runs
    basis: int = 0  # how many cached runs ``estimate`` is the median of
    basis_here: bool = False  # whether those ran on its scenario (else on others)

    @property
    def suites(self) -> list[str]:
        """The suites whose tables need it."""
        return list(dict.fromkeys(suite for suite, _ in self.rows))


def _override(overrides: list[str], name: str) -> str | None:
    """The value ``overrides`` give ``name`` (``name=value``; None: not given)."""
    found = [x.split("=", 1)[1] for x in overrides if x.split("=", 1)[0] == name]
    return found[-1] if found else None


@dataclass
class RunLog:
    """One run of the suite, for the wall-time table."""

    kind: str
    name: str
    seconds: float  # over all its attempts (:class:`AttemptClock`)
    cached: bool
    attempts: int = 1  # processes it took (a killed or failed one's rerun resumes it)
    # an attempt before this bookkeeping was there left no time: ``seconds`` is too short
    untimed: bool = False


#: The file in a cached stage's folder that :class:`AttemptClock` keeps.
ELAPSED_FILE = "elapsed.json"


class AttemptClock:
    """The wall time spent on one cached stage over every attempt at it.

    A training that is killed (Ctrl-C, ``kill``, a lost machine) or fails resumes from its
    checkpoint on a rerun; timing only the last attempt would understate its cost (and the
    plan's estimates drawn from it). The clock keeps ``<folder>/elapsed.json`` (the seconds
    and attempts so far), rewritten every ``every`` seconds from a background thread, so that
    a process killed outright loses at most that much, and once more when the attempt ends,
    however it ends. A folder that already holds files but no ``elapsed.json`` was worked on
    before the clock existed: :attr:`untimed` says that its earlier time is unknown.

    Used as a context manager around the stage's computation; :meth:`total` is the seconds of
    the earlier attempts plus this one's so far."""

    def __init__(self, folder: Path, every: float = 30.0) -> None:
        self.path = folder / ELAPSED_FILE
        self.every = every
        self.prior, earlier = 0.0, 0
        self.untimed = False
        if self.path.exists():
            try:
                saved = json.loads(self.path.read_text())
                self.prior, earlier = float(saved["seconds"]), int(saved["attempts"])
                self.untimed = bool(saved.get("untimed", False))
            except (OSError, ValueError, KeyError, TypeError):  # torn or foreign: start again
                self.untimed = True
        elif folder.exists() and any(folder.iterdir()):
            self.untimed = True
        self.attempts = earlier + 1
        self._t0 = time.perf_counter()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def total(self) -> float:
        """Seconds spent on the stage: the earlier attempts' and this one's so far."""
        return self.prior + time.perf_counter() - self._t0

    def save(self) -> None:
        """Write the time so far to ``elapsed.json`` (atomically)."""
        from c2t_env.files import atomic_write_text

        state = {"seconds": self.total(), "attempts": self.attempts, "untimed": self.untimed}
        atomic_write_text(self.path, json.dumps(state))

    def _beat(self) -> None:
        while not self._stop.wait(self.every):
            with contextlib.suppress(OSError):  # a full disk must not stop the stage itself
                self.save()

    def __enter__(self) -> AttemptClock:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._t0 = time.perf_counter()
        self.save()
        self._thread = threading.Thread(target=self._beat, name="attempt-clock", daemon=True)
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
        with contextlib.suppress(OSError):
            self.save()


def scorer_digest(path: str | Path) -> str:
    """A digest of what a saved scorer (``Scorer.save``'s file) computes with: its weights,
    tokenizer, numeric standardisation, config and caption variant, not its metrics or package
    version. Equal digests mean equal scorers to the bit; the results keep them (the
    ``scorers`` field), so that a C2T training that another machine does not reproduce can be
    traced to its scorer or cleared of it."""
    import numpy as np
    import torch

    h = hashlib.sha256()

    def feed(value: Any) -> None:
        if isinstance(value, torch.Tensor):
            t = value.detach().cpu().contiguous()
            h.update(f"T{t.dtype}{tuple(t.shape)}".encode())
            h.update(t.view(torch.uint8).numpy().tobytes() if t.numel() else b"")
        elif isinstance(value, np.ndarray):
            h.update(f"A{value.dtype}{value.shape}".encode())
            h.update(np.ascontiguousarray(value).tobytes())
        elif isinstance(value, dict):
            h.update(b"{")
            for key in sorted(value, key=str):
                h.update(repr(key).encode())
                feed(value[key])
            h.update(b"}")
        elif isinstance(value, (list, tuple)):
            h.update(b"[")
            for item in value:
                feed(item)
            h.update(b"]")
        else:
            h.update(repr(value).encode())

    state = torch.load(Path(path), map_location="cpu", weights_only=True)
    feed({k: v for k, v in state.items() if k not in ("metrics", "c2t_version")})
    return h.hexdigest()[:16]


@dataclass
class Runner:
    """Runs (or takes from the cache) the suite's scorers, trainings and evaluations."""

    out: Path
    budget_name: str
    progress: bool = False
    log: Any = print
    rl_baselines: bool = True  # run recipes.dqn's baselines where that recipe exists
    main_scenarios: tuple[str, ...] | None = None  # in place of the budget's main scenarios
    scale_scenarios: tuple[str, ...] | None = None  # in place of the budget's scale scenarios
    ablation_scenario: str | None = None  # in place of the budget's ablation scenario
    # the main and scale suites' trained methods and the ablation's arms to run (labels of
    # METHODS_OF; None: all); the seed-free controllers always run
    methods: tuple[str, ...] | None = None
    # take trainings from the cache only: one not there has None for its eval and history
    # (how --combine-with finds which stored runs this code has also run)
    peek: bool = False
    runs: list[RunLog] = field(default_factory=list)
    # the trainings that :attr:`peek` did not find, in the order asked for (:func:`plan_suites`)
    missing: list[PlannedRun] = field(default_factory=list)
    # how often (s) a stage being computed saves its wall time so far (:class:`AttemptClock`)
    heartbeat: float = 30.0
    # the scorers asked for: folder name -> :func:`scorer_digest` (the results' ``scorers``),
    # and each ask's folder in order (a suite's are those asked for while it ran)
    scorers: dict[str, str] = field(default_factory=dict)
    scorer_uses: list[str] = field(default_factory=list)

    def _used_scorer(self, path: str | Path) -> None:
        """Note that the scorer file ``path`` was asked for (digested the first time)."""
        folder = Path(path).parent.name
        if folder not in self.scorers:
            self.scorers[folder] = scorer_digest(path)
        self.scorer_uses.append(folder)

    def __post_init__(self) -> None:
        self.budget = BUDGETS[self.budget_name]
        self.scenarios = SCENARIOS[self.budget_name]
        if self.main_scenarios:
            self.scenarios = replace(self.scenarios, main=tuple(self.main_scenarios))
        if self.scale_scenarios:
            self.scenarios = replace(self.scenarios, scale=tuple(self.scale_scenarios))
        if self.ablation_scenario:
            self.scenarios = replace(self.scenarios, ablation=self.ablation_scenario)
        self.cache = self.out / "cache"
        self.cache.mkdir(parents=True, exist_ok=True)
        from recipes.pipeline import SOURCE_PARTS, source_digest

        # the code revision of the parts a run used (the pipeline's stages key on it too)
        self.code_env = source_digest(("c2t_env",))
        self.code_all = source_digest(SOURCE_PARTS)
        self._policies: dict[str, Any] = {}

    def wants(self, method: str) -> bool:
        """Whether this run trains ``method`` (a label of :data:`METHODS_OF`: a main or scale
        method, an ablation, transfer or captions arm; the DQN ones only where ``recipes.dqn``
        runs)."""
        if (method in RL_BASELINES or method in RL_C2T) and not _dqn_available(self):
            return False
        return self.methods is None or method in self.methods

    def key(self, suite: str) -> str:
        """The name suite ``suite``'s outputs go under: the suite's own name on the budget's
        scenarios, else ``<suite>-<scenario>[+<scenario>...]`` (``ablation-newyork_16x3``), so
        that a run on other scenarios keeps its own tables, figures, results JSON and README
        section beside the default run's."""
        field_name = SUITE_SCENARIOS[suite]
        ours = getattr(self.scenarios, field_name)
        if ours == getattr(SCENARIOS[self.budget_name], field_name):
            return suite
        return f"{suite}-{'+'.join(_scenario_names(ours))}"

    # -------------------------------------------------------------- cached stages
    def _cached(self, kind: str, name: str, key: str, compute) -> dict:
        from recipes.pipeline import Stage

        stage = Stage(self.cache, kind, key)
        if self.peek and kind == "train" and not stage.done:
            return {"eval": None, "history": None}
        # one process at a time per stage: two overlapping commands (e.g. two --plan lines run
        # at once that share a training) would otherwise both train into the same folder
        with stage.claim(self.log, name=f"{kind} {name}") as todo:
            if not todo:  # done before, or by the process this one waited for
                return self._from_cache(stage, kind, name)
            self.log(f"[{kind}] {name}")
            stage.dir.mkdir(parents=True, exist_ok=True)
            with AttemptClock(stage.dir, self.heartbeat) as clock:
                info = compute(stage.dir)
            # over every attempt: a rerun that resumed a killed training counts the killed part
            info.update(seconds=clock.total(), attempts=clock.attempts, untimed=clock.untimed)
            self.runs.append(
                RunLog(kind, name, info["seconds"], False, clock.attempts, clock.untimed)
            )
            return stage.finish(info)

    def _from_cache(self, stage, kind: str, name: str) -> dict:
        """A finished stage's record, logged as taken from the cache."""
        info = stage.info()
        seconds, attempts = float(info.get("seconds", 0.0)), int(info.get("attempts", 1))
        untimed = bool(info.get("untimed", False))
        self.runs.append(RunLog(kind, name, seconds, True, attempts, untimed))
        return info

    def scorer(self, scenario: str, options: dict | None = None):
        """The rubric-judge scorer of ``scenario`` (stages 1-3 of the pipeline, cached there)."""
        from recipes.pipeline import scorer_stages

        stages = scorer_stages(
            self.out / "pipeline",
            scenario=scenario,
            budget=self.budget.scorer_budget,
            seed=0,
            scorer_options=options,
            progress=self.progress,
            # the stages' own lines stay out of the suite's log, but not a wait on another
            # process computing one of them (its StageLock), which can take minutes
            log=lambda msg: self.log(msg) if msg.startswith("[wait]") else None,
        )
        label = f"{scenario} {options or 'default'} ({stages.scorer_path.parent.name})"
        # stages 1-3 are cached by the pipeline itself: their first computation's time is shown,
        # "from the cache" when this call computed none of them
        cached = not stages.computed
        self.runs.append(RunLog("scorer", label, sum(stages.timings.values()), cached))
        self._used_scorer(stages.scorer_path)
        return stages

    def _train_overrides(
        self, scenario: str, seed: int, reward: list[str], recipe: str = "mappo"
    ) -> list[str]:
        b = self.budget
        if recipe == "dqn":  # the authors' rounds: an episode per copy, their own sample sizes
            iterations, per_recipe = b.dqn_iterations, list(b.dqn_extra)
        else:
            iterations = b.iterations
            per_recipe = [f"algo.sample_size={b.sample_size}", *b.ppo_extra]
        every = b.eval_every if recipe != "dqn" else max(1, iterations // 8)
        return [
            f"env.scenario={scenario}",
            f"env.horizon={b.seconds}",
            f"experiment.seed={seed}",
            f"experiment.iterations={iterations}",
            f"experiment.eval_every={every}",
            f"experiment.eval_seeds=[{','.join(str(s) for s in b.eval_seeds)}]",
            f"experiment.checkpoint_every={max(1, iterations // 4)}",
            *b.extra,
            *per_recipe,
            *reward,
        ]

    def train_key(
        self, scenario: str, seed: int, reward: list[str], recipe: str = "mappo"
    ) -> tuple[list[str], str]:
        """The overrides of :meth:`train`'s run and its cache key (they, the recipe and the code
        revision of ``c2t_env``, ``c2t_reward``, ``recipes`` and ``conf``)."""
        overrides = self._train_overrides(scenario, seed, reward, recipe)
        return overrides, _digest("train", recipe, overrides, self.code_all)

    def train(
        self,
        scenario: str,
        seed: int,
        reward: list[str],
        recipe: str = "mappo",
        rows: tuple[tuple, ...] = (),
    ) -> dict:
        """A training run of ``recipes.<recipe>`` (MAPPO unless told) with the reward overrides
        (``reward=...``, ``reward.scorer=...``); its final evaluation and learning curve.
        ``rows``: the names of the table rows it is for (what :func:`plan_suites` reports)."""
        from recipes.config import compose_config

        overrides, key = self.train_key(scenario, seed, reward, recipe)

        progress = str(self.progress).lower()

        def compute(folder: Path) -> dict:
            module = importlib.import_module(f"recipes.{recipe}")
            resume = (folder / "checkpoint.pt").exists()
            # how it runs, not what it computes: neither is in the key (a rerun with(out)
            # --progress resumes)
            how = [f"experiment.resume={str(resume).lower()}", f"logger.progress={progress}"]
            result = module.train(compose_config([*overrides, *how]), folder)
            return {
                "overrides": overrides,
                "command": f"python -m recipes.{recipe} " + " ".join(overrides),
                "recipe": recipe,
                "eval": result.eval,
                "history": result.history,
                "frames": result.frames,
                "dir": str(folder),
            }

        shown = [_short(x) if x.startswith("reward.scorer") else x for x in reward]
        name = f"{recipe} {scenario} seed {seed} {' '.join(shown)}"
        info = self._cached("train", name, key, compute)
        if info.get("eval") is None and self.peek:
            known = next((m for m in self.missing if m.key == key), None)
            if known is None:
                known = PlannedRun(name, key, recipe, scenario, seed, overrides, list(reward))
                self.missing.append(known)
            known.rows.extend(rows)
        return info

    def controller(
        self, name: str, scenario: str, seconds: float | None = None, series: bool = False
    ) -> dict:
        """Mean evaluation metrics of a rule-based controller on the training protocol (with
        ``series``: also the mask activation, queue and ATT over time, under ``"series"``)."""
        from recipes.config import compose_config
        from recipes.mappo import evaluate_controller

        b = self.budget
        horizon = seconds or b.seconds
        overrides = [f"env.scenario={scenario}", f"env.horizon={horizon}"]
        code = self.code_all if series else self.code_env  # the series reads c2t_reward's mask
        key = _digest("controller", name, overrides, b.eval_seeds, series, code)

        def compute(folder: Path) -> dict:
            cfg = compose_config([*overrides, "reward=ext"])
            ev = evaluate_controller(name, cfg, list(b.eval_seeds), with_series=series)
            return {"eval": ev}

        return self._cached("eval", f"{name} {scenario} {horizon:g} s", key, compute)["eval"]

    def policy_eval(
        self, run: dict, scenario: str, seconds: float | None = None, series: bool = False
    ) -> dict:
        """A trained policy (``run`` from :meth:`train`) evaluated on another scenario or
        horizon (``series`` as in :meth:`controller`); ``{"error": ...}`` where its
        observations do not fit the scenario."""
        from recipes.config import compose_config
        from recipes.mappo import evaluate_policy

        b = self.budget
        horizon = seconds or b.seconds
        key = _digest(
            "policy_eval", run["dir"], scenario, horizon, b.eval_seeds, series, self.code_all
        )

        def compute(folder: Path) -> dict:
            overrides = [*run["overrides"], f"env.scenario={scenario}", f"env.horizon={horizon}"]
            cfg = compose_config(overrides)
            try:
                # the shared weights in a policy built for this scenario's agents
                policy = self._policy(run, cfg)
                ev = evaluate_policy(policy, cfg, list(b.eval_seeds), with_series=series)
                return {"eval": ev}
            except (RuntimeError, ValueError) as exc:  # the observation sizes differ
                return {"eval": {"error": f"{type(exc).__name__}: {str(exc)[:160]}"}}

        name = f"policy of {Path(run['dir']).name} on {scenario} {horizon:g} s"
        return self._cached("eval", name, key, compute)["eval"]

    def _policy(self, run: dict, cfg):
        """The trained policy of ``run`` rebuilt for the env of ``cfg`` (its agents may differ
        in number: MAPPO's actor shares its weights over agents)."""
        from recipes.mappo import load_policy

        key = (run["dir"], cfg.env.scenario)
        if key not in self._policies:
            ckpt = Path(run["dir"]) / "checkpoint.pt"
            # the reward's statistics are per agent of the training's scenario: not loaded
            loaded = load_policy(ckpt, scenario=cfg.env.scenario, with_mix=False)
            self._policies[key] = loaded.policy
        return self._policies[key]


# ----------------------------------------------------------------------------- tables
def _cell(values: list[float | None], digits: int = 2) -> str:
    mean, std = mean_std(values)
    if math.isnan(mean):
        return "n/a"
    return f"{mean:.{digits}f}" if len(values) == 1 else f"{mean:.{digits}f} ± {std:.{digits}f}"


def _paper(value: Any) -> str:
    return "" if value is None else (f"{value:g}" if isinstance(value, float) else str(value))


def _rows_mean(runs: list[dict], keys=METRICS) -> dict[str, list]:
    return {k: [r.get(k) for r in runs] for k in keys}


@dataclass
class SuiteResult:
    """What one suite produced: markdown tables, JSON rows and figure paths."""

    name: str
    tables: list[list[str]]
    rows: list[dict]
    figures: list[Path] = field(default_factory=list)


def _table(header: list[str], body: list[list[str]]) -> list[str]:
    return [
        "| " + " | ".join(header) + " |",
        "|" + "|".join("---" for _ in header) + "|",
        *("| " + " | ".join(row) + " |" for row in body),
    ]


def _dqn_available(r: Runner) -> bool:
    return r.rl_baselines and importlib.util.find_spec("recipes.dqn") is not None


def _c2t(scorer) -> list[str]:
    return ["reward=c2t", f"reward.scorer={scorer.scorer_path}"]


def suite_main(r: Runner, seeds: tuple[int, ...]) -> SuiteResult:
    """Table main_jh: every method on every main scenario, mean +- std over seeds."""
    return render_main(r, rows_main(r, seeds), seeds)


def _paper_cell(paper: tuple | list | None) -> str:
    """The paper's figures of a row as its table shows them (``95 / 22.6 / 38.4``; none: blank)."""
    return " / ".join(f"{x:g}" for x in paper) if paper else ""


def _main_seed_free(row: dict) -> bool:
    """Whether a main row is a controller's, one evaluation whatever the seeds."""
    return row["method"] in CONTROLLERS


def _scale_seed_free(row: dict) -> bool:
    """Whether a scale row is MaxPressure's, one evaluation whatever the seeds."""
    return row["method"] == "MaxPressure"


def _trainings(
    r: Runner, scenario: str, methods: tuple[str, ...]
) -> dict[str, tuple[list[str], str]]:
    """The training of each of ``methods`` that ``r`` runs: label -> (the reward and algo
    overrides, the recipe). The scenario's scorer is made only where a C2T method needs it."""
    wanted = [m for m in methods if r.wants(m)]
    scorer = r.scorer(scenario) if set(wanted) & C2T_METHODS else None
    out = {}
    for label in wanted:
        reward = _c2t(scorer) if label in C2T_METHODS else ["reward=ext"]
        algo = RL_BASELINES.get(label) or RL_C2T.get(label)
        out[label] = ([f"algo={algo}", *reward], "dqn") if algo else (reward, "mappo")
    return out


def rows_main(r: Runner, seeds: tuple[int, ...]) -> list[dict]:
    """The main suite's rows, ``{scenario, method, runs, paper}``: ``runs`` one evaluation
    per seed (one in all for a controller)."""
    rows = []
    for scenario in r.scenarios.main:
        methods: dict[str, list[dict]] = {}
        for label, name in CONTROLLERS.items():
            methods[label] = [r.controller(name, scenario)]
        for label, (overrides, recipe) in _trainings(r, scenario, MAIN_METHODS).items():
            methods[label] = [
                r.train(scenario, s, overrides, recipe=recipe, rows=((scenario, label),))["eval"]
                for s in seeds
            ]
        for label, runs in methods.items():
            paper = PAPER_MAIN.get(scenario, {}).get(
                {"MAPPO ext": "ext", "MAPPO c2t": "c2t"}.get(label, "")
            )
            row = {"scenario": scenario, "method": label, "runs": runs, "paper": paper}
            if not _main_seed_free(row):
                row["seeds"] = list(seeds)  # a run per seed (rows combined may differ in them)
            rows.append(row)
    return rows


def render_main(r: Runner, rows: list[dict], seeds: tuple[int, ...]) -> SuiteResult:
    """The main suite's table from its rows (``{scenario, method, runs, paper}``)."""
    header = [
        "scenario",
        "method",
        "seeds",
        *(HEAD[k] for k in METRICS),
        "paper ATT / AQL / AWT",
    ]
    body = []
    for row in rows:
        values = _rows_mean(row["runs"])
        paper = row["paper"]
        body.append(
            [
                row["scenario"],
                row["method"],
                "-" if _main_seed_free(row) else str(len(row["runs"])),
                *(_cell(values[k]) for k in METRICS),
                _paper_cell(paper),
            ]
        )
    figure = r.out / f"{r.key('main')}.png"
    plot_main(rows, figure, f"Table main_jh: mean and std over seeds (budget {r.budget_name})")
    return SuiteResult("main", [_table(header, body)], rows, [figure])


def suite_scale(r: Runner, seeds: tuple[int, ...]) -> SuiteResult:
    """Table main_ny: MAPPO (and Advanced-CoLight) on the large networks, plus zero-shot."""
    return render_scale(r, rows_scale(r, seeds), seeds)


def rows_scale(r: Runner, seeds: tuple[int, ...]) -> list[dict]:
    """The scale suite's rows, ``{scenario, method, runs, paper}``: ``runs`` one evaluation
    per seed (one in all for MaxPressure); a zero-shot row's runs are the main suite's first
    scenario's policies of those seeds evaluated here (an ``{"error"}`` run where a policy's
    observations do not fit the network)."""
    source = r.scenarios.main[0]
    zero = {}  # the source's policies, for the zero-shot rows (with their MAPPO rows)

    def zero_rows(reward: str) -> tuple[tuple, ...]:
        return tuple((sc, f"MAPPO {reward}, zero-shot from {source}") for sc in r.scenarios.scale)

    if r.wants("MAPPO ext"):
        zero["ext"] = [r.train(source, s, ["reward=ext"], rows=zero_rows("ext")) for s in seeds]
    if r.wants("MAPPO c2t"):
        src_scorer = r.scorer(source)
        zero["c2t"] = [r.train(source, s, _c2t(src_scorer), rows=zero_rows("c2t")) for s in seeds]
    rows = []
    for scenario in r.scenarios.scale:
        methods: dict[str, list[dict]] = {"MaxPressure": [r.controller("maxpressure", scenario)]}
        # the paper's New York rows: Advanced-CoLight, and C2T on top
        for label, (overrides, recipe) in _trainings(r, scenario, SCALE_METHODS).items():
            methods[label] = [
                r.train(scenario, s, overrides, recipe=recipe, rows=((scenario, label),))["eval"]
                for s in seeds
            ]
        for reward, runs in zero.items():
            methods[f"MAPPO {reward}, zero-shot from {source}"] = [
                None if run["eval"] is None else r.policy_eval(run, scenario)  # None: not cached
                for run in runs
            ]
        for label, runs in methods.items():
            row = {
                "scenario": scenario,
                "method": label,
                "runs": runs,
                "paper": PAPER_SCALE.get(label),
            }
            if not _scale_seed_free(row):
                row["seeds"] = list(seeds)  # a run per seed (rows combined may differ in them)
            rows.append(row)
    return rows


def render_scale(r: Runner, rows: list[dict], seeds: tuple[int, ...]) -> SuiteResult:
    """The scale suite's table from its rows (``{scenario, method, runs, paper}``); a row whose
    runs failed shows the first error beside its method and n/a for its metrics."""
    keys = ("att", "aql", "awt", "ttc_p10", "harsh_brakes_per_km", "oscillation")
    header = ["scenario", "method", "seeds", *(HEAD[k] for k in keys), "paper ATT/AQL/AWT"]
    body = []
    for row in rows:
        runs, label = row["runs"], row["method"]
        errors = [run["error"] for run in runs if "error" in run]
        if errors:
            cells = ["n/a"] * len(keys)
            label = f"{label} ({errors[0]})"
        else:
            v = _rows_mean(runs, keys)
            cells = [_cell(v[k]) for k in keys]
        n_runs = "-" if _scale_seed_free(row) else str(len(runs))
        body.append([row["scenario"], label, n_runs, *cells, _paper_cell(row.get("paper"))])
    return SuiteResult("scale", [_table(header, body)], rows)


def frames_to_reach(history: list[dict], threshold: float) -> int | None:
    """The first evaluation's frames at which ``eval/att`` <= ``threshold`` (None: never)."""
    for row in history:
        att = row.get("eval/att")
        if att is not None and att <= threshold:
            return int(row["frames"])
    return None


def _transfer_arms(r: Runner) -> tuple[Any, dict[str, list[str]]]:
    """The target's scorer stages and the transfer arms' reward overrides (label -> them)."""
    source, target = r.scenarios.transfer
    src = r.scorer(source)
    tgt = r.scorer(target)
    # the arms :meth:`Runner.wants` (the fine-tune computed only for its own)
    wanted = {label: arm for label, arm in TRANSFER_REWARDS.items() if r.wants(label)}
    return tgt, {label: arm(r, src, tgt) for label, arm in wanted.items()}


def trainings_transfer(
    r: Runner, seeds: tuple[int, ...], arms: dict[str, list[str]] | None = None
) -> dict[str, list[dict]]:
    """The transfer suite's trainings on the target scenario: arm -> a run per seed (``arms``:
    :func:`_transfer_arms`' overrides, looked up when not given)."""
    target = r.scenarios.transfer[1]
    arms = _transfer_arms(r)[1] if arms is None else arms
    return {
        label: [r.train(target, s, reward, rows=((label,),)) for s in seeds]
        for label, reward in arms.items()
    }


def suite_transfer(r: Runner, seeds: tuple[int, ...]) -> SuiteResult:
    """Table transfer: the source scenario's scorer on the target scenario."""
    source, target = r.scenarios.transfer
    tgt, arms = _transfer_arms(r)
    trained = trainings_transfer(r, seeds, arms)
    threshold = r.controller("maxpressure", target)["att"]
    # the stricter one: what ext-only reaches with the whole budget (mean over seeds), so the
    # column reads "frames to match ext-only's final ATT" (MaxPressure's is passed early);
    # None where --methods leaves ext-only out
    strict = (
        mean_std([run["eval"].get("att") for run in trained["ext-only"]])[0]
        if "ext-only" in trained
        else None
    )
    agreement = transfer_agreement(tgt, arms, r.budget.transfer_fraction)
    header = [
        "method",
        "ATT (s)",
        "AQL",
        "AWT (s)",
        "frames to ATT <= threshold",
        "frames to ext-only's ATT",
        "target AUC / Spearman",
        "paper",
    ]

    def steps(reach: list[int | None]) -> str:
        reached = [x for x in reach if x is not None]
        return (
            f"{_cell(reached, 0)} ({len(reached)}/{len(reach)} seeds)" if reached else "not reached"
        )

    body, rows = [], []
    for label, runs in trained.items():
        v = _rows_mean([run["eval"] for run in runs])
        reach = [frames_to_reach(run["history"], threshold) for run in runs]
        reach_strict = [
            None if strict is None else frames_to_reach(run["history"], strict) for run in runs
        ]
        paper = PAPER_TRANSFER.get(label)
        body.append(
            [
                label,
                _cell(v["att"]),
                _cell(v["aql"]),
                _cell(v["awt"]),
                steps(reach),
                "n/a (ext-only not run)" if strict is None else steps(reach_strict),
                _agreement_cell(agreement.get(label)),
                " / ".join(_paper(x) for x in paper) if paper else "",
            ]
        )
        rows.append(
            {
                "method": label,
                "runs": [x["eval"] for x in runs],
                "frames_to": reach,
                "frames_to_ext_att": reach_strict,
                "target_agreement": agreement.get(label),
            }
        )
    note = [
        f"Source scorer: {source}; RL on {target}; C2T (1% prefs): the source scorer "
        f"fine-tuned on {r.budget.transfer_fraction:g} of the target's decisive labels; fusion: "
        f"0.5 source + 0.5 target scorer. Threshold: MaxPressure's ATT on {target}, "
        f"{threshold:.1f} s (evaluated every {r.budget.eval_every} iterations); ext-only's ATT: "
        "its final ATT, the mean over seeds"
        f"{' (not run: --methods)' if strict is None else f' ({strict:.1f} s)'}. Frames: the "
        "mean over the seeds that reached it. Target AUC / "
        f"Spearman: each arm's scorer on the {target} pairs held out of the target scorer's fit "
        f"and of the fine-tune ({_held_out_size(agreement)} pairs, rubric labels)."
    ]
    return SuiteResult("transfer", [note, _table(header, body)], rows)


def transfer_agreement(tgt, arms: dict[str, list[str]], fraction: float | None) -> dict[str, dict]:
    """Offline agreement of each transfer arm's scorer with the target's preference labels.

    ``tgt``: the target's :class:`recipes.pipeline.ScorerStages`; ``arms``: each arm's reward
    overrides (its ``reward.scorer`` or ``reward.scorers`` files are the scorers compared).

    Every arm is scored on the same pairs: the target scorer's validation pairs (its own
    seeded split, :func:`c2t_reward.distil.scorer.split_pairs`) less the decisive labels the
    fine-tune saw (:func:`c2t_reward.distil.preferences.fraction_rows` of ``fraction``;
    ``None``: none left out), so none of the scorers was fitted on them. The fusion arm is the
    weighted sum of its scorers' raw scores (``reward.scorer_weights``, what the training feeds
    the normalisation; both loaded by :func:`recipes.mappo.load_scorer`, as the training does).
    ``ext-only`` has no scorer.

    Returns:
        ``{arm: {"auc", "spearman", "n_pairs"}}`` for the arms with a scorer.
    """
    import numpy as np

    from c2t_reward.distil.preferences import fraction_rows
    from recipes.config import compose_config
    from recipes.mappo import load_scorer

    pairs, obs_a, obs_b, val = target_pairs(tgt)
    held = val if fraction is None else np.setdiff1d(val, fraction_rows(len(pairs), fraction, 0))
    if len(held) == 0:
        return {}

    def scorer_of(overrides: list[str]):
        """The scorer (or fusion) the arm's training rewards with; ``None`` without one."""
        reward = compose_config(overrides).reward
        return load_scorer(reward) if reward.get("scorer") or reward.get("scorers") else None

    out: dict[str, dict] = {}
    for label, overrides in arms.items():
        scorer = scorer_of(overrides)
        if scorer is None:
            continue
        auc, rho = agreement(scorer, pairs, obs_a, obs_b, held)
        out[label] = {"auc": auc, "spearman": rho, "n_pairs": len(held)}
    return out


def target_pairs(tgt):
    """The target's decisive preference pairs in its scorer's caption variant, their
    observation ids and the target scorer's validation pairs (``(pairs, obs_a, obs_b, val)``:
    the split :func:`c2t_reward.distil.scorer.fit` made). ``tgt``: its
    :class:`recipes.pipeline.ScorerStages`."""
    from c2t_reward.distil.preferences import preference_pairs
    from c2t_reward.distil.scorer import Scorer, observation_table, split_pairs
    from c2t_reward.observe.buffer import ObservationBuffer
    from c2t_reward.prefer.labels import LabelSet

    cfg = Scorer.load(tgt.scorer_path).config
    pairs = preference_pairs(
        ObservationBuffer.load(tgt.buffer_path),
        LabelSet.load(tgt.labels_path),
        cfg.caption_variant if cfg.uses_captions else None,
    )
    _, _, obs_a, obs_b = observation_table(
        pairs.records_a, pairs.records_b, pairs.captions_a, pairs.captions_b
    )
    _, val = split_pairs(obs_a, obs_b, cfg.val_fraction, cfg.seed)
    return pairs, obs_a, obs_b, val


def agreement(scorer, pairs, obs_a, obs_b, rows) -> tuple[float, float]:
    """``(AUC, Spearman)`` of ``scorer`` (anything with ``score(records)``) on the ``rows`` of
    :func:`target_pairs`'s pairs (:func:`c2t_reward.distil.scorer.preference_metrics`)."""
    from c2t_reward.distil.scorer import preference_metrics

    m = preference_metrics(
        scorer.score(pairs.records_a[rows]),
        scorer.score(pairs.records_b[rows]),
        pairs.labels[rows],
        obs_a[rows],
        obs_b[rows],
    )
    return m["auc"], m["spearman"]


def _agreement_cell(a: dict | None) -> str:
    return "" if a is None else f"{a['auc']:.3f} / {a['spearman']:.3f}"


def _held_out_size(agreement: dict[str, dict]) -> int:
    return next(iter(agreement.values()))["n_pairs"] if agreement else 0


def _fine_tuned(r: Runner, src, tgt) -> list[str]:
    """The source scorer fine-tuned on a seeded fraction of the target's decisive labels (the
    paper's "1 % of preferences relabelled"; ``SuiteBudget.transfer_fraction``)."""
    fraction = r.budget.transfer_fraction
    key = _digest("finetune", src.scorer_key, tgt.scorer_key, fraction, r.code_all)

    def compute(folder: Path) -> dict:
        from c2t_reward.distil.preferences import fit_labels
        from c2t_reward.distil.scorer import Scorer
        from c2t_reward.observe.buffer import ObservationBuffer
        from c2t_reward.prefer.labels import LabelSet

        buffer = ObservationBuffer.load(tgt.buffer_path)
        labels = LabelSet.load(tgt.labels_path)
        init = Scorer.load(src.scorer_path)
        result = fit_labels(buffer, labels, init=init, fraction=fraction, fraction_seed=0)
        result.scorer.save(folder / "scorer.pt")
        return {"path": str(folder / "scorer.pt"), "metrics": result.metrics}

    info = r._cached("scorer", f"fine-tune on {fraction:g} of the target's labels", key, compute)
    r._used_scorer(info["path"])
    return ["reward=c2t", f"reward.scorer={info['path']}"]


def _fusion(src, tgt) -> list[str]:
    """The 50/50 fusion of the source and target scorers (``conf/reward/c2t_fusion.yaml``)."""
    return ["reward=c2t_fusion", f"reward.scorers=['{src.scorer_path}','{tgt.scorer_path}']"]


def suite_stress(r: Runner, seeds: tuple[int, ...]) -> SuiteResult:
    """Table stress: the surge and 24 h variants of each stress scenario, and the safety mask's
    activation and the queues over time (a figure per scenario)."""
    header = [
        "setting",
        "method",
        "ATT (s)",
        "AWT (s)",
        "oscillation",
        "TTC P10 (s)",
        "mask active",
        "paper ATT/AWT/osc.",
    ]
    body, rows, figures = [], [], []
    b = r.budget
    for scenario, policies in trainings_stress(r, seeds).items():
        panels: dict[str, dict[str, list[dict]]] = {}
        for setting, seconds in (("surge", b.surge_seconds), ("24h", b.day_seconds)):
            variant = f"{scenario}_{setting}"
            methods = {
                "FixedTime": [r.controller("fixedtime", variant, seconds, series=True)],
                "MaxPressure": [r.controller("maxpressure", variant, seconds, series=True)],
            }
            for label, runs in policies.items():
                methods[label] = [r.policy_eval(run, variant, seconds, series=True) for run in runs]
            panels[f"{variant} ({seconds:g} s)"] = methods
            for label, runs in methods.items():
                v = _rows_mean(runs)
                mask = [_overall_mask_rate(run.get("series")) for run in runs]
                paper = PAPER_STRESS.get((setting, label))
                body.append(
                    [
                        f"{variant} ({seconds:g} s)",
                        label,
                        _cell(v["att"]),
                        _cell(v["awt"]),
                        _cell(v["oscillation"]),
                        _cell(v["ttc_p10"]),
                        _cell(mask, 3),
                        _paper_cell(paper),
                    ]
                )
                # the binned series stay in the cache and the figure: the rows (results JSON)
                # keep each run's metrics and its overall mask activation
                kept = [
                    {**{k: v for k, v in run.items() if k != "series"}, "mask_active": m}
                    for run, m in zip(runs, mask, strict=True)
                ]
                rows.append({"setting": variant, "method": label, "runs": kept, "paper": paper})
        figure = r.out / f"stress_{scenario}.png"
        plot_series(panels, figure, f"{scenario}: stress variants ({_n_seeds(seeds)})")
        figures.append(figure)
    note = [
        "mask active: the share of (intersection, decision) pairs where the safety mask (TTC "
        "P10 below reward.ttc_min or a harsh acceleration) was on, over the episode."
    ]
    return SuiteResult("stress", [note, _table(header, body)], rows, figures)


def trainings_stress(r: Runner, seeds: tuple[int, ...]) -> dict[str, dict[str, list[dict]]]:
    """The stress suite's trainings (the main suite's MAPPO runs on each stress scenario, which
    the stress variants evaluate): scenario -> {label: a run per seed}."""
    out: dict[str, dict[str, list[dict]]] = {}
    for scenario in r.scenarios.stress:
        arms = {"MAPPO ext": ["reward=ext"], "MAPPO c2t": _c2t(r.scorer(scenario))}
        out[scenario] = {
            label: [r.train(scenario, s, reward, rows=((scenario, label),)) for s in seeds]
            for label, reward in arms.items()
        }
    return out


def _overall_mask_rate(series: dict | None) -> float | None:
    """The episode's mask activation from its binned series (decision-weighted)."""
    if not series:
        return None
    rates, counts = series.get("mask_rate", []), series.get("decisions", [])
    pairs = [(x, n) for x, n in zip(rates, counts, strict=False) if n and x == x]
    total = sum(n for _, n in pairs)
    return sum(x * n for x, n in pairs) / total if total else None


def suite_ablation(r: Runner, seeds: tuple[int, ...]) -> SuiteResult:
    """Figure ablation_bars: the C2T reward with one part removed at a time."""
    return render_ablation(r, rows_ablation(r, seeds), seeds)


def _ablation_arms(r: Runner, scenario: str) -> dict[str, list[str]]:
    """The ablation's arms on ``scenario``: label -> the reward overrides (its scorer's)."""
    scorer = r.scorer(scenario)
    arms = {"MAPPO ext": ["reward=ext"]}
    arms.update(
        {
            label: [*over[:1], f"reward.scorer={scorer.scorer_path}", *over[1:]]
            for label, over in ABLATIONS.items()
        }
    )
    return arms


def rows_ablation(r: Runner, seeds: tuple[int, ...]) -> list[dict]:
    """The ablation's rows, ``{scenario, arm, runs, seeds}``: ``runs`` one evaluation per seed
    (the arms :meth:`Runner.wants`, in the figure's order)."""
    scenario = r.scenarios.ablation
    arms = {label: over for label, over in _ablation_arms(r, scenario).items() if r.wants(label)}
    return [
        {
            "scenario": scenario,
            "arm": label,
            "runs": [r.train(scenario, s, reward, rows=((label,),))["eval"] for s in seeds],
            "seeds": list(seeds),
        }
        for label, reward in arms.items()
    ]


def render_ablation(r: Runner, rows: list[dict], seeds: tuple[int, ...]) -> SuiteResult:
    """The ablation's table and bar chart from its rows (``{arm, runs}``, a run per seed)."""
    keys = ("att", "awt", "ttc_p10", "harsh_brakes_per_km", "oscillation")
    header = ["arm", "seeds", *(HEAD[k] for k in keys)]
    body = []
    for row in rows:
        v = _rows_mean(row["runs"], keys)
        body.append([row["arm"], str(len(row["runs"])), *(_cell(v[k]) for k in keys)])
    figure = r.out / f"{r.key('ablation')}.png"
    scenario = r.scenarios.ablation
    plot_bars(rows, keys[:3], figure, f"C2T ablation on {scenario} ({_n_seeds(seeds)})")
    return SuiteResult("ablation", [_table(header, body)], rows, [figure])


def suite_captions(r: Runner, seeds: tuple[int, ...]) -> SuiteResult:
    """Table caption_ablation: scorer variants, offline agreement and downstream control."""
    header = ["model", "AUC", "Spearman", "ATT (s)", "AWT (s)", "paper AUC/Spearman/ATT/AWT"]
    body, rows = [], []
    trained = trainings_captions(r, seeds)
    for label, (scorer, trainings) in trained.items():
        options = CAPTION_ARMS[label]
        runs = [run["eval"] for run in trainings]
        v = _rows_mean(runs, ("att", "awt"))
        auc, rho = scorer.metrics.get("val_auc"), scorer.metrics.get("val_spearman")
        paper = PAPER_CAPTIONS.get(label)
        body.append(
            [
                label,
                "n/a" if auc is None else f"{auc:.3f}",
                "n/a" if rho is None else f"{rho:.3f}",
                _cell(v["att"]),
                _cell(v["awt"]),
                _paper_cell(paper),
            ]
        )
        rows.append({"model": label, "options": options, "auc": auc, "spearman": rho, "runs": runs})
    note = [
        "Offline figures on the held-out pairs of the scorer's own fit; downstream runs use the "
        "full C2T reward (`reward=c2t`) with each scorer. The default scorer is the fusion "
        "model on full captions, so the Fusion row repeats C2T (full): the paper does not say "
        "what else tells its two rows apart."
    ]
    return SuiteResult("captions", [note, _table(header, body)], rows)


def trainings_captions(r: Runner, seeds: tuple[int, ...]) -> dict[str, tuple[Any, list[dict]]]:
    """The caption ablation's trainings (the C2T reward with each arm's scorer): arm -> (its
    scorer stages, a run per seed), for the arms :meth:`Runner.wants`."""
    scenario = r.scenarios.captions
    out = {}
    for label, options in CAPTION_ARMS.items():
        if not r.wants(label):
            continue
        scorer = r.scorer(scenario, options)
        runs = [r.train(scenario, s, _c2t(scorer), rows=((label,),)) for s in seeds]
        out[label] = (scorer, runs)
    return out


def suite_curves(r: Runner, seeds: tuple[int, ...]) -> SuiteResult:
    """Figure curves: ATT and TTC P10 against frames for ext and c2t (the main suite's runs)."""
    return render_curves(r, rows_curves(r, seeds), seeds)


def rows_curves(r: Runner, seeds: tuple[int, ...]) -> list[dict]:
    """The curves suite's rows, ``{scenario, reward, points}``: ``points`` the evaluations
    during training of each seed."""
    rows = []
    for scenario in r.scenarios.main:
        scorer = r.scorer(scenario)
        curves = {
            reward: [
                r.train(scenario, s, over, rows=((scenario, reward),))["history"] for s in seeds
            ]
            for reward, over in (("ext", ["reward=ext"]), ("c2t", _c2t(scorer)))
        }
        for reward, histories in curves.items():
            points = [
                None if hist is None else [h for h in hist if h.get("eval/att") is not None]
                for hist in histories  # None: a training :attr:`Runner.peek` did not find
            ]
            rows.append({"scenario": scenario, "reward": reward, "points": points})
    return rows


def render_curves(r: Runner, rows: list[dict], seeds: tuple[int, ...]) -> SuiteResult:
    """The curves suite's table and a figure per scenario from its rows (``{scenario, reward,
    points}``, ``points`` a list of evaluations per seed)."""
    body, figures = [], []
    scenarios = list(dict.fromkeys(row["scenario"] for row in rows))
    for scenario in scenarios:
        curves = {row["reward"]: row["points"] for row in rows if row["scenario"] == scenario}
        figure = r.out / f"curves_{scenario}.png"
        plot_curves(curves, figure, f"{scenario}: evaluation during training ({_n_seeds(seeds)})")
        figures.append(figure)
        for reward, points in curves.items():
            last = [p[-1] for p in points if p]
            body.append(
                [
                    scenario,
                    reward,
                    str(len(points[0]) if points else 0),
                    _cell([x.get("eval/att") for x in last]),
                    _cell([x.get("eval/ttc_p10") for x in last]),
                ]
            )
    header = ["scenario", "reward", "evaluations", "final ATT (s)", "final TTC P10 (s)"]
    return SuiteResult("curves", [_table(header, body)], rows, figures)


SUITE_FUNCS = {
    "main": suite_main,
    "scale": suite_scale,
    "transfer": suite_transfer,
    "stress": suite_stress,
    "ablation": suite_ablation,
    "captions": suite_captions,
    "curves": suite_curves,
}


# ----------------------------------------------------------------------------- stored seeds
@dataclass(frozen=True)
class Combinable:
    """A suite whose rows hold one run per training seed, so that a stored run of it can add
    its seeds to this one's (``--combine-with``)."""

    ident: tuple[str, ...]  # the row fields that name a row
    runs_key: str  # the row field holding its per-seed runs
    compared: tuple[str, ...] | None  # the keys of a run that must agree (prefixes; None: all)
    rows: Callable[[Runner, tuple[int, ...]], list[dict]]  # the suite's rows at some seeds
    render: Callable[[Runner, list[dict], tuple[int, ...]], SuiteResult]  # its tables from rows
    method: Callable[[dict], str]  # the row's method (what --methods names), or arm
    order: tuple[str, ...]  # the rows' places in the table's order, per scenario
    seed_free: Callable[[dict], bool] = lambda row: False  # one run whatever the seeds
    place: Callable[[dict], str] | None = None  # the row's entry of ``order`` (None: method)

    def name(self, row: dict) -> tuple:
        """The row's name (its ``ident`` fields)."""
        return tuple(row.get(k) for k in self.ident)

    def label(self, row: dict) -> str:
        """The row's name as the messages show it."""
        return " ".join(map(str, self.name(row)))

    def rank(self, row: dict) -> int:
        """The row's place among its scenario's rows (unknown ones last)."""
        place = (self.place or self.method)(row)
        return self.order.index(place) if place in self.order else len(self.order)


COMBINABLE = {
    "main": Combinable(
        ("scenario", "method"),
        "runs",
        None,
        rows_main,
        render_main,
        lambda row: row["method"],
        (*CONTROLLERS, *MAIN_METHODS),
        _main_seed_free,
    ),
    "scale": Combinable(
        ("scenario", "method"),
        "runs",
        None,
        rows_scale,
        render_scale,
        lambda row: row["method"].split(",")[0],  # a zero-shot row follows its MAPPO training
        ("MaxPressure", *SCALE_METHODS, "MAPPO ext, zero-shot", "MAPPO c2t, zero-shot"),
        _scale_seed_free,
        lambda row: row["method"].split(" from ")[0],
    ),
    "ablation": Combinable(
        ("arm",),
        "runs",
        None,
        rows_ablation,
        render_ablation,
        lambda row: row["arm"],
        ("MAPPO ext", *ABLATIONS),
    ),
    "curves": Combinable(
        ("scenario", "reward"),
        "points",
        ("frames", "eval/"),
        rows_curves,
        render_curves,
        lambda row: f"MAPPO {row['reward']}",
        ("MAPPO ext", "MAPPO c2t"),
    ),
}


#: Every suite whose trainings :func:`plan_suites` lists (and ``--jobs`` trains in processes of
#: their own): the :data:`COMBINABLE` suites' rows ask for theirs; for the others, the function
#: that asks for them (the suite itself then only evaluates and tabulates).
PLANNABLE: dict[str, Callable[[Runner, tuple[int, ...]], Any]] = {
    **{name: how.rows for name, how in COMBINABLE.items()},
    "transfer": trainings_transfer,
    "stress": trainings_stress,
    "captions": trainings_captions,
}


def _row_seeds(row: dict, seeds: tuple[int, ...]) -> tuple[int, ...]:
    """The training seeds of ``row``'s runs: its own ``seeds`` field where it has one (rows
    combined from runs of different seeds), else the run's ``seeds``."""
    return tuple(int(x) for x in row.get("seeds") or seeds)


def drop_missing(how: Combinable, rows: list[dict], seeds: tuple[int, ...]) -> list[dict]:
    """``rows`` without the trainings :attr:`Runner.peek` did not find (None runs), each kept
    row with the seeds of the runs it still holds; rows left with no run are dropped."""
    out = []
    for row in rows:
        if how.seed_free(row):
            out.append(row)
            continue
        kept = [
            (seed, run)
            for seed, run in zip(_row_seeds(row, seeds), row[how.runs_key], strict=True)
            if run is not None
        ]
        if kept:
            out.append(
                {**row, how.runs_key: [run for _, run in kept], "seeds": [s for s, _ in kept]}
            )
    return out


def _scenario_names(field_value: str | tuple[str, ...]) -> tuple[str, ...]:
    """A :class:`SuiteScenarios` field as a tuple of scenario names (``ablation`` holds one)."""
    return (field_value,) if isinstance(field_value, str) else tuple(field_value)


#: The option that sets each :data:`SUITE_SCENARIOS` field (a suite key's ``-<scenario>`` part).
SCENARIO_OPTIONS = {
    "main": "--main-scenarios",
    "scale": "--scale-scenarios",
    "ablation": "--ablation-scenario",
}


def _other_scenarios_hint(folder: Path, suite: str, r: Runner) -> str:
    """What ``--combine-with`` could have meant when ``folder`` holds suite ``suite``'s runs on
    other scenarios only (``paper_suite_scale-newyork_16x3.json``, or the default run's
    ``paper_suite_main.json`` when this run picked other scenarios): the option that picks each,
    and, where this run's scenarios are part of a stored run's, how to train them for it."""
    field_name = SUITE_SCENARIOS[suite]
    option = SCENARIO_OPTIONS.get(field_name)
    if option is None:
        return ""
    default = _scenario_names(getattr(SCENARIOS[r.budget_name], field_name))
    found: dict[str, tuple[str, ...]] = {}
    for path in [*folder.glob(f"paper_suite_{suite}*.json"), *folder.glob(f"{suite}*.json")]:
        name = path.stem.removeprefix("paper_suite_")
        if name == suite:
            found[name] = default
        elif name.startswith(f"{suite}-"):
            found[name] = tuple(name.split("-", 1)[1].split("+"))
    if not found:
        return ""
    picks = [
        f"{name} ({option} {' '.join(found[name])}" + (", its default)" if name == suite else ")")
        for name in sorted(found)
    ]
    hint = (
        f"; it holds suite {suite}'s runs on other scenarios than this run's: "
        f"{', '.join(picks)}; pass that option to combine with one"
    )
    ours = set(_scenario_names(getattr(r.scenarios, field_name)))
    wider = [name for name in sorted(found) if ours < set(found[name])]
    if wider:
        hint += (
            f". To train some of {wider[0]}'s scenarios for it, leave out --combine-with here, "
            f"then write the tables with its {option} (and --from-cache --combine-with)"
        )
    return hint


@dataclass
class StoredRun:
    """A suite's earlier run (its results JSON), whose seeds are added to this run's."""

    path: Path
    data: dict
    # its rows that this run's replace (--replace-stored; :meth:`without`), out of ``data``
    replaceable: list[dict] = field(default_factory=list)

    @classmethod
    def find(cls, where: Path, key: str, r: Runner, suite: str) -> StoredRun:
        """``where``'s results of suite ``key`` (``paper_suite_<key>.json`` in a results folder,
        or ``<key>.json`` in a suite's ``--out``), refused unless it is the same suite at the same
        budget; nothing is run before this is known."""
        if suite not in COMBINABLE:
            raise SuiteError(
                f"--combine-with: suite {suite} has no per-seed runs to combine; it works for "
                f"{', '.join(COMBINABLE)}"
            )
        names = [f"paper_suite_{key}.json", f"{key}.json"] if where.is_dir() else [where.name]
        folder = where if where.is_dir() else where.parent
        path = next((folder / n for n in names if (folder / n).is_file()), None)
        if path is None:
            raise SuiteError(
                f"--combine-with: no {' or '.join(names)} in {folder}"
                + _other_scenarios_hint(folder, suite, r)
            )
        try:
            data = json.loads(path.read_text())
        except json.JSONDecodeError as exc:
            raise SuiteError(f"--combine-with: {path} is not JSON ({exc})") from exc
        ours = json.loads(json.dumps(asdict(r.budget)))
        for field_name, want in (
            ("suite", suite),
            ("budget", r.budget_name),
            ("budget_settings", ours),
        ):
            if data.get(field_name) != want:
                raise SuiteError(
                    f"--combine-with: {path} field {field_name!r} is {data.get(field_name)!r}, "
                    f"expected {want!r} (only runs of the same suite and budget combine)"
                )
        if not isinstance(data.get("seeds"), list) or not isinstance(data.get("rows"), list):
            raise SuiteError(f"--combine-with: {path} lacks the 'seeds' and 'rows' lists")
        return cls(path, data)

    def without(
        self, suite: str, methods: tuple[str, ...], scenarios: tuple[str, ...]
    ) -> StoredRun:
        """This stored run with its rows of ``methods`` (:attr:`Combinable.method`) on
        ``scenarios`` (a row with no scenario, as the ablation's, is on every one) set aside
        (:attr:`replaceable`; ``--replace-stored``): they are not compared with this
        run's, and :meth:`combine` puts this run's row in the place of each one this run makes,
        keeping the others as stored."""
        how = COMBINABLE[suite]

        def aside(row: dict) -> bool:
            where = row.get("scenario")
            return how.method(row) in methods and (where is None or where in scenarios)

        rows = self.data["rows"]
        kept = {**self.data, "rows": [r for r in rows if not aside(r)]}
        return StoredRun(self.path, kept, [r for r in rows if aside(r)])

    @property
    def seeds(self) -> tuple[int, ...]:
        """The stored run's training seeds."""
        return tuple(int(x) for x in self.data["seeds"])

    def rows_by_name(self, how: Combinable) -> dict[tuple, dict]:
        """The stored rows by name."""
        return {how.name(row): row for row in self.data["rows"]}

    def row_seeds(self, row: dict) -> tuple[int, ...]:
        """The seeds of a stored row's runs (its own, or the stored run's)."""
        return _row_seeds(row, self.seeds)

    def check(self, suite: str, rows: list[dict], seeds: tuple[int, ...]) -> dict[str, set]:
        """Refuse unless every run of ``rows`` (this code's, at ``seeds`` unless a row names
        its own; a None run is one :attr:`Runner.peek` did not find) equals the stored run of
        the same row and seed: the seed-free controllers' evaluations, and each training at a
        seed both hold. A row the stored run lacks (a method it did not run) is this run's
        alone. Returns what was compared: the seed-free rows, and (row, seed) per training."""
        how = COMBINABLE[suite]
        stored = self.rows_by_name(how)
        checked: dict[str, set] = {"seed-free": set(), "trained": set()}
        for row in rows:
            name = how.name(row)
            label = how.label(row)
            if name not in stored:
                continue
            mine, other = row[how.runs_key], stored[name][how.runs_key]
            if how.seed_free(row):  # one run whatever the seeds: both must be that run
                if len(mine) != 1 or len(other) != 1:
                    raise SuiteError(
                        f"--combine-with: {label} should hold one seed-free run, but holds "
                        f"{len(mine)} here and {len(other)} in {self.path}"
                    )
                self._agree(label, "(seed-free)", mine[0], other[0], how.compared)
                checked["seed-free"].add(label)
                continue
            their_seeds = self.row_seeds(stored[name])
            if len(other) != len(their_seeds):
                raise SuiteError(
                    f"--combine-with: {label} in {self.path} holds {len(other)} runs for its "
                    f"{len(their_seeds)} seeds {list(their_seeds)}"
                )
            theirs = dict(zip(their_seeds, other, strict=True))
            for seed, run in zip(_row_seeds(row, seeds), mine, strict=True):
                if run is not None and seed in theirs:
                    self._agree(label, f"seed {seed}", run, theirs[seed], how.compared)
                    checked["trained"].add((label, seed))
        return checked

    def combine(
        self, suite: str, rows: list[dict], seeds: tuple[int, ...], reproduced: set
    ) -> tuple[list[dict], tuple[int, ...], dict]:
        """``rows`` (this run's, at ``seeds``) with the stored run's: per row, a run per seed
        of either (this run's where both have one); the stored rows this run did not make (a
        scenario or method it left out), and this run's rows the stored run lacks, as they are.
        Every run both hold must agree (:meth:`check`), and at least one training must have
        been compared (here or among the ``reproduced`` (row, seed) trainings of the stored
        seeds that the cache holds), or nothing shows that this code still reproduces the
        stored runs. Returns the rows (each trained one with its ``seeds``), the union of the
        seeds and what was combined (for the results' metadata)."""
        how = COMBINABLE[suite]
        ours = {how.name(row) for row in rows}
        aside = self.replaceable
        replaced = [how.label(row) for row in aside if how.name(row) in ours]
        kept = [row for row in aside if how.name(row) not in ours]  # this run made none of it
        checked = self.check(suite, rows, seeds)
        checked["trained"] |= reproduced
        if not checked["trained"]:
            raise self.unchecked(suite)
        merged: dict[tuple, dict] = {}
        for row in [*self.data["rows"], *kept]:
            seeded = {} if how.seed_free(row) else {"seeds": list(self.row_seeds(row))}
            merged[how.name(row)] = {**row, **seeded}
        added = []
        for row in rows:
            name = how.name(row)
            if how.seed_free(row) or name not in merged:
                if name not in merged:
                    added.append(how.label(row))
                seeded = {} if how.seed_free(row) else {"seeds": list(_row_seeds(row, seeds))}
                merged[name] = {**row, **seeded}
                continue
            old = merged[name]
            by_seed = dict(zip(self.row_seeds(old), old[how.runs_key], strict=True))
            by_seed.update(zip(_row_seeds(row, seeds), row[how.runs_key], strict=True))
            union = sorted(by_seed)
            merged[name] = {**row, how.runs_key: [by_seed[s] for s in union], "seeds": union}
        scenarios = list(dict.fromkeys(row.get("scenario") for row in merged.values()))
        out = sorted(
            merged.values(), key=lambda row: (scenarios.index(row.get("scenario")), how.rank(row))
        )
        shown = tuple(sorted({s for row in out for s in row.get("seeds", ())} or set(seeds)))
        info = {
            "file": str(self.path),
            "commit": self.data.get("commit"),
            "code": self.data.get("code"),
            "seeds": list(self.seeds),
            "runs_checked": {k: len(v) for k, v in checked.items()},
            "rows_added": [label for label in added if label not in replaced],
            **({"rows_replaced": replaced} if replaced else {}),
            **({"rows_not_replaced": [how.label(row) for row in kept]} if kept else {}),
        }
        return out, shown, info

    def unchecked(self, suite: str) -> SuiteError:
        """The refusal of a combination that no training of the stored seeds checks."""
        return SuiteError(
            f"--combine-with: none of the trainings of {self.path} (seeds {list(self.seeds)}) "
            f"has been rerun by this code, so nothing shows that it reproduces them; add one of "
            f"those seeds to --seeds, or train one beforehand into the same --out (e.g. --suite "
            f"{suite} --main-scenarios <one scenario> --seeds {self.seeds[0]})"
        )

    def _agree(self, label: str, which: str, mine: Any, theirs: Any, compared) -> None:
        """Refuse unless this run's ``mine`` equals the stored ``theirs`` (a run's metrics, or
        a learning curve's evaluations: ``compared`` names the keys, by exact name or prefix;
        all keys where None)."""
        mine = json.loads(json.dumps(mine, default=_plain))  # as the stored file holds it

        def kept(run: Any) -> Any:
            if isinstance(run, list):
                return [kept(x) for x in run]
            if compared is None or not isinstance(run, dict):
                return run
            return {k: v for k, v in run.items() if any(k.startswith(c) for c in compared)}

        a, b = kept(mine), kept(theirs)
        if a == b:
            return
        if isinstance(a, list) and isinstance(b, list) and len(a) == len(b):
            at = next(i for i, (x, y) in enumerate(zip(a, b, strict=True)) if x != y)
            a, b, which = a[at], b[at], f"{which}, evaluation {at}"
        diff = (
            sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k))
            if (isinstance(a, dict) and isinstance(b, dict))
            else []
        )
        shown = (
            f"{diff[0]} is {a.get(diff[0])!r} here but {b.get(diff[0])!r} there"
            if diff
            else "they differ"
        )
        raise SuiteError(
            f"--combine-with: {label} {which}: {shown} ({self.path}, commit "
            f"{self.data.get('commit')}); this code does not reproduce the stored runs, so they "
            f"cannot be combined"
        )


# ----------------------------------------------------------------------------- figures
def _n_seeds(seeds: tuple[int, ...]) -> str:
    return f"{len(seeds)} seed{'s' if len(seeds) != 1 else ''}"


def plot_bars(rows: list[dict], keys: tuple[str, ...], path: Path, title: str) -> None:
    """One panel per metric, a bar per arm with the std over seeds as its error bar."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(keys), figsize=(4.2 * len(keys), 3.6))
    labels = [row["arm"] for row in rows]
    for ax, key in zip(axes, keys, strict=True):
        stats = [mean_std([run.get(key) for run in row["runs"]]) for row in rows]
        ax.bar(range(len(rows)), [m for m, _ in stats], yerr=[s for _, s in stats], capsize=3)
        ax.set_xticks(range(len(rows)), labels, rotation=40, ha="right", fontsize=8)
        ax.set_title(HEAD.get(key, key))
        finite = [m for m, _ in stats if not math.isnan(m)]
        if finite:
            lo, hi = min(finite), max(finite)
            pad = (hi - lo) * 0.5 or abs(hi) * 0.05 or 1.0
            ax.set_ylim(max(0.0, lo - pad), hi + pad)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


#: The main figure's colour of each kind of method.
FAMILY_COLOURS = {"controller": "0.45", "rl": "tab:blue", "c2t": "tab:red", "mappo": "tab:green"}


def _family(method: str) -> str:
    if method in C2T_METHODS:
        return "c2t"
    if method in CONTROLLERS:
        return "controller"
    return "mappo" if method.startswith("MAPPO") else "rl"


def plot_main(rows: list[dict], path: Path, title: str) -> None:
    """The main table as dots: a column per scenario, ATT and TTC P10 as its two panels, a dot
    per method at its mean with the std over seeds as its error bar (C2T's rows red),
    MaxPressure's value as a dashed line, and FixedTime's as a number at the panel's edge where
    it lies outside the others' range."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    scenarios = list(dict.fromkeys(row["scenario"] for row in rows))
    methods = list(dict.fromkeys(row["method"] for row in rows))
    by = {(row["scenario"], row["method"]): row for row in rows}
    panels = (("att", "ATT (s)"), ("ttc_p10", "TTC P10 (s)"))
    fig, axes = plt.subplots(
        len(panels),
        max(1, len(scenarios)),
        figsize=(2.9 * max(1, len(scenarios)) + 1.6, 0.26 * len(methods) * 2 + 2.2),
        squeeze=False,
        sharey=True,
    )
    for col, scenario in enumerate(scenarios):
        for line, (key, label) in enumerate(panels):
            ax = axes[line][col]
            dots = {}
            for y, method in enumerate(methods):
                row = by.get((scenario, method))
                if row is not None:
                    mean, std = mean_std([run.get(key) for run in row["runs"]])
                    if not math.isnan(mean):
                        dots[method] = (y, mean, std)
            # the axis spans the methods but FixedTime, whose value is shown at the edge when
            # it lies outside: it is far from the others and would squeeze them together
            inside = [m - s for k, (_, m, s) in dots.items() if k != "FixedTime"]
            inside += [m + s for k, (_, m, s) in dots.items() if k != "FixedTime"]
            lo, hi = (min(inside), max(inside)) if inside else (0.0, 1.0)
            pad = 0.08 * (hi - lo) or 0.05 * abs(hi) or 1.0
            lo, hi = lo - pad, hi + pad
            for method, (y, mean, std) in dots.items():
                colour = FAMILY_COLOURS[_family(method)]
                if lo <= mean <= hi:
                    ax.errorbar(mean, y, xerr=std or None, fmt="o", ms=4, color=colour, capsize=2)
                else:
                    edge = hi if mean > hi else lo
                    ax.plot(edge, y, marker=">" if mean > hi else "<", ms=5, color=colour)
                    ax.annotate(
                        f"{mean:.3g}",
                        (edge, y),
                        textcoords="offset points",
                        xytext=(-6 if mean > hi else 6, 5),
                        fontsize=6,
                        ha="right" if mean > hi else "left",
                    )
                if method == "MaxPressure":
                    ax.axvline(mean, color="0.6", ls="--", lw=0.8)
            ax.set_xlim(lo, hi)
            ax.set_yticks(range(len(methods)), methods, fontsize=7)
            ax.grid(axis="x", alpha=0.3)
            ax.tick_params(axis="x", labelsize=7)
            ax.set_xlabel(label, fontsize=8)
            if line == 0:
                ax.set_title(scenario, fontsize=9)
    axes[0][0].invert_yaxis()  # the table's order, top down (the panels share it)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_curves(curves: dict[str, list[list[dict]]], path: Path, title: str) -> None:
    """ATT and TTC P10 against frames: the mean over seeds and their range, per reward."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import matplotlib.ticker
    import numpy as np

    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
    panels = (("eval/att", "ATT (s)"), ("eval/ttc_p10", "TTC P10 (s)"))
    for ax, (key, label) in zip(axes, panels, strict=True):
        for reward, histories in curves.items():
            series = [
                [(h["frames"], h[key]) for h in hist if h.get(key) is not None]
                for hist in histories
            ]
            n = min((len(s) for s in series), default=0)
            if n == 0:
                continue
            frames = np.array([x for x, _ in series[0][:n]], dtype=float)
            values = np.array([[y for _, y in s[:n]] for s in series], dtype=float)
            ax.plot(frames, values.mean(axis=0), marker="o", ms=3, label=f"MAPPO {reward}")
            ax.fill_between(frames, values.min(axis=0), values.max(axis=0), alpha=0.2)
        ax.set_xlabel("frames (thousands)")
        ax.xaxis.set_major_formatter(matplotlib.ticker.FuncFormatter(lambda x, _: f"{x / 1e3:g}"))
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_series(panels: dict[str, dict[str, list[dict]]], path: Path, title: str) -> None:
    """Per setting (a column): the mask activation and the mean queue over time, a line per
    method (the mean over its seeds' evaluations)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    fig, axes = plt.subplots(2, len(panels), figsize=(5.5 * len(panels), 6), squeeze=False)
    for col, (setting, methods) in enumerate(panels.items()):
        for row, (key, label) in enumerate((("mask_rate", "mask active"), ("queue", "queue"))):
            ax = axes[row][col]
            for method, runs in methods.items():
                series = [run.get("series") for run in runs if run.get("series")]
                if not series:
                    continue
                n = min(len(x["time"]) for x in series)
                t = np.asarray(series[0]["time"][:n], dtype=float) / 3600.0
                y = np.nanmean([np.asarray(x[key][:n], dtype=float) for x in series], axis=0)
                ax.plot(t, y, label=method, lw=1.2)
            ax.set_title(f"{setting}: {label}", fontsize=9)
            ax.set_xlabel("time (h)")
            ax.grid(alpha=0.3)
            if row == 0 and col == 0:
                ax.legend(fontsize=7)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


# ----------------------------------------------------------------------------- README
README = ROOT / "README.md"
FIGURES = ROOT / "docs" / "paper_suite"


def readme_markers(name: str) -> tuple[str, str]:
    """The README comments between which suite ``name``'s latest paper-budget tables go."""
    return f"<!-- paper-suite-{name}:start -->", f"<!-- paper-suite-{name}:end -->"


def update_readme(
    result: SuiteResult, caption: str, readme: Path | None = None, key: str | None = None
) -> bool:
    """Put ``result``'s tables, under ``caption``, and its figures (copied to ``docs/
    paper_suite/``, the README's copy) between the README markers of ``key`` (default: the
    suite's name; :meth:`Runner.key` for a run on other scenarios), replacing what was there.
    Returns False, leaving the README alone, when it has no such markers (a missing section is
    added by hand, where it belongs)."""
    readme = README if readme is None else readme
    figures = readme.parent / FIGURES.relative_to(ROOT)
    shown = [fig for fig in result.figures if fig.exists()]
    parts = [caption, *("\n".join(t) for t in result.tables)]
    parts += [
        f"![{f.stem}]({(figures / f.name).relative_to(readme.parent).as_posix()})" for f in shown
    ]
    if not replace_section(readme, *readme_markers(key or result.name), "\n\n".join(parts)):
        return False
    for fig in shown:
        figures.mkdir(parents=True, exist_ok=True)
        (figures / fig.name).write_bytes(fig.read_bytes())
    return True


# ----------------------------------------------------------------------------- main
def _checked_options(
    suites: list[str],
    budget: str,
    main_scenarios: tuple[str, ...] | None,
    scale_scenarios: tuple[str, ...] | None,
    ablation_scenario: str | None,
    methods: tuple[str, ...] | None,
    rl_baselines: bool,
    from_cache: bool,
    flag: str = "--from-cache",
    allowed: Any = None,
) -> list[str]:
    """:func:`run_suites`' options checked (a :class:`SuiteError` names the bad one); returns
    the suites (``all`` expanded). ``from_cache``: only the ``allowed`` suites (default: the
    :data:`COMBINABLE` ones), else an error naming ``flag``."""
    allowed = COMBINABLE if allowed is None else allowed
    if "all" in suites:
        suites = list(SUITES)
    bad = [s for s in suites if s not in SUITE_FUNCS]
    if bad:
        raise SuiteError(f"--suite: unknown {', '.join(bad)}; expected all or {', '.join(SUITES)}")
    if budget not in BUDGETS:
        raise SuiteError(f"--budget must be one of {', '.join(BUDGETS)}, got {budget!r}")
    from c2t_env.scenarios.registry import list_scenarios

    known = list_scenarios()
    for option, names in (
        ("--main-scenarios", main_scenarios),
        ("--scale-scenarios", scale_scenarios),
        ("--ablation-scenario", (ablation_scenario,) if ablation_scenario else None),
    ):
        unknown = [n for n in names or () if n not in known]
        if unknown:
            raise SuiteError(
                f"{option}: unknown scenario {', '.join(unknown)}; expected any of "
                f"{', '.join(known)} (`python -m c2t_env scenarios`)"
            )
    if methods is not None:
        known_methods = list(dict.fromkeys(m for ms in METHODS_OF.values() for m in ms))
        unknown = [m for m in methods if m not in known_methods]
        if unknown:
            raise SuiteError(
                f"--methods: unknown {', '.join(unknown)}; expected any of "
                f"{', '.join(known_methods)} (the controllers always run)"
            )
        other = [s for s in suites if s not in METHODS_OF]
        if other:
            raise SuiteError(
                "--methods picks the main and scale suites' methods and the ablation's, "
                "transfer's and captions' arms; "
                f"the {', '.join(other)} suite{'s' if len(other) > 1 else ''} would still train "
                "their own"
            )
        for m in methods:
            where = [s for s, ms in METHODS_OF.items() if m in ms]
            if not any(s in suites for s in where):
                raise SuiteError(
                    f"--methods {m!r} is a row of --suite {' or '.join(where)} only; "
                    f"--suite {' '.join(suites)} does not train it"
                )
        dqn = [m for m in methods if m in RL_BASELINES or m in RL_C2T]
        if dqn and not rl_baselines:
            raise SuiteError(f"--methods {', '.join(dqn)} are RL baselines: drop --no-rl-baselines")
    if from_cache and any(s not in allowed for s in suites):
        raise SuiteError(
            f"{flag} takes the {', '.join(allowed)} suites (their trainings looked up in the "
            "cache); "
            f"not {', '.join(s for s in suites if s not in allowed)}"
        )
    return suites


def _suite_runner(
    suites: list[str],
    budget: str,
    out: str | Path,
    *,
    progress: bool = False,
    log=print,
    rl_baselines: bool = True,
    main_scenarios: tuple[str, ...] | None = None,
    scale_scenarios: tuple[str, ...] | None = None,
    ablation_scenario: str | None = None,
    methods: tuple[str, ...] | None = None,
    from_cache: bool = False,
    flag: str = "--from-cache",
    allowed: Any = None,
) -> tuple[list[str], Runner]:
    """The options checked (:func:`_checked_options`, ``allowed`` its suites with
    ``from_cache``) and the :class:`Runner` they make (``from_cache``: one that trains nothing,
    :attr:`Runner.peek`); returns the suites too."""
    suites = _checked_options(
        suites,
        budget,
        main_scenarios,
        scale_scenarios,
        ablation_scenario,
        methods,
        rl_baselines,
        from_cache,
        flag,
        allowed,
    )
    runner = Runner(
        Path(out).resolve(),
        budget,
        progress=progress,
        log=log,
        rl_baselines=rl_baselines,
        main_scenarios=main_scenarios,
        scale_scenarios=scale_scenarios,
        ablation_scenario=ablation_scenario,
        methods=tuple(methods) if methods is not None else None,
        peek=from_cache,
    )
    return suites, runner


#: The labels ``--replace-stored`` takes: the trained rows' methods (:attr:`Combinable.method`).
REPLACEABLE = tuple(dict.fromkeys((*MAIN_METHODS, *SCALE_METHODS, "MAPPO ext", *ABLATIONS)))


def _stored_runs(
    where: Path, runner: Runner, suites: list[str], replace_stored: tuple[str, ...] | None
) -> dict[str, StoredRun]:
    """Each of ``suites``' stored run in ``where`` (:meth:`StoredRun.find`), with the rows
    that ``replace_stored`` names on this run's scenarios set aside (:meth:`StoredRun.without`);
    refused where a label is unknown or names no stored row of any of them."""
    found = {name: StoredRun.find(where, runner.key(name), runner, name) for name in suites}
    if not replace_stored:
        return found
    unknown = [m for m in replace_stored if m not in REPLACEABLE]
    if unknown:
        raise SuiteError(
            f"--replace-stored: unknown {', '.join(unknown)}; expected any of "
            f"{', '.join(REPLACEABLE)} (a trained row's method or ablation arm)"
        )
    hit: set[str] = set()
    for name in suites:
        scenarios = _scenario_names(getattr(runner.scenarios, SUITE_SCENARIOS[name]))
        found[name] = found[name].without(name, tuple(replace_stored), scenarios)
        hit |= {COMBINABLE[name].method(row) for row in found[name].replaceable}
    idle = [m for m in replace_stored if m not in hit]
    if idle:
        raise SuiteError(
            f"--replace-stored: the stored {', '.join(suites)} run{'s' if len(suites) > 1 else ''}"
            f" in {where} hold{'' if len(suites) > 1 else 's'} no {', '.join(idle)} row on this "
            "run's scenarios, so there is nothing for it to replace"
        )
    return found


def writes_results(
    budget: str,
    write: bool | None,
    methods: tuple[str, ...] | None,
    combine_with: str | Path | None,
) -> tuple[bool, str | None]:
    """Whether a run writes ``benchmarks/results``, ``RESULTS.md`` and the README tables, and
    why not where a paper run does not: ``write`` (``--write``/``--no-write``) decides where
    given; else a paper run writes, except with ``methods`` and no ``combine_with``, whose
    tables hold only those methods and would stand in the place of a whole stored table."""
    if write is not None:
        return write, None
    if budget != "paper":
        return False, None
    if methods and combine_with is None:
        return False, (
            "--methods without --combine-with: the tables hold those methods only and go to "
            "{out} alone, not to benchmarks/ or the README (add --write to put them there, or "
            "--combine-with benchmarks/results to add them to the stored run)"
        )
    return True, None


def run_suites(
    suites: list[str],
    *,
    budget: str = "quick",
    out: str | Path = "outputs/paper_suite",
    seeds: tuple[int, ...] | None = None,
    write: bool | None = None,
    progress: bool = False,
    rl_baselines: bool = True,
    main_scenarios: tuple[str, ...] | None = None,
    scale_scenarios: tuple[str, ...] | None = None,
    ablation_scenario: str | None = None,
    combine_with: str | Path | None = None,
    methods: tuple[str, ...] | None = None,
    from_cache: bool = False,
    replace_stored: tuple[str, ...] | None = None,
    log=print,
) -> dict[str, SuiteResult]:
    """Run the named suites (``all`` for every one) and write their tables; returns them.
    With ``combine_with`` (a results folder, a suite's ``--out`` or a results JSON), the stored
    run of each suite adds its seeds and rows to this run's (:meth:`StoredRun.combine`).
    ``methods`` (labels of :data:`MAIN_METHODS` and :data:`SCALE_METHODS`) limits the main and
    scale suites' trainings to those methods; ``from_cache`` trains nothing: the tables hold
    the trainings the cache has (the scorers, controllers and zero-shot evaluations
    still run where not cached). ``replace_stored`` (method labels, with ``combine_with``):
    this run's rows of those methods take the place of the stored ones on this run's
    scenarios, not compared with them (:meth:`StoredRun.without`), for stored runs that this
    code does not reproduce; a stored row of theirs that this run does not make stays; the
    results name the rows replaced and those kept."""
    suites, runner = _suite_runner(
        suites,
        budget,
        out,
        progress=progress,
        log=log,
        rl_baselines=rl_baselines,
        main_scenarios=main_scenarios,
        scale_scenarios=scale_scenarios,
        ablation_scenario=ablation_scenario,
        methods=methods,
        from_cache=from_cache,
    )
    write, why = writes_results(budget, write, methods, combine_with)
    if why:
        log(why.format(out=runner.out))
    out = runner.out
    seeds = tuple(seeds) if seeds else runner.budget.seeds
    stored, reproduced = {}, {}
    if replace_stored and combine_with is None:
        raise SuiteError("--replace-stored replaces rows of a stored run: add --combine-with")
    if combine_with is not None:  # every stored run is found and checked before anything trains
        where = Path(combine_with)
        if not where.exists():
            raise SuiteError(f"--combine-with: {where} does not exist")
        # the stored seeds' runs of every method that the cache holds
        peek = replace(runner, peek=True, methods=None, runs=[])
        found_all = _stored_runs(where, runner, suites, replace_stored)
        for name in suites:
            found_in = stored[name] = found_all[name]
            how = COMBINABLE[name]
            found = how.rows(peek, found_in.seeds)
            reproduced[name] = found_in.check(name, found, found_in.seeds)["trained"]
            rerun = not from_cache and any(  # a stored training that this run trains again
                not how.seed_free(row)
                and runner.wants(how.method(row))
                and set(found_in.row_seeds(row)) & set(seeds)
                for row in found_in.data["rows"]
            )
            if not reproduced[name] and not rerun:
                raise found_in.unchecked(name)
    results = {}
    for name in suites:
        t0 = time.perf_counter()
        first, first_scorer = len(runner.runs), len(runner.scorer_uses)
        shown_seeds, combined = seeds, {}
        if from_cache:  # the trainings the cache lacks are left out, and their seeds
            how = COMBINABLE[name]
            rows = drop_missing(how, how.rows(runner, seeds), seeds)
            shown_seeds = tuple(sorted({s for row in rows for s in row.get("seeds", ())}))
            result = how.render(runner, rows, shown_seeds)
        else:
            result = SUITE_FUNCS[name](runner, seeds)
        if name in stored:
            rows, shown_seeds, combined = stored[name].combine(
                name, result.rows, shown_seeds, reproduced[name]
            )
            result = COMBINABLE[name].render(runner, rows, shown_seeds)
        wall = time.perf_counter() - t0
        runs = runner.runs[first:]
        key = runner.key(name)  # the suite's name, or its name and scenarios off the default
        meta = run_meta(
            suite=name,
            scenarios=getattr(runner.scenarios, SUITE_SCENARIOS[name]),
            budget=budget,
            budget_settings=asdict(runner.budget),
            seeds=list(shown_seeds),
            wall_seconds=round(wall, 1),
            code=runner.code_all,
            # what each of this run's scorers computes with (scorer_digest), by its folder
            scorers={f: runner.scorers[f] for f in runner.scorer_uses[first_scorer:]},
            **({"combined_with": combined} if combined else {}),
        )
        stored_note = ""
        if combined:
            n_trained = combined["runs_checked"]["trained"]
            n_free = combined["runs_checked"]["seed-free"]
            stored_note = (
                f"; seeds {', '.join(map(str, combined['seeds']))} from commit "
                f"{combined['commit']} ({Path(combined['file']).name}), after {n_trained} of its "
                "trainings"
                f"{f' and {n_free} controller run' if n_free else ''}"
                f"{'s' if n_free > 1 else ''} came out identical here"
            )
            if combined.get("rows_replaced"):  # quoted: a row's label may hold a comma
                stored_note += (
                    f"; its rows {_quoted(combined['rows_replaced'])} replaced by this run's "
                    "(--replace-stored)"
                )
            if combined.get("rows_not_replaced"):
                stored_note += (
                    f"; its rows {_quoted(combined['rows_not_replaced'])} kept as stored (this "
                    "run made none of them)"
                )
        timing = _table(
            ["run", "kind", "wall (s)", "from the cache"],
            [[x.name, x.kind, _wall_cell(x), "yes" if x.cached else "no"] for x in runs],
        )
        tables = [*result.tables, timing]
        text = "\n\n".join("\n".join(t) for t in tables)
        (out / f"{key}.md").write_text(
            f"# {key} (budget {budget}, seeds {list(shown_seeds)}{stored_note})\n\n{text}\n"
        )
        payload = {**meta, "rows": result.rows, "runs": [asdict(x) for x in runs]}
        (out / f"{key}.json").write_text(json.dumps(payload, indent=2, default=_plain))
        log(f"\n== {key}: {wall:.0f} s; {out / (key + '.md')}\n{text}")
        if write:
            write_results(f"paper_suite_{key}", meta, result.rows)
            note = f"paper_suite --suite {name} --budget {budget}, seeds {list(seeds)}"
            if key != name:
                note += f", scenarios {meta['scenarios']}"
            note += stored_note.replace("; seeds", "; with seeds")
            append_block(f"paper_suite {key}", meta, tables, note)
            if budget == "paper":
                spent = sum(x.seconds for x in runs)  # cached runs count their first time
                caption = (
                    f"*{meta['date'][:10]}, commit {meta['commit']}, budget {budget}, seeds "
                    f"{', '.join(map(str, shown_seeds))}{stored_note}; this run's runs took "
                    f"{spent / 60:.0f} min of wall time on {meta['cpus']} cores (each run's: "
                    f"`benchmarks/RESULTS.md`).*"
                )
                update_readme(result, caption, key=key)
        results[name] = result
    return results


def _labels(labels) -> str:
    """Labels for ``--help``, each quoted as on the command line: ``'MAPPO ext', 'no mask'``."""
    return ", ".join(repr(m) for m in labels)


def _quoted(labels: list[str]) -> str:
    """Row labels for a caption, each quoted: ``"NY MAPPO c2t", "NY MAPPO c2t, zero-shot ..."``
    reads as two rows, not three."""
    return ", ".join(f'"{x}"' for x in labels)


def _wall_cell(run: RunLog) -> str:
    """A run's wall time for the timing table, with its attempts where it took several."""
    cell = f"{run.seconds:.1f}"
    if run.untimed:
        return f"{cell} (resumed; an earlier attempt was not timed)"
    return f"{cell} (over {run.attempts} attempts)" if run.attempts > 1 else cell


def _finished_trainings(cache: Path) -> list[dict]:
    """The trainings ``cache`` holds: each one's recipe, overrides and wall time (s); not the
    ones whose wall time misses an untimed earlier attempt (:class:`AttemptClock`)."""
    found = []
    for done in sorted(cache.glob("train-*/done.json")):
        try:
            info = json.loads(done.read_text())
        except (OSError, json.JSONDecodeError):  # a folder being written: not a finished run
            continue
        timed = isinstance(info, dict) and not info.get("untimed", False)
        if timed and "overrides" in info and "seconds" in info:
            found.append(
                {
                    "recipe": info.get("recipe", "mappo"),
                    "overrides": list(info["overrides"]),
                    "seconds": float(info["seconds"]),
                }
            )
    return found


@functools.cache
def _signals(scenario: str) -> int:
    """The number of signalised intersections (agents) of ``scenario``."""
    from c2t_env.scenarios.registry import get_scenario

    return max(1, len(get_scenario(scenario).network.signalized))


def estimate_wall(
    run: PlannedRun, finished: list[dict], signals: Callable[[str], int] = _signals
) -> tuple[float | None, int, bool]:
    """``run``'s wall time (s) as the median of ``finished``'s like runs, how many those are,
    and whether they are on its own scenario. Like: the same recipe, algorithm, iterations and
    horizon, and of those the ones of the same reward config where there are any. On its own
    scenario where any ran there; else on the scenario nearest in signals (``signals``), each
    one's time scaled by the ratio of the signals (a rougher guess: a training's cost grows with
    its agents, less than in proportion). None where there are none."""
    shape = ("env.horizon", "experiment.iterations", "algo")

    def alike(x: dict) -> bool:
        return x["recipe"] == run.recipe and all(
            _override(x["overrides"], k) == _override(run.overrides, k) for k in shape
        )

    def where(x: dict) -> str:
        return _override(x["overrides"], "env.scenario") or ""

    like = [x for x in finished if alike(x)]
    here = [x for x in like if where(x) == run.scenario]
    pick = here or like
    reward = _override(run.overrides, "reward")
    pick = [x for x in pick if _override(x["overrides"], "reward") == reward] or pick
    if not pick:
        return None, 0, False
    if here:
        times = sorted(x["seconds"] for x in pick)
    else:  # the runs on the network nearest in size, scaled
        ours = signals(run.scenario)
        gap = {w: abs(math.log(signals(w) / ours)) for w in {where(x) for x in pick}}
        pick = [x for x in pick if gap[where(x)] == min(gap.values())]
        times = sorted(x["seconds"] * ours / signals(where(x)) for x in pick)
    mid = len(times) // 2
    median = times[mid] if len(times) % 2 else 0.5 * (times[mid - 1] + times[mid])
    return median, len(pick), bool(here)


def plan_suites(
    suites: list[str],
    *,
    budget: str = "quick",
    out: str | Path = "outputs/paper_suite",
    seeds: tuple[int, ...] | None = None,
    rl_baselines: bool = True,
    main_scenarios: tuple[str, ...] | None = None,
    scale_scenarios: tuple[str, ...] | None = None,
    ablation_scenario: str | None = None,
    methods: tuple[str, ...] | None = None,
    combine_with: str | Path | None = None,
    replace_stored: tuple[str, ...] | None = None,
) -> list[PlannedRun]:
    """The trainings that :func:`run_suites` with these options would run, because ``out``'s
    cache lacks them; trains nothing (a scorer or controller run the cache lacks is computed:
    a training's key names its scorer). With ``combine_with`` (as :func:`run_suites` takes it),
    a training whose rows and seed the stored run holds is not needed (the stored run is checked
    against this code when the tables are written, not here), unless ``replace_stored`` names
    its method (this run's rows replace those). Each comes with the suites that
    need it, a ``paper_suite.py`` command line that trains it in a process of its own
    (``--no-write``; the main and scale suites' by method, scenario and seed, the ablation's,
    transfer's and captions' by arm and seed, the stress suite's by seed, with what else of that
    seed the cache lacks)
    and its wall time estimated from the cache's finished runs alike (:func:`estimate_wall`).
    Any suite (``all``: every one, :data:`PLANNABLE`); ``combine_with`` applies to the
    :data:`COMBINABLE` ones."""
    if "all" in suites:
        suites = [s for s in SUITES if s in PLANNABLE]
    suites, runner = _suite_runner(
        suites,
        budget,
        out,
        log=lambda msg: None,
        rl_baselines=rl_baselines,
        main_scenarios=main_scenarios,
        scale_scenarios=scale_scenarios,
        ablation_scenario=ablation_scenario,
        methods=methods,
        from_cache=True,
        flag="--plan",
        allowed=PLANNABLE,
    )
    seeds = tuple(seeds) if seeds else runner.budget.seeds
    held: set[tuple] = set()  # (suite, row name, seed) that the stored runs hold
    if combine_with is not None:
        where = Path(combine_with)
        if not where.exists():
            raise SuiteError(f"--combine-with: {where} does not exist")
        combinable = [s for s in suites if s in COMBINABLE]
        for name, stored in _stored_runs(where, runner, combinable, replace_stored).items():
            how = COMBINABLE[name]
            for row in stored.data["rows"]:
                if not how.seed_free(row):
                    held.update((name, how.name(row), seed) for seed in stored.row_seeds(row))
    planned: dict[str, PlannedRun] = {}
    for name in suites:  # each suite's rows ask for their trainings, naming the rows
        runner.missing = []
        PLANNABLE[name](runner, seeds)
        for run in runner.missing:
            first = planned.setdefault(run.key, replace(run, rows=[]))
            first.rows.extend((name, row) for row in run.rows)
    finished = _finished_trainings(runner.cache)
    base = f"python benchmarks/paper_suite.py --budget {budget} --out {out}"
    kept = []
    for run in planned.values():
        run.rows = [(suite, row) for suite, row in run.rows if (suite, row, run.seed) not in held]
        if not run.rows:
            continue  # every row it is for holds this seed in the stored run
        run.estimate, run.basis, run.basis_here = estimate_wall(run, finished)
        (suite, row), seed = run.rows[0], run.seed
        if suite in ("main", "scale", "curves"):  # one method's training
            if suite == "curves":  # the main suite's MAPPO run
                suite, place, label = "main", row[0], f"MAPPO {row[1]}"
            elif "zero-shot from" in row[1]:  # the main suite's first scenario's MAPPO run
                suite, place, label = "main", runner.scenarios.main[0], row[1].split(",")[0]
            else:
                place, label = row
            run.command = (
                f"{base} --suite {suite} --{suite}-scenarios {place} --seeds {seed} "
                f"--methods '{label}' --no-write"
            )
        elif suite in ("ablation", "transfer", "captions"):  # one arm's training
            where = (
                f" --ablation-scenario {ablation_scenario}"
                if ablation_scenario and suite == "ablation"
                else ""
            )
            run.command = (
                f"{base} --suite {suite}{where} --seeds {seed} --methods '{row[0]}' --no-write"
            )
        else:  # the stress suite's: that seed's trainings the cache lacks
            run.command = f"{base} --suite {suite} --seeds {seed} --no-write"
        kept.append(run)
    return kept


def _plan_wall(plan: list[PlannedRun]) -> str:
    """The plan's wall time one after another, from the estimates it has, saying how many
    trainings have none (no like run cached): never a bare "0.0 h" for a plan of unknowns."""
    known = [run.estimate for run in plan if run.estimate is not None]
    unknown = len(plan) - len(known)
    if not known:
        return f"no like run cached to estimate {'its' if unknown == 1 else 'their'} wall time from"
    return (
        f"about {sum(known) / 3600:.1f} h of wall time one after another, as estimated from the "
        "cache's like runs"
        + (f", plus {unknown} with no like run cached to estimate from" if unknown else "")
    )


def render_plan(plan: list[PlannedRun], assemble: str | list[str]) -> str:
    """:func:`plan_suites`' trainings as a table with their estimated wall times, the total, and
    the commands: each distinct one trains its part alone (several can run at once: they share
    the cache), then the ``assemble`` command(s) write the tables, training nothing (the
    :data:`COMBINABLE` suites' from the cache; the others evaluate what they lack)."""
    assemble = [assemble] if isinstance(assemble, str) else list(assemble)
    if not plan:
        return "Nothing to train: the cache holds every training of these suites and seeds.\n"
    rows = [
        [
            ", ".join(run.suites),
            run.name,
            "?" if run.estimate is None else f"{run.estimate / 60:.0f}",
            f"{run.basis}"
            + ("" if run.basis_here or not run.basis else " (another network, scaled by signals)"),
        ]
        for run in plan
    ]
    table = _table(["suites", "training", "estimated wall (min)", "like runs cached"], rows)
    total = (
        f"{len(plan)} training{'s' if len(plan) != 1 else ''} missing; {_plan_wall(plan)}"
        ". Each estimate is the median wall time of the cache's finished runs of the same "
        "recipe, algorithm, iterations and horizon (and reward, where any), on its scenario "
        "where any ran there, else on the network nearest in size, scaled by the ratio of "
        "signals (rougher), as they ran on this machine; a resumed run counts every attempt "
        "(one whose earlier attempt was not timed is left out)."
    )
    commands = list(dict.fromkeys(run.command for run in plan))
    return "\n".join(
        [
            *table,
            "",
            total,
            "",
            "Train them one command each (several at once share the cache):",
            *(f"  {c}" for c in commands),
            "",
            "then write the tables, training nothing:",
            *(f"  {c}" for c in assemble),
            "",
        ]
    )


def run_planned(spec: dict) -> dict:
    """Train one :class:`PlannedRun` (``spec``: its fields with ``budget`` and ``out``) into
    ``out``'s cache, as :meth:`Runner.train` does; refused unless this code gives it the key it
    was planned under (the code changed since). What ``--jobs``' worker processes run."""
    runner = Runner(Path(spec["out"]), spec["budget"], log=print)
    _, key = runner.train_key(spec["scenario"], spec["seed"], spec["reward"], spec["recipe"])
    if key != spec["key"]:
        raise SuiteError(
            f"{spec['name']}: its key here is {key}, planned as {spec['key']}: the code or the "
            "budget changed since it was planned; plan again"
        )
    return runner.train(spec["scenario"], spec["seed"], spec["reward"], recipe=spec["recipe"])


def execute_plan(
    plan: list[PlannedRun], jobs: int, *, budget: str, out: str | Path, log=print
) -> None:
    """Train ``plan``'s runs in ``jobs`` processes at once (the longest estimates first), each
    in a process of its own writing ``--out``/logs/<key>.log; a progress bar counts them.
    Raises :class:`SuiteError` naming the runs that failed and their logs (the finished ones
    stay cached); on Ctrl-C the running ones are stopped (they resume from their last
    checkpoint on a rerun) and KeyboardInterrupt is raised again."""
    import os
    import signal
    import subprocess

    from tqdm import tqdm

    if jobs < 1:
        raise SuiteError(f"--jobs must be at least 1, got {jobs}")
    out = Path(out).resolve()
    logs = out / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    todo = sorted(plan, key=lambda run: -(run.estimate or math.inf))  # unknown ones first
    running: dict[str, tuple[subprocess.Popen, PlannedRun, Any, float]] = {}
    failed: list[tuple[PlannedRun, Path]] = []
    env = dict(os.environ, PYTHONUNBUFFERED="1")

    def start(run: PlannedRun) -> None:
        spec = {**asdict(run), "budget": budget, "out": str(out)}
        command = [sys.executable, str(Path(__file__).resolve()), "--run-planned", json.dumps(spec)]
        # Ctrl-C waits until the process is known, so that it is stopped with the others
        signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
        try:
            handle = (logs / f"{run.key}.log").open("w")
            proc = subprocess.Popen(
                command, stdout=handle, stderr=subprocess.STDOUT, env=env, start_new_session=True
            )
            running[run.key] = (proc, run, handle, time.monotonic())
        finally:
            signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})

    bar = tqdm(total=len(todo), desc=f"trainings ({jobs} at once)", unit="run")
    try:
        while todo or running:
            while todo and len(running) < jobs:
                start(todo.pop(0))
            time.sleep(0.2)
            for key, (proc, run, handle, began) in list(running.items()):
                if proc.poll() is None:
                    continue
                handle.close()
                del running[key]
                if proc.returncode != 0:
                    failed.append((run, logs / f"{key}.log"))
                    bar.write(f"failed: {run.name} (exit {proc.returncode}; {logs / key}.log)")
                else:
                    bar.write(_finished_line(run, time.monotonic() - began, out / "cache"))
                bar.update(1)
            bar.set_postfix_str(
                "running: " + "; ".join(run.name for _, run, _, _ in running.values()),
                refresh=False,
            )
    except KeyboardInterrupt:
        for proc, _, handle, _ in running.values():
            with contextlib.suppress(ProcessLookupError):
                os.killpg(proc.pid, signal.SIGTERM)
            proc.wait()
            handle.close()
        bar.close()
        log(
            f"interrupted: {len(running)} running training(s) stopped (a rerun resumes them from "
            "their last checkpoint); the finished ones are cached"
        )
        raise
    bar.close()
    if failed:
        raise SuiteError(
            f"{len(failed)} of {len(plan)} trainings failed (the others are cached; fix and "
            "rerun): " + "; ".join(f"{run.name} (log: {path})" for run, path in failed)
        )


def _finished_line(run: PlannedRun, seconds: float, cache: Path) -> str:
    """The line ``--jobs`` prints when a worker has trained ``run``: its wall time beside the
    plan's estimate, and the evaluation ATT its cached stage holds."""
    from recipes.pipeline import Stage

    info = Stage(cache, "train", run.key).info()
    found = (info.get("eval") or {}).get("att")
    att = f", eval ATT {found:.2f} s" if found is not None else ""
    guess = f" (estimated {run.estimate / 60:.0f} min)" if run.estimate else ""
    attempts = int(info.get("attempts", 1))
    if attempts > 1:  # a resumed run: its earlier attempts' time too
        earlier = " (one untimed)" if info.get("untimed") else ""
        guess += f", {float(info['seconds']) / 60:.1f} min over {attempts} attempts{earlier}"
    return f"done: {run.name}: {seconds / 60:.1f} min{guess}{att}"


#: :func:`run_suites`' options that :func:`plan_suites` does not take.
_RUN_ONLY = ("write", "progress")


def _plan_options(common: dict) -> dict:
    """The command line's :func:`run_suites` options that :func:`plan_suites` takes."""
    return {k: v for k, v in common.items() if k not in _RUN_ONLY}


def _run_planned_cli(spec: str) -> int:
    """``--run-planned SPEC``: one of ``--jobs``' workers (:func:`run_planned`)."""
    try:
        info = run_planned(json.loads(spec))
    except SuiteError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(f"done: eval ATT {info['eval'].get('att')}")
    return 0


def _run_with_jobs(args: argparse.Namespace, common: dict) -> int:
    """``--jobs N``: :func:`plan_suites`, :func:`execute_plan`, then the tables: the
    :data:`COMBINABLE` suites from the cache, the others run here (their trainings cached by
    then: what is left is their evaluations)."""
    suites = _checked_options(  # every option checked before anything trains
        list(args.suite),
        args.budget,
        common["main_scenarios"],
        common["scale_scenarios"],
        args.ablation_scenario,
        common["methods"],
        common["rl_baselines"],
        False,
    )
    planned = [s for s in suites if s in PLANNABLE]
    if planned:
        plan = plan_suites(planned, **_plan_options(common))
        print(f"{len(plan)} training(s) to run, {args.jobs} at a time ({_plan_wall(plan)})")
        execute_plan(plan, args.jobs, budget=args.budget, out=args.out)
    combinable = [s for s in suites if s in COMBINABLE]
    if combinable:
        run_suites(combinable, from_cache=True, **common)
    others = [s for s in suites if s not in COMBINABLE]
    if others:
        run_suites(others, **{**common, "combine_with": None, "replace_stored": None})
    return 0


def _print_plan(args: argparse.Namespace, common: dict) -> int:
    """``--plan``: :func:`plan_suites` printed by :func:`render_plan`."""
    import shlex

    suites = [s for s in SUITES if s in PLANNABLE] if "all" in args.suite else list(args.suite)
    options = _plan_options(common)
    plan = plan_suites(suites, **options)  # a SuiteError is main's to report
    seeds = options["seeds"] or BUDGETS[args.budget].seeds

    def line(which: list[str], stored: bool) -> list[str]:
        """The command that writes ``which``'s tables (``stored``: from the cache, with the
        stored run; else run, training nothing the plan lists, evaluating what it lacks)."""
        out = ["python", "benchmarks/paper_suite.py", "--suite", *which, "--budget", args.budget]
        out += ["--out", args.out, "--seeds", *map(str, seeds)]
        for flag, value, where in (
            ("--main-scenarios", args.main_scenarios, ("main", "curves")),
            ("--scale-scenarios", args.scale_scenarios, ("scale",)),
            (
                "--ablation-scenario",
                [args.ablation_scenario] if args.ablation_scenario else None,
                ("ablation",),
            ),
            ("--methods", args.methods, tuple(METHODS_OF)),
        ):
            out += [flag, *value] if value and any(s in where for s in which) else []
        out += ["--no-rl-baselines"] if args.no_rl_baselines else []
        if stored:
            out += ["--combine-with", args.combine_with] if args.combine_with else []
            out += ["--replace-stored", *args.replace_stored] if args.replace_stored else []
            out += ["--from-cache"]
        return out

    combinable = [s for s in suites if s in COMBINABLE]
    others = [s for s in suites if s not in COMBINABLE]
    assemble = [shlex.join(line(combinable, True))] if combinable else []
    assemble += [shlex.join(line(others, False))] if others else []
    print(render_plan(plan, assemble), end="")
    return 0


def main(argv: list[str] | None = None) -> int:
    """The command line (see the module docstring)."""
    sys.path.insert(0, str(ROOT))
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument(
        "--suite",
        nargs="+",
        default=["all"],
        help=f"all, or any of: {', '.join(SUITES)} (default all)",
    )
    parser.add_argument("--budget", default="quick", choices=sorted(BUDGETS))
    parser.add_argument("--seeds", nargs="+", type=int, help="training seeds (default: budget's)")
    parser.add_argument("--out", default="outputs/paper_suite", help="cache and tables folder")
    write = parser.add_mutually_exclusive_group()
    write.add_argument(
        "--write",
        action="store_true",
        help="write benchmarks/results, RESULTS.md and the README table even when quick or "
        "when --methods picks part of a suite without --combine-with",
    )
    write.add_argument(
        "--no-write",
        action="store_true",
        help="tables to --out only (default at --budget quick, and with --methods but no "
        "--combine-with)",
    )
    parser.add_argument("--progress", action="store_true", help="progress bars of each training")
    parser.add_argument(
        "--main-scenarios",
        nargs="+",
        help="the main and curves suites' scenarios (default: budget's)",
    )
    parser.add_argument(
        "--scale-scenarios",
        nargs="+",
        help="the scale suite's large networks (default: budget's; e.g. newyork_16x3 alone: "
        "grid_28x7's 196 signals are the costliest runs of the suite)",
    )
    parser.add_argument(
        "--ablation-scenario",
        help="the ablation suite's scenario (default: budget's); a run off the default keeps "
        "its own tables, figure and README section (ablation-<scenario>)",
    )
    parser.add_argument(
        "--no-rl-baselines", action="store_true", help="leave out recipes.dqn's baselines"
    )
    parser.add_argument(
        "--combine-with",
        metavar="PATH",
        help="add the seeds of a stored run of the suite (main, scale, curves, ablation) to this "
        "run's: a results folder (benchmarks/results holds paper_suite_<suite>.json), a suite's "
        "--out or a results JSON; refused unless it has the same budget, every controller "
        "comes out identical here and so does at least one of its trainings (a seed also in "
        "--seeds, or one that --out's cache holds at this code)",
    )
    parser.add_argument(
        "--replace-stored",
        nargs="+",
        metavar="METHOD",
        help="with --combine-with: this run's rows of these methods (or ablation arms) take the "
        "place of the stored ones instead of being compared with them, for stored runs that "
        "this code does not reproduce (another machine's, older code's); a stored row of theirs "
        "that this run does not make stays as stored; the results JSON's combined_with lists "
        "the rows replaced and those kept, the tables' caption says so; every other stored "
        "training and controller is still checked",
    )
    parser.add_argument(
        "--methods",
        nargs="+",
        metavar="METHOD",
        help=(
            "train only these methods of the main and scale suites (quote the labels: "
            f"{_labels(dict.fromkeys((*MAIN_METHODS, *SCALE_METHODS)))}), "
            f"these arms of the ablation ({_labels(ABLATIONS)}, 'MAPPO ext'), "
            f"of the transfer ({_labels(TRANSFER_ARMS)}) and of the captions "
            f"({_labels(CAPTION_ARMS)}); a table then has the rows picked; "
            "the controllers always run; with --combine-with the stored rows of the other "
            "methods stay"
        ).replace("%", "%%"),  # argparse %-formats a help: a label's "1%" stays literal
    )
    parser.add_argument(
        "--from-cache",
        action="store_true",
        help="train nothing: the main, scale, curves and ablation tables hold the trainings "
        "--out's cache has (e.g. run by other processes), each row with the seeds found; with "
        "--combine-with, added to the stored rows",
    )
    parser.add_argument(
        "--plan",
        action="store_true",
        help="train nothing and write nothing: list the trainings of the --suite suites (all: "
        "every one) that --out's cache lacks at --seeds, each with its estimated wall time (the "
        "median of the cache's like runs) and a command that trains it in a process of its own, "
        "then the commands that write the tables (the main, scale, curves and ablation ones "
        "--from-cache; the others evaluate what they lack)",
    )
    parser.add_argument(
        "--jobs",
        type=int,
        metavar="N",
        help="train what --plan lists N at a time, each in a process of its own (logs: "
        "--out/logs/<key>.log; longest first), then write the main, scale, curves and ablation "
        "tables from the cache as --from-cache does (with --combine-with's stored seeds) and run "
        "the other suites of --suite here (their evaluations); N: the cores to use (a training "
        "runs one torch thread, experiment.threads=1)",
    )
    parser.add_argument("--run-planned", metavar="SPEC", help=argparse.SUPPRESS)  # --jobs' workers
    args = parser.parse_args(argv)
    if args.run_planned:
        return _run_planned_cli(args.run_planned)
    if args.plan or args.jobs is not None:
        if args.from_cache:
            parser.error(
                f"{'--plan' if args.plan else '--jobs'} plans what is left to train: drop "
                "--from-cache"
            )
        if args.plan and args.jobs is not None:
            parser.error("--plan trains nothing and --jobs trains: pick one")
        if args.jobs is not None and args.jobs < 1:
            parser.error(f"--jobs must be at least 1, got {args.jobs}")
    common = dict(
        budget=args.budget,
        out=args.out,
        seeds=tuple(args.seeds) if args.seeds else None,
        write=True if args.write else (False if args.no_write else None),
        progress=args.progress,
        rl_baselines=not args.no_rl_baselines,
        main_scenarios=tuple(args.main_scenarios) if args.main_scenarios else None,
        scale_scenarios=tuple(args.scale_scenarios) if args.scale_scenarios else None,
        ablation_scenario=args.ablation_scenario,
        combine_with=args.combine_with,
        methods=tuple(args.methods) if args.methods else None,
        replace_stored=tuple(args.replace_stored) if args.replace_stored else None,
    )
    from c2t_env.errors import DatasetNotFoundError

    try:
        if args.plan:
            return _print_plan(args, common)
        if args.jobs is not None:
            try:
                return _run_with_jobs(args, common)
            except KeyboardInterrupt:  # execute_plan said what it stopped
                return 130
        run_suites(args.suite, from_cache=args.from_cache, **common)
    except (SuiteError, DatasetNotFoundError) as exc:  # a missing dataset says where to get it
        parser.error(str(exc))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
