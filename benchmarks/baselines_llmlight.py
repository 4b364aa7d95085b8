"""Validation of the DQN baselines against LLMLight's Table 2, under LLMLight's protocol.

Trains each ``--algos`` baseline (``recipes.dqn``) on each ``--datasets`` flow with the
protocol of the published numbers: ``env.protocol=llmlight`` (30 s decisions with a 5 s yellow
inside, lane changing), one episode per round (LLMTSCS ``run_<model>.py``: one generator),
``--rounds`` rounds (LLMTSCS: 100) with the authors' hyper-parameters (``conf/algo/``), then
reports LLMLight's ATT / AQL / AWT (``llm_att``, ``aql``, ``awt``: its metric code, the same
the rule-based rows of ``benchmarks/cityflow_agreement.py`` reproduce to the digit) as
LLMTSCS's pipeline does (``last_10_results``): the mean over evaluations after each of the
last 10 rounds (``experiment.eval_last=10``; runs trained before that option have only those
every ``--eval-every`` rounds, and the table counts them). They go beside
``c2t_env.oracle.LLMLIGHT_TABLE2``, the share off the published ATT, and whether the
published order among the RL baselines (Advanced-CoLight best, MPLight worst) holds.
``--algos mplight_llmtscs`` is MPLight with its authors' code's state and reward (raw counts,
``conf/algo/mplight_llmtscs.yaml``), compared with the published MPLight row; beside ``mplight``
the order is judged for each of the two.

Every run checkpoints every 5 rounds under ``--out`` and resumes where it stopped when started
again (a killed run loses at most 5 rounds); finished runs are read back, not rerun. Each run
records its wall time per invocation (``walltime.json``; a killed invocation's time is lost).
Runs of different algos or seeds can go in separate processes (``--algos`` or ``--seeds``
split) on separate cores; ``--table-only`` then collects them. With several ``--seeds`` each
row is the mean ± std over the seeds (and lists each seed's ATT), and the published order is
judged on the means.

``--write`` appends the table (with the rounds, seeds, wall times and each run's ATT over
rounds) to ``benchmarks/RESULTS.md`` and ``benchmarks/results/baselines_llmlight.json``, and
puts the table in the README between its ``baselines-llmlight`` markers.

Usage::

    python benchmarks/baselines_llmlight.py --datasets jinan_1 --algos mplight advanced_colight
    python benchmarks/baselines_llmlight.py --datasets hangzhou_2 --seeds 1 2
    python benchmarks/baselines_llmlight.py --datasets hangzhou_2 --algos mplight_llmtscs
    python benchmarks/baselines_llmlight.py --datasets jinan_1 hangzhou_2 --seeds 0 1 2 \\
        --table-only --write
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
import time
import warnings
from pathlib import Path

from _common import append_block, replace_section, run_meta, write_results

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
BEGIN, END = "<!-- baselines-llmlight:start -->", "<!-- baselines-llmlight:end -->"
DATASETS = ("jinan_1", "jinan_2", "jinan_3", "hangzhou_1", "hangzhou_2")
#: The RL baselines of LLMLight's Table 2, in its order (worst to best published ATT).
ALGOS = ("mplight", "colight", "advanced_colight")
#: Other flavours of a Table 2 baseline: algo -> the published row it is compared with.
#: ``mplight_llmtscs`` is MPLight with the state and reward of the authors' code.
PUBLISHED_AS = {"mplight_llmtscs": "mplight"}
METRICS = ("llm_att", "aql", "awt")


def run_dir(out: Path, dataset: str, algo: str, seed: int) -> Path:
    """Where one run keeps its checkpoint, metrics and ``eval.json``."""
    return out / dataset / algo / f"seed{seed}"


#: LLMTSCS's pipeline reports the mean test result over the last 10 rounds (``utils/pipeline.py``:
#: ``last_10_results``); so does this table.
LAST = 10


def overrides(dataset: str, algo: str, seed: int, args) -> list[str]:
    """The recipe overrides of one run, ``--set`` last (also what ``python -m recipes.dqn``
    takes)."""
    return [
        f"algo={algo}",
        f"env={dataset}",
        "env.protocol=llmlight",
        "env.num_envs=1",  # LLMTSCS: one generator, one episode per round
        f"experiment.iterations={args.rounds}",
        f"experiment.eval_every={args.eval_every}",
        f"experiment.eval_last={LAST}",  # an evaluation after each of the last 10 rounds
        "experiment.checkpoint_every=5",
        f"experiment.seed={seed}",
        *args.set,
    ]


def walltimes(path: Path) -> list[float]:
    """The wall seconds of each invocation that trained the run in ``path`` (none yet: [])."""
    file = path / "walltime.json"
    return json.loads(file.read_text()) if file.exists() else []


def train_one(out: Path, dataset: str, algo: str, seed: int, args) -> None:
    """Train (or resume, or skip if finished) one run; append its wall time."""
    from recipes.config import compose_config
    from recipes.dqn import train

    path = run_dir(out, dataset, algo, seed)
    path.mkdir(parents=True, exist_ok=True)
    if finished(path, args.rounds):
        print(f"{dataset} {algo} seed {seed}: done ({args.rounds} rounds), read back", flush=True)
        return
    over = overrides(dataset, algo, seed, args)
    resume = (path / "checkpoint.pt").exists()
    cfg = compose_config([*over, f"experiment.resume={str(resume).lower()}"])
    print(
        f"{dataset} {algo} seed {seed}: {'resuming' if resume else 'starting'}: "
        "python -m recipes.dqn " + " ".join(over),
        flush=True,
    )
    t0 = time.perf_counter()
    train(cfg, path)
    wall = walltimes(path)
    wall.append(time.perf_counter() - t0)
    (path / "walltime.json").write_text(json.dumps(wall))


def finished(path: Path, rounds: int) -> bool:
    """``path`` holds a run's final evaluation after ``rounds`` rounds."""
    summary = path / "eval.json"
    if not summary.exists():
        return False
    cfg = json.loads(summary.read_text())["config"]
    return int(cfg["experiment"]["iterations"]) == rounds


def collect(out: Path, dataset: str, algo: str, seed: int, args) -> dict | None:
    """A finished run's final metrics, wall time, curve of LLMLight's ATT, and the published
    numbers; ``None`` when the run has not finished."""
    from omegaconf import OmegaConf

    from c2t_env.oracle import LLMLIGHT_TABLE2
    from recipes.mappo import last_evals_mean, read_metrics

    path = run_dir(out, dataset, algo, seed)
    if not finished(path, args.rounds):
        return None
    summary = json.loads((path / "eval.json").read_text())
    rows = read_metrics(path / "metrics.csv")
    curve = [
        (int(r["charts/iteration"]) + 1, float(r["eval/llm_att"]))
        for r in rows
        if r.get("eval/llm_att") is not None
    ]
    # from the logged rows, not eval.json: runs trained before eval_last have none there
    last = last_evals_mean(rows, OmegaConf.create({"iterations": args.rounds, "eval_last": LAST}))
    published = LLMLIGHT_TABLE2.get((dataset, PUBLISHED_AS.get(algo, algo)))
    wall = walltimes(path)
    ours = {k: last["mean"][k] for k in METRICS}
    return {
        "dataset": dataset,
        "algo": algo,
        "rounds": args.rounds,
        "seed": seed,
        "frames": summary["frames"],
        "ours": ours,  # the mean over the evaluations after the last LAST rounds
        "last_evaluations": len(last["iterations"]),
        "final": {k: float(summary["eval"][k]) for k in METRICS},
        "published": dict(zip(METRICS, published, strict=True)) if published else None,
        "att_off": ours["llm_att"] / published[0] - 1.0 if published else math.nan,
        "best_round_att": min(curve, key=lambda c: c[1]) if curve else None,
        "curve": curve,
        "wall_s": sum(wall),
        "invocations": len(wall),
        "command": "python -m recipes.dqn " + " ".join(overrides(dataset, algo, seed, args)),
    }


def aggregate(runs: list[dict]) -> list[dict]:
    """One row per (dataset, algo): the metrics' mean and standard deviation over its seeds
    (population std; 0 for one seed), the share of the mean ATT off the published one, each
    seed's ATT and number of evaluations in the last rounds, the mean final-round ATT, and the
    wall time per run."""
    groups: dict[tuple[str, str], list[dict]] = {}
    for r in runs:
        groups.setdefault((r["dataset"], r["algo"]), []).append(r)
    rows = []
    for (dataset, algo), group in groups.items():
        group.sort(key=lambda r: r["seed"])
        ours = {k: statistics.fmean(r["ours"][k] for r in group) for k in METRICS}
        std = {k: statistics.pstdev(r["ours"][k] for r in group) for k in METRICS}
        published = group[0]["published"]
        rows.append(
            {
                "dataset": dataset,
                "algo": algo,
                "rounds": group[0]["rounds"],
                "seeds": [r["seed"] for r in group],
                "ours": ours,
                "std": std,
                "att_per_seed": [r["ours"]["llm_att"] for r in group],
                "published": published,
                "att_off": ours["llm_att"] / published["llm_att"] - 1.0 if published else math.nan,
                "last_evaluations": [r["last_evaluations"] for r in group],
                "final_att_mean": statistics.fmean(r["final"]["llm_att"] for r in group),
                "wall_s_per_run": statistics.fmean(r["wall_s"] for r in group),
            }
        )
    return rows


def order_holds(rows: list[dict], dataset: str) -> str:
    """Whether this dataset's rows rank Advanced-CoLight best and MPLight worst by (mean) ATT;
    with several MPLight flavours (:data:`PUBLISHED_AS`), judged for each with the others left
    out, the verdicts joined by "; "."""
    att = {r["algo"]: r["ours"]["llm_att"] for r in rows if r["dataset"] == dataset}
    mplights = [a for a in att if PUBLISHED_AS.get(a, a) == "mplight"]
    if not mplights or "advanced_colight" not in att or len(att) < 2:
        return "-"
    verdicts = []
    for mp in mplights:
        pool = {a: v for a, v in att.items() if a == mp or a not in mplights}
        best, worst = min(pool, key=pool.get), max(pool, key=pool.get)
        ok = best == "advanced_colight" and worst == mp
        verdicts.append(f"{'yes' if ok else 'no'} (best {best}, worst {worst})")
    if len(verdicts) == 1:
        return verdicts[0]
    return "; ".join(f"{mp}: {v}" for mp, v in zip(mplights, verdicts, strict=True))


def table(rows: list[dict]) -> list[str]:
    """The markdown table of :func:`aggregate`'s rows."""

    def fmt(m: dict | None, std: dict | None = None) -> str:
        if not m:
            return "-"
        if std is None or all(std[k] == 0 for k in METRICS):
            return " / ".join(f"{m[k]:.2f}" for k in METRICS)
        return " / ".join(f"{m[k]:.2f} ± {std[k]:.2f}" for k in METRICS)

    out = [
        f"| flow | baseline | rounds | seeds | ours ATT / AQL / AWT (last {LAST} rounds; mean ± "
        "std over seeds) | ATT per seed | evaluations in the last rounds | LLMLight Table 2 | "
        "ATT vs published | final-round ATT (mean) | wall per run (min) | "
        "published order holds |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        off = "-" if math.isnan(r["att_off"]) else f"{100 * r['att_off']:+.1f} %"
        out.append(
            f"| {r['dataset']} | {r['algo']} | {r['rounds']} | "
            f"{','.join(map(str, r['seeds']))} | {fmt(r['ours'], r['std'])} | "
            f"{', '.join(f'{a:.2f}' for a in r['att_per_seed'])} | "
            f"{', '.join(map(str, r['last_evaluations']))} | {fmt(r['published'])} | "
            f"{off} | {r['final_att_mean']:.2f} | "
            f"{r['wall_s_per_run'] / 60:.0f} | {order_holds(rows, r['dataset'])} |"
        )
    return out


def update_readme(lines: list[str]) -> bool:
    """The table between the README's markers; False (and the README left alone) without them."""
    return replace_section(README, BEGIN, END, "\n".join(lines))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--datasets", nargs="+", default=["jinan_1"], choices=DATASETS)
    parser.add_argument("--algos", nargs="+", default=list(ALGOS), help="DQN baselines")
    parser.add_argument("--rounds", type=int, default=100, help="rounds (LLMTSCS: 100)")
    parser.add_argument("--eval-every", type=int, default=5, help="evaluate every N rounds")
    parser.add_argument(
        "--seeds", nargs="+", type=int, default=[0], help="training seeds (mean ± std over them)"
    )
    parser.add_argument(
        "--out", type=Path, default=ROOT / "outputs" / "baselines_llmlight", help="run folders"
    )
    parser.add_argument(
        "--set",
        nargs="+",
        default=[],
        metavar="KEY=VALUE",
        help="further recipe overrides of every run (e.g. algo.exploration=joint; give the "
        "variant its own --out)",
    )
    parser.add_argument("--table-only", action="store_true", help="collect finished runs only")
    parser.add_argument("--write", action="store_true", help="append to RESULTS.md and JSON")
    args = parser.parse_args(argv)
    warnings.filterwarnings("ignore", message="PettingZoo in TorchRL is tested")
    sys.path.insert(0, str(ROOT))

    if not args.table_only:
        for dataset in args.datasets:
            for algo in args.algos:
                for seed in args.seeds:
                    train_one(args.out, dataset, algo, seed, args)
    runs = [
        r
        for dataset in args.datasets
        for algo in args.algos
        for seed in args.seeds
        if (r := collect(args.out, dataset, algo, seed, args)) is not None
    ]
    rows = aggregate(runs)
    lines = table(rows)
    print("\n".join(lines))
    if args.write and rows:
        seeds = ",".join(map(str, args.seeds))
        meta = run_meta(rounds=args.rounds, seeds=seeds, datasets=args.datasets, set=args.set)
        # a variant (--set) gets its own results file and leaves the README's table alone
        name = "baselines_llmlight" + ("_variant" if args.set else "")
        path = write_results(name, {**meta, "runs": runs}, rows)
        note = f"LLMLight protocol, {args.rounds} rounds of one episode, seeds {seeds}"
        append_block(name, meta, [lines], note=note + "".join(f", {o}" for o in args.set))
        readme = not args.set and update_readme(lines)
        print(
            f"wrote {path}, appended to benchmarks/RESULTS.md{', README updated' if readme else ''}"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
