"""The label store (keys, resume after SIGKILL, concurrent writers, exports) and label sets."""

from __future__ import annotations

import csv
import math
import os
import signal
import sqlite3
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from c2t_reward.observe.buffer import ObservationBuffer
from c2t_reward.prefer.judges.base import Judge
from c2t_reward.prefer.judges.rubric import RubricJudge
from c2t_reward.prefer.labels import (
    LabelError,
    LabelSet,
    LabelStore,
    caption_signature,
    label_key,
    label_pairs,
    pair_template,
    template_weights,
)
from c2t_reward.prefer.pairs import PairConfig, sample_pairs
from c2t_reward.prefer.prompts import load_prompt
from c2t_reward.records import random_records


def make_buffer(n: int = 60, seed: int = 0) -> ObservationBuffer:
    return ObservationBuffer.from_records(random_records(n, seed=seed), 0, {"scenario": "synth"})


class CountingJudge(RubricJudge):
    """The rubric, counting the questions it is asked."""

    def __init__(self) -> None:
        super().__init__()
        self.asked: list[tuple[str, str]] = []

    def judge(self, prompt: str, caption_1: str, caption_2: str):
        self.asked.append((caption_1, caption_2))
        return super().judge(prompt, caption_1, caption_2)


class FirstJudge(Judge):
    """Always answers 1: a judge with a pure position bias."""

    name = "first"

    @property
    def model_id(self) -> str:
        return "first/1"

    def judge(self, prompt: str, caption_1: str, caption_2: str):
        return 1


class BadJudge(FirstJudge):
    name = "bad"

    def judge(self, prompt: str, caption_1: str, caption_2: str):
        return "1"


def expected_keys(buf: ObservationBuffer, pairs, judge: Judge, prompt) -> set[str]:
    ident = (prompt.sha256, judge.name, judge.model_id, buf.schema_hash)
    keys = set()
    for i, j in zip(pairs.a, pairs.b, strict=True):
        keys.add(label_key(*ident, buf.captions[i], buf.captions[j]))
        keys.add(label_key(*ident, buf.captions[j], buf.captions[i]))
    return keys


def db_keys(path: Path) -> list[str]:
    with sqlite3.connect(path) as con:
        return [r[0] for r in con.execute("SELECT key FROM labels")]


# ------------------------------------------------------------------------------- keys, reruns
def test_label_key_is_ordered_and_covers_every_part() -> None:
    parts = ["p" * 64, "rubric", "rubric/1()", "abc", "cap one", "cap two"]
    base = label_key(*parts)
    assert len(base) == 64
    assert label_key(*parts[:4], parts[5], parts[4]) != base  # ordered
    for i in range(6):
        changed = list(parts)
        changed[i] += "x"
        assert label_key(*changed) != base
    # no ambiguity from where one part ends and the next starts
    assert label_key("a;", "b", *parts[2:]) != label_key("a", ";b", *parts[2:])


def test_rerun_never_asks_twice(tmp_path) -> None:
    buf = make_buffer()
    pairs = sample_pairs(buf, 80, seed=1)
    prompt = load_prompt("default")
    judge = CountingJudge()
    first = label_pairs(buf, pairs, judge, prompt, tmp_path / "l.sqlite", progress=False)
    assert len(judge.asked) == len(set(judge.asked)) == first.stats.questions == 160
    assert first.stats.asked == 160 and first.stats.cached == 0
    judge.asked.clear()
    again = label_pairs(buf, pairs, judge, prompt, tmp_path / "l.sqlite", progress=False)
    assert judge.asked == [] and again.stats.asked == 0 and again.stats.cached == 160
    np.testing.assert_array_equal(again.label, first.label)
    # more pairs: only the new questions are asked
    more = sample_pairs(buf, 120, seed=1)
    third = label_pairs(buf, more, judge, prompt, tmp_path / "l.sqlite", progress=False)
    old = expected_keys(buf, pairs, judge, prompt)
    new = expected_keys(buf, more, judge, prompt)
    assert third.stats.asked == len(new - old) == len(judge.asked)
    # another prompt, another judge setting: new keys
    judge.asked.clear()
    label_pairs(buf, pairs, judge, "safety", tmp_path / "l.sqlite", progress=False)
    assert len(judge.asked) == 160


def test_decisive_needs_both_orders_to_agree(tmp_path) -> None:
    buf = make_buffer()
    pairs = sample_pairs(buf, 50, seed=2)
    biased = label_pairs(buf, pairs, FirstJudge(), "default", tmp_path / "l.sqlite", progress=False)
    s = biased.stats
    assert s.decisive == 0 and s.decisive_rate == 0 and s.order_agreement == 0 and s.balance == 1
    assert len(biased) == 0 and (biased.verdict_1 == 1).all() and (biased.verdict_2 == 1).all()
    db = tmp_path / "l.sqlite"
    one = label_pairs(buf, pairs, FirstJudge(), "default", db, both_orders=False, progress=False)
    assert one.stats.decisive == 50 and math.isnan(one.stats.order_agreement)
    assert one.stats.asked == 0  # the first orders were stored by the run above

    rubric = label_pairs(
        buf, pairs, RubricJudge(), "default", tmp_path / "l.sqlite", progress=False
    )
    s = rubric.stats
    assert s.order_agreement == 1.0  # the rubric has no position bias
    assert s.decisive == len(rubric) and 0 < s.decisive_rate <= 1
    assert 0.2 < s.balance < 0.8
    # label 1 <=> a preferred, and the rubric agrees when asked directly
    judge, text = RubricJudge(), load_prompt("default").text
    for a, b, y, win in zip(
        rubric.a_idx, rubric.b_idx, rubric.label, rubric.preferred, strict=True
    ):
        assert judge.judge(text, buf.captions[a], buf.captions[b]) == y
        assert win == (a if y == 1 else b)


def test_bad_judge_answer_is_an_error(tmp_path) -> None:
    buf = make_buffer(20)
    pairs = sample_pairs(buf, 5)
    with pytest.raises(LabelError, match="answered '1'"):
        label_pairs(buf, pairs, BadJudge(), "default", tmp_path / "l.sqlite", progress=False)


# ------------------------------------------------------------------------------- templates
def test_template_weights_are_inverse_frequency_with_mean_one() -> None:
    w = template_weights(["a", "a", "a", "b"])
    np.testing.assert_allclose(w, np.array([1 / 3, 1 / 3, 1 / 3, 1.0]) / 0.5)
    assert w.mean() == pytest.approx(1.0)
    assert len(template_weights([])) == 0
    c = random_records(2, seed=3)
    from c2t_reward.observe.captions import render_caption

    s1, s2 = caption_signature(render_caption(c[0])), caption_signature(render_caption(c[1]))
    assert pair_template(s1, s2) == pair_template(s2, s1)
    assert s1.startswith("phase=") and "ttc=" in s1 and "red=" in s1


def test_label_set_weights_and_round_trip(tmp_path) -> None:
    buf = make_buffer(80, seed=5)
    pairs = sample_pairs(buf, 150, seed=3)
    ls = label_pairs(buf, pairs, RubricJudge(), "default", tmp_path / "l.sqlite", progress=False)
    assert ls.weight.mean() == pytest.approx(1.0)
    counts = Counter(ls.template.tolist())
    for t, w in zip(ls.template, ls.weight, strict=True):
        assert w * counts[t] == pytest.approx(ls.weight[0] * counts[ls.template[0]])
    path = ls.save(tmp_path / "set.npz")
    back = LabelSet.load(path)
    for name in ("a_idx", "b_idx", "label", "weight", "template", "verdict_1", "verdict_2"):
        np.testing.assert_array_equal(getattr(back, name), getattr(ls, name))
    assert back.stats == ls.stats
    assert back.metadata["schema_hash"] == buf.schema_hash
    assert back.metadata["prompt_sha256"] == load_prompt("default").sha256
    junk = tmp_path / "junk.npz"
    np.savez(junk, a=np.zeros(2))
    with pytest.raises(LabelError, match=r"junk\.npz"):
        LabelSet.load(junk)


# ------------------------------------------------------------------------------- store
def test_store_is_wal_exports_and_statistics(tmp_path) -> None:
    buf = make_buffer()
    pairs = sample_pairs(buf, 40, seed=4)
    db = tmp_path / "l.sqlite"
    ls = label_pairs(buf, pairs, RubricJudge(), "default", db, progress=False)
    with LabelStore(db) as store:
        assert store._db.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
        assert len(store) == 80 and store.integrity_check() == "ok"
        parquet = store.export_parquet(tmp_path / "l.parquet")
        csv_path = store.export_csv(tmp_path / "l.csv")
        stats = store.statistics()
    table = pq.read_table(parquet)
    assert table.num_rows == 80
    assert set(table.column("verdict").to_pylist()) <= {0, 1, 2}
    assert table.column_names[:2] == ["key", "pair_key"]
    with open(csv_path, newline="", encoding="utf-8") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == 80 and rows[0]["judge"] == "rubric"
    assert {r["key"] for r in rows} == set(table.column("key").to_pylist())
    (row,) = stats
    assert row["judge"] == "rubric" and row["questions"] == 80 and row["both_orders"] == 40
    assert row["decisive"] == ls.stats.decisive and row["order_agreement"] == 1.0


def test_store_rejects_other_files(tmp_path) -> None:
    junk = tmp_path / "junk.sqlite"
    junk.write_bytes(b"this is not sqlite at all" * 100)
    with pytest.raises(LabelError, match=r"junk\.sqlite"):
        LabelStore(junk)
    other = tmp_path / "other.sqlite"
    with sqlite3.connect(other) as con:
        con.execute("CREATE TABLE labels (x INTEGER)")
    with pytest.raises(LabelError, match=r"other\.sqlite"):
        LabelStore(other)


# ------------------------------------------------------------------------------- processes
_OPEN_AT = """
import sys, time
from c2t_reward.control.cache import AnswerCache
from c2t_reward.prefer.labels import LabelStore
start = float(sys.argv[2])
while time.time() < start:
    pass
with {"labels": LabelStore, "answers": AnswerCache}[sys.argv[3]](sys.argv[1]) as store:
    print(len(store))
"""


@pytest.mark.parametrize("kind", ["labels", "answers"])
def test_processes_opening_a_new_store_at_once_all_get_it(tmp_path, kind) -> None:
    """Six processes open one new label store (or LLM answer cache) at the same instant, ten
    times over: every open succeeds (SQLite says "database is locked" at once to some of them,
    without waiting; before the stores retried, about 3 % of such opens failed here)."""
    for round_ in range(10):
        db = tmp_path / f"r{round_}" / "store.sqlite"
        start = time.time() + 1.5  # after every interpreter has started
        procs = [
            subprocess.Popen(
                [sys.executable, "-c", _OPEN_AT, str(db), str(start), kind],
                stdout=subprocess.PIPE,
                stderr=subprocess.PIPE,
                text=True,
            )
            for _ in range(6)
        ]
        for p in procs:
            out, err = p.communicate(timeout=120)
            assert p.returncode == 0 and out.strip() == "0", err


def _label_command(buffer: Path, db: Path, out: Path, n_pairs: int, seed: int, sleep: float):
    return [
        sys.executable,
        "-m",
        "c2t_reward.cli.reward",
        "label",
        "--buffer",
        str(buffer),
        "--pairs",
        str(n_pairs),
        "--db",
        str(db),
        "--out",
        str(out),
        "--seed",
        str(seed),
        "--batch-size",
        "4",
        "--judge-sleep",
        str(sleep),
        "--quiet",
    ]


def _count(db: Path) -> int:
    try:
        with sqlite3.connect(db, timeout=10) as con:
            return int(con.execute("SELECT COUNT(*) FROM labels").fetchone()[0])
    except sqlite3.OperationalError:  # not created yet
        return 0


def test_killed_labelling_resumes_without_loss_or_duplicates(tmp_path) -> None:
    buf = make_buffer(120, seed=7)
    path = buf.save(tmp_path / "buf.npz")
    db = tmp_path / "l.sqlite"
    n_pairs = 300
    pairs = sample_pairs(buf, n_pairs, PairConfig(), seed=0)
    want = expected_keys(buf, pairs, RubricJudge(), load_prompt("default"))
    command = _label_command(path, db, tmp_path / "set.npz", n_pairs, seed=0, sleep=0.004)
    done = 0
    for kill_at in (40, 200, 420):  # kill three times, at different moments
        proc = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        deadline = time.monotonic() + 60
        while _count(db) < kill_at and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.01)
        assert proc.poll() is None, "the labelling finished before it could be killed"
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
        assert proc.returncode == -signal.SIGKILL
        after = _count(db)
        assert done <= after < len(want)  # nothing committed is lost
        done = after
        keys = db_keys(db)
        assert len(keys) == len(set(keys)) and set(keys) <= want

    rerun = subprocess.run(
        _label_command(path, db, tmp_path / "set.npz", n_pairs, seed=0, sleep=0.0),
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert rerun.returncode == 0, rerun.stderr
    assert f"{len(want) - done} / {done}" in rerun.stdout  # asked now / from the store
    keys = db_keys(db)
    assert len(keys) == len(set(keys)) == len(want) and set(keys) == want
    with LabelStore(db) as store:
        assert store.integrity_check() == "ok"
    # every stored verdict is the one an uninterrupted run gives
    fresh = label_pairs(
        buf, pairs, RubricJudge(), "default", tmp_path / "fresh.sqlite", progress=False
    )
    resumed = LabelSet.load(tmp_path / "set.npz")
    np.testing.assert_array_equal(resumed.verdict_1, fresh.verdict_1)
    np.testing.assert_array_equal(resumed.verdict_2, fresh.verdict_2)


def test_concurrent_writers(tmp_path) -> None:
    buf = make_buffer(100, seed=8)
    path = buf.save(tmp_path / "buf.npz")
    db = tmp_path / "l.sqlite"
    procs = [
        subprocess.Popen(
            _label_command(path, db, tmp_path / f"set{seed}.npz", 150, seed=seed, sleep=0.001),
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
        )
        for seed in (0, 1)
    ]
    for p in procs:
        _, err = p.communicate(timeout=120)
        assert p.returncode == 0, err
    judge, prompt = RubricJudge(), load_prompt("default")
    want = set()
    for seed in (0, 1):
        want |= expected_keys(buf, sample_pairs(buf, 150, seed=seed), judge, prompt)
    keys = db_keys(db)
    assert len(keys) == len(set(keys)) == len(want) and set(keys) == want
    with LabelStore(db) as store:
        assert store.integrity_check() == "ok"
    for seed in (0, 1):
        assert LabelSet.load(tmp_path / f"set{seed}.npz").stats.order_agreement == 1.0


def _asked_and_cached(stdout: str) -> tuple[int, int]:
    line = next(x for x in stdout.splitlines() if "asked now / from the store" in x)
    asked, _, cached = line.split("store")[-1].strip(" |│").partition(" / ")
    return int(asked), int(cached.strip(" |│"))


def test_concurrent_labellers_share_the_questions(tmp_path) -> None:
    """Two labellers of the same pairs on one store: each question is asked once in all."""
    buf = make_buffer(100, seed=9)
    path = buf.save(tmp_path / "buf.npz")
    db = tmp_path / "l.sqlite"
    n_pairs = 200
    want = expected_keys(
        buf, sample_pairs(buf, n_pairs, seed=0), RubricJudge(), load_prompt("default")
    )
    procs = [
        subprocess.Popen(
            # 20 ms a question: the run outlasts the second interpreter's start on a loaded
            # machine (at 3 ms the first labeller could finish alone under the full suite)
            _label_command(path, db, tmp_path / f"set{k}.npz", n_pairs, seed=0, sleep=0.02),
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for k in (0, 1)
    ]
    asked = []
    for p in procs:
        out, err = p.communicate(timeout=120)
        assert p.returncode == 0, err
        n_asked, n_cached = _asked_and_cached(out)
        assert n_asked + n_cached == len(want)
        asked.append(n_asked)
    assert sum(asked) == len(want)  # nobody asked a question twice
    assert min(asked) > 0  # and both did work (they overlapped)
    keys = db_keys(db)
    assert len(keys) == len(set(keys)) == len(want)
    with sqlite3.connect(db) as con:
        assert con.execute("SELECT COUNT(*) FROM in_flight").fetchone()[0] == 0
    a, b = (LabelSet.load(tmp_path / f"set{k}.npz") for k in (0, 1))
    np.testing.assert_array_equal(a.verdict_1, b.verdict_1)


def test_a_dead_labellers_claims_are_taken_over(tmp_path) -> None:
    import socket

    buf = make_buffer(40, seed=3)
    pairs = sample_pairs(buf, 30, seed=0)
    judge, prompt = CountingJudge(), load_prompt("default")
    want = expected_keys(buf, pairs, judge, prompt)
    dead = subprocess.run(
        [sys.executable, "-c", "import os; print(os.getpid())"],
        text=True,
        capture_output=True,
        check=True,
    ).stdout.strip()
    db = tmp_path / "l.sqlite"
    with LabelStore(db), sqlite3.connect(db) as con:
        con.executemany(
            "INSERT INTO in_flight (key, owner, claimed) VALUES (?, ?, ?)",
            [(k, f"{socket.gethostname()}:{dead}:dead", time.time()) for k in want],
        )
    started = time.monotonic()
    labels = label_pairs(buf, pairs, judge, prompt, db, progress=False, poll_s=0.05)
    assert time.monotonic() - started < 30  # not the 600 s claim timeout
    assert labels.stats.asked == len(want) == len(judge.asked)


def test_a_damaged_store_is_refused_on_open(tmp_path) -> None:
    db = tmp_path / "l.sqlite"
    buf = make_buffer(40, seed=4)
    label_pairs(buf, sample_pairs(buf, 20, seed=0), RubricJudge(), "default", db, progress=False)
    with sqlite3.connect(db) as con:  # the index now claims to be over another column
        con.execute("PRAGMA writable_schema = ON")
        con.execute(
            "UPDATE sqlite_master SET sql = 'CREATE INDEX labels_pair_key ON labels (judge)' "
            "WHERE name = 'labels_pair_key'"
        )
    with pytest.raises(LabelError, match=r"l\.sqlite: the label store is damaged"):
        LabelStore(db)
