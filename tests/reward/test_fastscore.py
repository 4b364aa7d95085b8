"""The compiled inference path of the scorer (c2t_reward.distil.fastscore) against the torch path.

The compiled path must give the very tokens the rendered captions give (ids and value features,
exactly), and the torch path's scores up to float32 rounding, for every supported scorer and
caption variant; anything it cannot do must fall back to the torch path or raise its errors.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from test_scorer import FAST, Pairs, make_records

from c2t_reward.distil.fastscore import (
    _K_ROUND0,
    _K_ROUND1,
    CompiledScorer,
    _round_slots,
    _times_ten,
    unsupported_reason,
)
from c2t_reward.distil.scorer import ScorerConfigError, ScorerInputError
from c2t_reward.observe.captions import SLOTS, CaptionError, render_captions
from c2t_reward.records import empty_records

RTOL, ATOL = 1e-5, 1e-5


@pytest.fixture(scope="module")
def data() -> Pairs:
    return Pairs(n_obs=300, n_pairs=1200, seed=3)


@pytest.fixture(scope="module")
def scorers(data: Pairs) -> dict[str, object]:
    """Small scorers of every compiled kind (weights matter little: agreement is the test)."""
    quick = {"epochs": 3, "patience": 3}
    out = {
        "fusion": data.fit(variant="fusion", **quick).scorer,
        "caption_only": data.fit(variant="caption_only", **quick).scorer,
        "numeric_only": data.fit(variant="numeric_only", **quick).scorer,
        "two_heads": data.fit(variant="fusion", n_heads=2, head_weights=(0.7, 0.3), **quick).scorer,
        "narrow": data.fit(variant="fusion", d_model=12, conv_kernel=3, **quick).scorer,
        "truncated": data.fit(variant="fusion", max_tokens=40, **quick).scorer,
    }
    numeric_captions = render_captions(data.records, "numeric_only")
    out["numeric_captions"] = _fit_with_captions(data, numeric_captions, "numeric_only", quick)
    return out


def _fit_with_captions(data: Pairs, captions: list[str], caption_variant: str, quick: dict):
    from c2t_reward.distil.scorer import ScorerConfig, fit

    return fit(
        data.records[data.a],
        data.records[data.b],
        [captions[i] for i in data.a],
        [captions[i] for i in data.b],
        data.labels,
        data.weights,
        ScorerConfig(**{**FAST, **quick, "caption_variant": caption_variant}),
    ).scorer


def edge_records(n: int, seed: int) -> np.ndarray:
    """Records full of the values that rounding and tokenizing get wrong most easily."""
    rng = np.random.default_rng(seed)
    rec = make_records(n, rng)
    ties = rng.integers(-400, 400, (n, 4)) / 4.0  # x.25, x.75: exact ties at one decimal
    rec["pressure"] = ties
    rec["delay"] = rng.choice([0.05, 0.15, 0.25, 0.35, 2.45, -0.04, 1e5 + 0.05, 0.0, -0.0], n)
    rec["elapsed"] = rng.choice([0.5, 1.5, 2.5, -0.5, 29.5, 30.0], n)
    rec["near_acc"] = np.where(rng.random(n) < 0.5, -rng.uniform(0, 0.049, n), rec["near_acc"])
    rec["ttc_p50"][rng.random(n) < 0.3] = np.nan
    rec["ttc_p10"][rng.random(n) < 0.1] = np.inf  # optional: reads "none"
    rec["near_distance"][rng.random(n) < 0.1] = 70000.0  # the largest number bucket
    return rec


def encoded_by_text(scorer, records: np.ndarray):
    return scorer.tokenizer.encode(render_captions(records, scorer.caption_variant))


# ------------------------------------------------------------------------------ tokens
@pytest.mark.parametrize("name", ["fusion", "numeric_captions", "truncated"])
def test_tokens_equal_the_rendered_captions(scorers: dict, name: str) -> None:
    scorer = scorers[name]
    for records in (make_records(400, np.random.default_rng(5)), edge_records(400, 6)):
        fast = scorer.compiled.encode(records)
        text = encoded_by_text(scorer, records)
        assert np.array_equal(fast.lengths, text.lengths)
        assert np.array_equal(fast.ids, text.ids)
        assert np.array_equal(fast.values, text.values)
        assert np.array_equal(fast.mask, text.mask)
    if name == "truncated":
        assert fast.lengths.max() == 40


@settings(max_examples=60, deadline=None)
@given(
    values=st.lists(
        st.one_of(
            st.floats(-1e6, 1e6, allow_nan=False),
            st.integers(-4000, 4000).map(lambda k: k / 20.0),
            st.integers(-4000, 4000).map(lambda k: k / 8.0),
        ),
        min_size=len(SLOTS),
        max_size=len(SLOTS),
    ),
    missing=st.lists(st.booleans(), min_size=5, max_size=5),
)
def test_tokens_equal_for_any_values(
    scorers: dict, values: list[float], missing: list[bool]
) -> None:
    rec = empty_records(1)
    for slot, v in zip(SLOTS, values, strict=True):
        if rec.dtype[slot.field].kind in "iub":  # integer fields (phase, the flag)
            v = int(np.clip(v, -100, 100))
        if slot.index is None:
            rec[slot.field] = v
        else:
            rec[slot.field][0, slot.index] = v
    optional = ("ttc_p10", "ttc_p50", "near_speed", "near_acc", "near_distance")
    for flag, field in zip(missing, optional, strict=True):
        if flag:
            rec[field] = np.nan
    scorer = scorers["fusion"]
    fast, text = scorer.compiled.encode(rec), encoded_by_text(scorer, rec)
    assert np.array_equal(fast.ids, text.ids)
    assert np.array_equal(fast.values, text.values)


def test_rounding_to_a_tenth_equals_python_formatting(scorers: dict) -> None:
    # Score first: numba compiles the functions a kernel calls with the kernel's flags, and a
    # fastmath kernel calling the rounding once made the product error read 0 (ties broken
    # wrongly), for every later caller too (through the cache).
    scorers["fusion"].score(make_records(5, np.random.default_rng(0)))
    # 10 * 14.850000000000001 = 148.50000000000001421...: fl() gives 148.5, the error 2**-46
    assert _times_ten(14.850000000000001) == (148.5, 2.0**-46)
    rng = np.random.default_rng(0)
    values = np.concatenate(
        [
            rng.integers(-40000, 40000, 20000) / 40.0,  # exact ties
            (rng.integers(-(10**6), 10**6, 20000) + 0.5) / 10.0,  # near-ties that are not ties
            rng.normal(0, 100, 20000),
            np.arange(-3000, 3000) * 0.05,
            [0.05, 0.15, 0.25, 0.35, 0.45, -0.05, -0.25, 1e14 + 0.25, -0.0, 5e-324],
            [14.850000000000001, -14.850000000000001, 2.4499999999999997, 0.35000000000000003],
        ]
    ).reshape(-1, 1)
    out, exact = np.empty_like(values), np.empty(values.shape, dtype=bool)
    assert _round_slots(values, np.array([_K_ROUND1]), out, exact) == 0
    expected = np.array([float(f"{v:.1f}") for v in values[:, 0]])
    assert np.array_equal(out[:, 0], expected)
    assert not np.any(np.signbit(out[out == 0]))  # "-0.0" reads "0.0"
    # integers: ties to even like round()
    ints = np.array([[0.5], [1.5], [2.5], [-0.5], [-1.5], [1e15 + 0.0]])
    _round_slots(ints, np.array([_K_ROUND0]), out[: len(ints)], exact[: len(ints)])
    assert np.array_equal(out[: len(ints), 0], [float(round(v)) for v in ints[:, 0]])
    # beyond the exact range the kernel asks Python
    big = np.array([[1e300]])
    assert _round_slots(big, np.array([_K_ROUND1]), np.empty_like(big), np.empty((1, 1), bool)) == 1


# ------------------------------------------------------------------------------ scores
@pytest.mark.parametrize(
    "name",
    [
        "fusion",
        "caption_only",
        "numeric_only",
        "two_heads",
        "narrow",
        "truncated",
        "numeric_captions",
    ],
)
def test_scores_match_the_torch_path(scorers: dict, name: str) -> None:
    scorer = scorers[name]
    assert isinstance(scorer.compiled, CompiledScorer)
    for records in (make_records(300, np.random.default_rng(8)), edge_records(300, 9)):
        fast = scorer.score(records)
        ref = scorer.score(records, backend="torch")
        assert fast.dtype == np.float64
        np.testing.assert_allclose(fast, ref, rtol=RTOL, atol=ATOL)
        np.testing.assert_allclose(
            scorer.score_heads(records),
            scorer.score_heads(records, backend="torch"),
            rtol=RTOL,
            atol=ATOL,
        )
        # a record's score does not depend on its batch
        single = np.array([scorer.score(records[i : i + 1])[0] for i in range(20)])
        assert np.array_equal(single, fast[:20])
        assert np.array_equal(scorer.score(records), fast)  # deterministic


def test_other_record_layouts_give_the_same_scores(scorers: dict) -> None:
    scorer = scorers["fusion"]
    records = edge_records(200, 11)
    base = scorer.score(records)
    # strided view, and the fields in other types and order with extra fields
    assert np.array_equal(scorer.score(records[::2]), base[::2])
    names = list(records.dtype.names)
    other = np.dtype(
        [("extra", "f8")]
        + [
            (
                f,
                "f4" if f in ("elapsed", "throughput") else records.dtype[f].base.str,
                records.dtype[f].shape,
            )
            if records.dtype[f].shape
            else (f, "i2" if f == "phase" else records.dtype[f].base.str)
            for f in reversed(names)
        ]
    )
    converted = np.zeros(len(records), dtype=other)
    for f in names:
        converted[f] = records[f]
    np.testing.assert_allclose(
        scorer.score(converted), scorer.score(converted, backend="torch"), rtol=RTOL, atol=ATOL
    )
    # big-endian fields: read through NumPy instead of the bytes
    swapped = records.astype(records.dtype.newbyteorder(">"))
    assert scorer.compiled._plan(swapped.dtype) is None
    np.testing.assert_allclose(scorer.score(swapped), base, rtol=0, atol=0)


def test_bad_records_raise_the_torch_paths_errors(scorers: dict) -> None:
    records = make_records(5, np.random.default_rng(1))
    records["delay"][2] = np.nan
    for name in ("fusion", "numeric_only"):
        with pytest.raises((ScorerInputError, CaptionError)) as fast:
            scorers[name].score(records)
        with pytest.raises((ScorerInputError, CaptionError)) as ref:
            scorers[name].score(records, backend="torch")
        assert type(fast.value) is type(ref.value) and str(fast.value) == str(ref.value)
    # numeric_only reads only its fields: a NaN elsewhere is fine, and so is a record without
    # the caption-only fields
    ok = make_records(5, np.random.default_rng(1))
    ok["elapsed"] = np.nan
    np.testing.assert_allclose(
        scorers["numeric_only"].score(ok),
        scorers["numeric_only"].score(ok, backend="torch"),
        rtol=RTOL,
        atol=ATOL,
    )
    fields = list(scorers["numeric_only"].numeric.fields)
    slim = np.zeros(5, dtype=[(f, ok.dtype[f]) for f in fields])
    for f in fields:
        slim[f] = ok[f]
    assert np.allclose(scorers["numeric_only"].score(slim), scorers["numeric_only"].score(ok))
    assert scorers["fusion"].score(records[:0]).shape == (0,)


def test_unsupported_scorers_use_the_torch_path(data: Pairs) -> None:
    quick = {"epochs": 1, "patience": 1}
    attention = data.fit(variant="fusion", n_layers=1, **quick).scorer
    assert attention.compiled is None
    assert "n_layers" in unsupported_reason(attention.config)
    records = data.records[:10]
    assert np.array_equal(attention.score(records), attention.score(records, backend="torch"))
    with pytest.raises(ScorerConfigError, match="no compiled path"):
        attention.score(records, backend="compiled")
    shuffled = _fit_with_captions(
        data, render_captions(data.records, "shuffled_no_units"), "shuffled_no_units", quick
    )
    assert shuffled.compiled is None and "shuffled_no_units" in unsupported_reason(shuffled.config)
    assert math.isfinite(float(shuffled.score(records).sum()))
    with pytest.raises(ScorerConfigError, match="backend"):
        attention.score(records, backend="fast")


# ------------------------------------------------------------------------------ layering
def _imported_modules(path) -> set[str]:
    """Every module a file imports, anywhere in it (functions and TYPE_CHECKING blocks too)."""
    import ast

    tree = ast.parse(path.read_text(encoding="utf-8"))
    out: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out |= {alias.name for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module:
            out.add(node.module)
            out |= {f"{node.module}.{alias.name}" for alias in node.names}
    return out


def test_fastscore_does_not_import_the_scorer() -> None:
    from pathlib import Path

    import c2t_reward

    package = Path(c2t_reward.__file__).parent / "distil"
    fast = _imported_modules(package / "fastscore.py")
    assert not any(
        m == "c2t_reward.distil.scorer" or m.startswith("c2t_reward.distil.scorer.") for m in fast
    )
    assert "c2t_reward.distil.fastscore" in _imported_modules(package / "scorer.py")


def test_export_reads_the_named_layers(scorers: dict) -> None:
    from c2t_reward.distil.fastscore import FrozenNet

    fusion = scorers["fusion"]
    net = fusion.net
    frozen = net.export()
    assert isinstance(frozen, FrozenNet)
    for name, value in frozen._asdict().items():
        if isinstance(value, np.ndarray):
            assert value.dtype == np.float32 and value.flags.c_contiguous, name
    assert frozen.uses_captions and frozen.uses_numerics
    assert frozen.window == fusion.config.conv_kernel
    assert frozen.vocab_size == len(fusion.tokenizer)
    assert np.array_equal(frozen.context, net.context.weight.numpy())
    assert np.array_equal(frozen.numeric_w, net.numeric_proj.weight.numpy())
    assert np.array_equal(frozen.head_hidden_w, net.head_hidden.weight.numpy())
    assert np.array_equal(frozen.head_out_b, net.head_out.bias.numpy())
    assert frozen.norm_eps == net.norm.eps
    # a copy: exporting does not share memory with the frozen parameters
    assert not np.shares_memory(frozen.head_out_b, net.head_out.bias.numpy())
    # the parts a variant lacks are empty
    numeric = scorers["numeric_only"].net.export()
    assert not numeric.uses_captions and numeric.context.shape[0] == 0 and numeric.window == 0
    caption = scorers["caption_only"].net.export()
    assert not caption.uses_numerics and caption.numeric_w.shape[1] == 0


def test_the_compiled_path_reads_the_exported_weights(data: Pairs) -> None:
    """A knob that moves the net moves the compiled scores: shifting the output bias shifts
    every score by that much on both paths."""
    from c2t_reward.distil.scorer import Scorer

    scorer = data.fit(variant="fusion", epochs=1, patience=1).scorer
    records = make_records(50, np.random.default_rng(2))
    before = scorer.score(records)
    scorer.net.head_out.bias += 0.5
    moved = Scorer(scorer.net, scorer.config, scorer.tokenizer, scorer.numeric)
    assert moved.compiled is not None
    np.testing.assert_allclose(moved.score(records), before + 0.5, rtol=0, atol=1e-5)
    np.testing.assert_allclose(
        moved.score(records), moved.score(records, backend="torch"), rtol=RTOL, atol=ATOL
    )


_SCORE_BITS = """
import hashlib, sys
import numpy as np
from c2t_reward.distil.scorer import Scorer
records = np.load(sys.argv[1])
for path in sys.argv[2:]:
    scores = np.concatenate(
        [Scorer.load(path).score(records[i : i + 12]) for i in range(0, len(records), 12)]
    )
    print(hashlib.sha256(scores.tobytes()).hexdigest())
"""


def _cpus_to_compile_for() -> list[str]:
    """numba target CPUs whose code this machine runs: the host, plain x86-64, and the Intel
    AVX2 and AVX-512 ones where this CPU has their instructions (on which the kernel's bits
    once differed from an AMD machine's)."""
    import llvmlite.binding as llvm

    features = llvm.get_host_cpu_features()
    cpus = ["host", "generic"]
    if features.get("avx2") and features.get("fma"):
        cpus.append("haswell")
    if all(features.get(f) for f in ("avx512f", "avx512bw", "avx512dq", "avx512vl", "avx512cd")):
        cpus.append("skylake-avx512")
    return cpus


def test_scores_are_the_same_bits_for_whatever_cpu_numba_compiles_for(
    scorers: dict, tmp_path
) -> None:
    """r_phi's bits may not depend on the CPU: one C2T training follows them, and a kernel whose
    sums LLVM reordered per CPU made every C2T training on an Intel AVX-512 machine differ from
    an AMD one's (the ext trainings, which read no r_phi, agreed). Each CPU compiles the kernel
    afresh (its own numba cache) in a process of its own."""
    import os
    import subprocess
    import sys

    records = np.concatenate([make_records(200, np.random.default_rng(4)), edge_records(100, 5)])
    np.save(tmp_path / "records.npy", records)
    paths = []
    for name in ("fusion", "numeric_only", "two_heads"):
        paths.append(str(scorers[name].save(tmp_path / f"{name}.pt")))
    (tmp_path / "bits.py").write_text(_SCORE_BITS)
    found = {}
    for cpu in _cpus_to_compile_for():
        env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path / f"numba-{cpu}")}
        env.pop("NUMBA_CPU_NAME", None)
        if cpu != "host":
            env["NUMBA_CPU_NAME"] = cpu
        run = subprocess.run(
            [sys.executable, str(tmp_path / "bits.py"), str(tmp_path / "records.npy"), *paths],
            capture_output=True,
            text=True,
            env=env,
            timeout=600,
        )
        assert run.returncode == 0, run.stderr[-2000:]
        found[cpu] = run.stdout.split()
        assert len(found[cpu]) == len(paths)
    assert len(found) >= 2
    assert all(bits == found["host"] for bits in found.values()), found


def test_the_kernel_uses_no_estimate_instructions(scorers: dict) -> None:
    """No ``rsqrt``/``rcp`` in the compiled kernel: those instructions' bits are the CPU
    maker's (Intel's and AMD's differ), so r_phi would still differ between machines that the
    per-target test above, on one machine, cannot tell apart. ``arcp`` made LLVM turn the
    LayerNorm's ``1 / sqrt`` into ``rsqrtss`` and a Newton step."""
    import re

    import numba

    from c2t_reward.distil import fastscore

    scorers["fusion"].score(make_records(20, np.random.default_rng(1)))  # its signature known
    kernel = fastscore._score_kernel
    # compiled afresh with the kernel's own options: numba lists no assembly for code it took
    # from its cache
    options = {k: v for k, v in kernel.targetoptions.items() if k not in ("cache", "nopython")}
    fresh = numba.njit(**options)(kernel.py_func)
    for signature in kernel.signatures:
        fresh.compile(signature)
    listings = fresh.inspect_asm()
    assert listings and options["fastmath"] == fastscore._FAST
    for listing in listings.values():
        found = sorted(set(re.findall(r"\b(v?(?:rsqrt|rcp)\w*)\b", listing)))
        assert not found, found
        assert re.search(r"\bv?sqrtss\b", listing)  # the LayerNorm's exact square root
