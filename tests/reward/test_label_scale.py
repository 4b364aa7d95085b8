"""Labelling at scale: shards of the pair set, merged stores, throughput counters."""

from __future__ import annotations

import sqlite3
from dataclasses import asdict
from pathlib import Path

import numpy as np
import pytest

from c2t_reward.observe.buffer import ObservationBuffer
from c2t_reward.prefer.judges.base import Judge
from c2t_reward.prefer.judges.rubric import RubricJudge
from c2t_reward.prefer.labels import (
    LabelError,
    LabelRow,
    LabelStore,
    label_pairs,
    merge_stores,
    parse_shard,
    shard_of,
)
from c2t_reward.prefer.pairs import PairConfig, sample_pairs
from c2t_reward.prefer.prompts import load_prompt
from c2t_reward.records import random_records


def make_buffer(n: int = 60, seed: int = 0) -> ObservationBuffer:
    return ObservationBuffer.from_records(random_records(n, seed=seed), 0, {"scenario": "synth"})


def store_rows(path: Path) -> dict[str, LabelRow]:
    with LabelStore(path) as store:
        return {r.key: r for r in store.rows()}


class FlipJudge(Judge):
    """Answers the opposite of the rubric, under the rubric's name and model id: what a judge
    sampling above temperature 0 may do on a second labeller."""

    name = "rubric"

    def __init__(self) -> None:
        self.rubric = RubricJudge()

    @property
    def model_id(self) -> str:
        return self.rubric.model_id

    def judge(self, prompt: str, caption_1: str, caption_2: str):
        v = self.rubric.judge(prompt, caption_1, caption_2)
        return None if v is None else 3 - v


def test_parse_shard_and_its_errors() -> None:
    assert parse_shard("0/1") == (0, 1)
    assert parse_shard("3/4") == (3, 4)
    for bad in ("4/4", "-1/2", "1", "a/b", "1/0"):
        with pytest.raises(LabelError, match="expected K/N"):
            parse_shard(bad)


def test_shard_of_is_order_free_and_spreads() -> None:
    caps = [f"caption {i}" for i in range(400)]
    shards = [shard_of(caps[i], caps[i + 1], 4) for i in range(0, 400, 2)]
    assert shards == [shard_of(caps[i + 1], caps[i], 4) for i in range(0, 400, 2)]
    counts = np.bincount(shards, minlength=4)
    assert counts.min() >= 30  # 200 pairs over 4 shards: none nearly empty


def test_shards_split_the_pairs_and_merge_to_the_unsharded_store(tmp_path: Path) -> None:
    buf = make_buffer()
    pairs = sample_pairs(buf, 80, PairConfig(), seed=1)
    prompt = load_prompt("default")
    full = label_pairs(buf, pairs, RubricJudge(), prompt, tmp_path / "full.sqlite", progress=False)
    parts = []
    for k in range(3):
        ls = label_pairs(
            buf,
            pairs,
            RubricJudge(),
            prompt,
            tmp_path / f"s{k}.sqlite",
            progress=False,
            shard=(k, 3),
        )
        parts.append(ls)
        assert ls.metadata["shard"] == [k, 3]
        assert ls.metadata["throughput"]["shard"] == f"{k}/3"
    # the shards partition the pairs
    assert sum(len(p.pair_a) for p in parts) == len(pairs)
    assert all(len(p.pair_a) > 0 for p in parts)
    report = merge_stores(tmp_path / "merged.sqlite", [tmp_path / f"s{k}.sqlite" for k in range(3)])
    assert report["duplicates"] == 0 and report["conflicts"] == 0 and report["runs"] == 3
    merged, unsharded = store_rows(tmp_path / "merged.sqlite"), store_rows(tmp_path / "full.sqlite")
    assert set(merged) == set(unsharded)
    assert all(merged[k].verdict == unsharded[k].verdict for k in merged)
    # the merged store answers the whole pair set without asking the judge again
    again = label_pairs(
        buf, pairs, RubricJudge(), prompt, tmp_path / "merged.sqlite", progress=False
    )
    assert again.stats.asked == 0
    np.testing.assert_array_equal(again.verdict_1, full.verdict_1)
    np.testing.assert_array_equal(again.verdict_2, full.verdict_2)


def test_merge_duplicates_and_conflict_rules(tmp_path: Path) -> None:
    buf = make_buffer()
    pairs = sample_pairs(buf, 30, PairConfig(), seed=2)
    prompt = load_prompt("default")
    label_pairs(buf, pairs, RubricJudge(), prompt, tmp_path / "a.sqlite", progress=False)
    label_pairs(buf, pairs, RubricJudge(), prompt, tmp_path / "b.sqlite", progress=False)
    label_pairs(buf, pairs, FlipJudge(), prompt, tmp_path / "flip.sqlite", progress=False)
    a, flip = store_rows(tmp_path / "a.sqlite"), store_rows(tmp_path / "flip.sqlite")
    assert set(a) == set(flip)  # same judge configuration: the same keys
    differ = {k for k in a if a[k].verdict != flip[k].verdict}
    assert differ

    # same key, same verdict: kept once
    report = merge_stores(tmp_path / "ab.sqlite", [tmp_path / "a.sqlite", tmp_path / "b.sqlite"])
    assert report["labels"] == len(a) and report["duplicates"] == len(a)
    assert report["conflicts"] == 0

    # first: the earliest answer wins, whichever input holds it
    ins = [tmp_path / "flip.sqlite", tmp_path / "a.sqlite"]  # flip listed first, answered later
    report = merge_stores(tmp_path / "first.sqlite", ins)
    assert report["conflicts"] == len(differ)
    first = store_rows(tmp_path / "first.sqlite")
    assert all(first[k].verdict == a[k].verdict for k in a)

    # undecided: conflicting keys become 0, the others keep their verdict
    merge_stores(tmp_path / "und.sqlite", ins, on_conflict="undecided")
    und = store_rows(tmp_path / "und.sqlite")
    assert all(und[k].verdict == 0 for k in differ)
    assert all(und[k].verdict == a[k].verdict for k in set(a) - differ)

    with pytest.raises(LabelError, match=r"has verdict .* on_conflict first or undecided"):
        merge_stores(tmp_path / "err.sqlite", ins, on_conflict="error")
    with pytest.raises(LabelError, match="exists; merge writes a new store"):
        merge_stores(tmp_path / "first.sqlite", ins)
    with pytest.raises(LabelError, match="no such label store"):
        merge_stores(tmp_path / "x.sqlite", [tmp_path / "missing.sqlite"])
    with pytest.raises(LabelError, match="on_conflict: expected one of first, undecided, error"):
        merge_stores(tmp_path / "y.sqlite", ins, on_conflict="last")


def test_equal_times_resolve_to_the_earlier_input(tmp_path: Path) -> None:
    """``first`` on equal answer times: the input listed first."""
    row = dict(
        key="k" * 64,
        pair_key="p" * 64,
        prompt_sha256="s" * 64,
        prompt_name="default",
        judge="rubric",
        model_id="m",
        schema_hash="h",
        caption_1="c1",
        caption_2="c2",
        verdict=1,
        created=100.0,
    )
    with LabelStore(tmp_path / "one.sqlite") as store:
        store.put_many([LabelRow(**row)])
    with LabelStore(tmp_path / "two.sqlite") as store:
        store.put_many([LabelRow(**{**row, "verdict": 2})])
    merge_stores(tmp_path / "m12.sqlite", [tmp_path / "one.sqlite", tmp_path / "two.sqlite"])
    merge_stores(tmp_path / "m21.sqlite", [tmp_path / "two.sqlite", tmp_path / "one.sqlite"])
    assert store_rows(tmp_path / "m12.sqlite")[row["key"]].verdict == 1
    assert store_rows(tmp_path / "m21.sqlite")[row["key"]].verdict == 2


def test_runs_are_recorded_and_an_old_store_gains_the_table(tmp_path: Path) -> None:
    buf = make_buffer()
    pairs = sample_pairs(buf, 20, PairConfig(), seed=3)
    db = tmp_path / "s.sqlite"
    ls = label_pairs(buf, pairs, RubricJudge(), "default", db, progress=False)
    label_pairs(buf, pairs, RubricJudge(), "default", db, progress=False)  # all cached
    with LabelStore(db) as store:
        runs = store.runs()
    assert [r["questions_asked"] for r in runs] == [ls.stats.asked, 0]
    assert runs[0]["labels_per_s"] > 0 and runs[1]["labels_per_s"] == 0.0
    assert runs[0]["calls"] == 0  # the rubric keeps no call counters
    assert runs[0] == ls.metadata["throughput"]
    # a store written before the runs table existed opens and records
    with sqlite3.connect(db) as con:
        con.execute("DROP TABLE runs")
    with LabelStore(db) as store:
        assert store.runs() == []
        store.record_run({"questions_asked": 1, "started": 1.0})
        assert store.runs() == [{"questions_asked": 1, "started": 1.0}]
    assert asdict(ls.stats)["pairs"] == 20


def test_cli_shards_and_merge(tmp_path: Path) -> None:
    from c2t_reward.cli.reward import main

    buf = make_buffer()
    buf.save(tmp_path / "buf.npz")
    common = ["label", "--buffer", str(tmp_path / "buf.npz"), "--pairs", "40", "--quiet"]
    for k in range(2):
        db = str(tmp_path / f"s{k}.sqlite")
        assert main([*common, "--db", db, "--shard", f"{k}/2"]) == 0
        assert (tmp_path / f"s{k}.default.rubric.shard{k}of2.labelset.npz").exists()
    assert main([*common, "--db", str(tmp_path / "full.sqlite")]) == 0
    ins = [str(tmp_path / "s0.sqlite"), str(tmp_path / "s1.sqlite")]
    assert main(["merge-labels", str(tmp_path / "m.sqlite"), *ins]) == 0
    assert set(store_rows(tmp_path / "m.sqlite")) == set(store_rows(tmp_path / "full.sqlite"))
    assert main([*common, "--db", str(tmp_path / "x.sqlite"), "--shard", "2/2"]) == 2
