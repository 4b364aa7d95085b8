"""City transfer in the reward layer: fine-tuning a scorer on a fraction of target labels, and
fusing source and target scorers (paper section sec:gen, table tab:transfer).

Source and target differ in what the judge wants: the rubric judge under the ``efficiency``
prompt labels the source observations, under the ``safety`` prompt the target ones (other
random observations), so a source scorer ranks target pairs about as well as a coin.
"""

from __future__ import annotations

import numpy as np
import pytest

from c2t_reward.cli.scorer import main as scorer_main
from c2t_reward.distil.preferences import eval_labels, fit_labels, fraction_rows
from c2t_reward.distil.scorer import Scorer, ScorerConfig, ScorerConfigError, finetune_config
from c2t_reward.distil.tokenizer import UNK
from c2t_reward.observe.buffer import ObservationBuffer
from c2t_reward.prefer.judges import make_judge
from c2t_reward.prefer.labels import LabelStore, label_pairs
from c2t_reward.prefer.pairs import sample_pairs
from c2t_reward.prefer.prompts import load_prompt
from c2t_reward.records import random_records
from c2t_reward.shape.fusion import FusedScorer, FusionError, load_fused_scorer
from c2t_reward.shape.wrapper import RewardMix

QUICK = {"epochs": 15, "patience": 4, "batch_size": 64, "lr": 1e-2, "variant": "numeric_only"}


def _labelled(folder, seed: int, prompt: str, n_obs: int = 200, n_pairs: int = 400):
    buffer = ObservationBuffer.from_records(random_records(n_obs, seed=seed))
    labels = label_pairs(
        buffer,
        sample_pairs(buffer, n_pairs, seed=seed),
        make_judge("rubric"),
        load_prompt(prompt),
        LabelStore(folder / f"labels_{seed}.sqlite"),
        progress=False,
    )
    return buffer, labels


@pytest.fixture(scope="module")
def cities(tmp_path_factory):
    folder = tmp_path_factory.mktemp("transfer")
    source = _labelled(folder, 3, "efficiency")
    target = _labelled(folder, 11, "safety")
    scorer = fit_labels(*source, ScorerConfig(**QUICK)).scorer
    return {"source": source, "target": target, "scorer": scorer, "folder": folder}


# ------------------------------------------------------------------------------ fraction
def test_fraction_rows_are_seeded_nested_and_checked() -> None:
    a = fraction_rows(400, 0.01, seed=7)
    assert len(a) == 4 and np.array_equal(a, fraction_rows(400, 0.01, seed=7))
    assert np.all(np.diff(a) > 0) and a.min() >= 0 and a.max() < 400
    assert not np.array_equal(a, fraction_rows(400, 0.01, seed=8))
    # a larger fraction of the same seed holds the smaller one; 1 keeps everything
    assert set(a) <= set(fraction_rows(400, 0.05, seed=7))
    assert np.array_equal(fraction_rows(400, 1.0, seed=7), np.arange(400))
    assert len(fraction_rows(10, 0.001, seed=0)) == 1  # never empty
    for bad in (0.0, -0.1, 1.5, float("nan")):
        with pytest.raises(ScorerConfigError, match="fraction"):
            fraction_rows(400, bad)


def test_fit_labels_uses_that_fraction(cities) -> None:
    buffer, labels = cities["target"]
    result = fit_labels(
        buffer, labels, ScorerConfig(**{**QUICK, "epochs": 1}), fraction=0.25, fraction_seed=3
    )
    m = result.metrics
    assert m["n_train"] + m["n_val"] == round(0.25 * len(labels))
    again = fit_labels(
        buffer, labels, ScorerConfig(**{**QUICK, "epochs": 1}), fraction=0.25, fraction_seed=3
    )
    assert np.array_equal(result.scorer.score(buffer.records), again.scorer.score(buffer.records))


# ---------------------------------------------------------------------------- fine-tuning
def test_init_with_zero_epochs_reproduces_the_source_scorer(cities) -> None:
    src = cities["scorer"]
    buffer, labels = cities["target"]
    copy = fit_labels(buffer, labels, ScorerConfig(**{**QUICK, "epochs": 0}), init=src).scorer
    assert copy.net is not src.net
    assert np.array_equal(copy.score(buffer.records), src.score(buffer.records))
    # the source itself is untouched by a real fine-tuning
    before = src.score(buffer.records)
    fit_labels(buffer, labels, ScorerConfig(**QUICK), init=src, fraction=0.5)
    assert np.array_equal(src.score(buffer.records), before)


def test_init_keeps_a_caption_scorers_vocabulary(cities) -> None:
    """A caption-reading scorer: 0 epochs reproduce it on both paths; its vocabulary stays,
    so a word of the target captions it never saw reads as <unk>."""
    src_buffer, src_labels = cities["source"]
    fast = {"epochs": 2, "patience": 2, "batch_size": 128}
    src = fit_labels(src_buffer, src_labels, ScorerConfig(**fast), fraction=0.3).scorer
    buffer, labels = cities["target"]
    tuned = fit_labels(buffer, labels, ScorerConfig(**fast), init=src, fraction=0.3).scorer
    assert tuned.tokenizer.tokens == src.tokenizer.tokens
    assert tuned.tokenizer is not src.tokenizer
    unseen = "zebra-crossing"
    assert unseen not in src.tokenizer.index
    ids = tuned.tokenizer.encode([f"queue N {unseen} ; delay 3 s"]).ids
    assert ids[0, 2] == tuned.tokenizer.index[UNK]
    copy = fit_labels(
        buffer, labels, ScorerConfig(**{**fast, "epochs": 0}), init=src, fraction=0.3
    ).scorer
    for backend in ("torch", "compiled"):
        assert np.array_equal(
            copy.score(buffer.records[:50], backend=backend),
            src.score(buffer.records[:50], backend=backend),
        )


def test_fine_tuning_on_target_labels_beats_zero_shot(cities) -> None:
    src = cities["scorer"]
    buffer, labels = cities["target"]
    rows = fraction_rows(len(labels), 0.5, seed=0)
    held_out = np.setdiff1d(np.arange(len(labels)), rows)
    zero_shot = eval_labels(src, buffer, labels, held_out)
    result = fit_labels(
        buffer, labels, ScorerConfig(**QUICK), init=src, fraction=0.5, fraction_seed=0
    )
    tuned = eval_labels(result.scorer, buffer, labels, held_out)
    assert zero_shot["auc"] < 0.6  # the judges disagree: the source scorer does not transfer
    assert tuned["auc"] > zero_shot["auc"] + 0.2
    assert tuned["accuracy"] > zero_shot["accuracy"] + 0.15
    # the initial scorer is early stopping's epoch 0: never worse on the validation pairs
    assert result.metrics["best_val_loss"] <= result.metrics["init_val_loss"]


def test_fine_tuning_refuses_another_architecture_and_needs_epochs(cities) -> None:
    src = cities["scorer"]
    buffer, labels = cities["target"]
    with pytest.raises(ScorerConfigError, match="'d_model'"):
        fit_labels(buffer, labels, ScorerConfig(**{**QUICK, "d_model": 16}), init=src)
    with pytest.raises(ScorerConfigError, match="'variant'"):
        finetune_config(src, ScorerConfig())
    assert finetune_config(src) == src.config
    with pytest.raises(ScorerConfigError, match="epochs"):
        fit_labels(buffer, labels, ScorerConfig(**{**QUICK, "epochs": 0}))


def test_cli_fine_tunes_on_a_fraction(cities, tmp_path, capsys) -> None:
    src = cities["scorer"]
    buffer, labels = cities["target"]
    src_path = src.save(tmp_path / "source.pt")
    buf_path, lab_path = buffer.save(tmp_path / "b.npz"), labels.save(tmp_path / "l.npz")
    common = ["--buffer", str(buf_path), "--labels", str(lab_path), "--quiet"]
    out0 = tmp_path / "copy.pt"
    code = scorer_main(
        ["fit-scorer", *common, "--init", str(src_path), "--epochs", "0", "--out", str(out0)]
    )
    assert code == 0
    assert np.array_equal(Scorer.load(out0).score(buffer.records), src.score(buffer.records))
    out = tmp_path / "tuned.pt"
    args = ["--init", str(src_path), "--fraction", "0.1", "--fraction-seed", "2"]
    assert scorer_main(["fit-scorer", *common, *args, "--out", str(out)]) == 0
    m = Scorer.load(out).metrics
    assert m["n_train"] + m["n_val"] == round(0.1 * len(labels))
    assert "label fraction" in capsys.readouterr().out
    # an architecture option that differs from the initial scorer's: a clear error, exit 2
    bad = ["--init", str(src_path), "--d-model", "8", "--out", str(tmp_path / "x.pt")]
    assert scorer_main(["fit-scorer", *common, *bad]) == 2
    assert "d_model" in capsys.readouterr().err
    assert scorer_main(["fit-scorer", *common, "--fraction", "2", "--out", str(out)]) == 2


# -------------------------------------------------------------------------------- fusion
class _Linear:
    """A fixed linear scorer of the delay (a second, different scorer)."""

    def score(self, records: np.ndarray) -> np.ndarray:
        return -0.1 * records["delay"]


def _mix_rewards(scorer, records: np.ndarray, r_ext: np.ndarray) -> np.ndarray:
    mix = RewardMix(scorer, [f"tls_{k}" for k in range(len(records))])
    return mix.mix(r_ext, records, np.arange(len(records)), lam=1.0)


def test_fusion_of_a_scorer_with_itself_is_that_scorer(cities) -> None:
    src = cities["scorer"]
    records = random_records(12, seed=5)
    r_ext = np.random.default_rng(0).normal(size=12)
    fused = FusedScorer([src, src], [0.5, 0.5])
    np.testing.assert_allclose(fused.score(records), src.score(records), rtol=0, atol=1e-12)
    np.testing.assert_allclose(
        _mix_rewards(fused, records, r_ext), _mix_rewards(src, records, r_ext), atol=1e-12
    )


def test_fusion_weights_pick_and_move_the_scores(cities) -> None:
    src, other = cities["scorer"], _Linear()
    records = random_records(40, seed=6)
    assert np.array_equal(FusedScorer([src, other], [1, 0]).score(records), src.score(records))
    assert np.array_equal(FusedScorer([src, other], [0, 1]).score(records), other.score(records))
    half = FusedScorer([src, other], [0.5, 0.5]).score(records)
    np.testing.assert_allclose(half, 0.5 * src.score(records) + 0.5 * other.score(records))
    r_ext = np.zeros(40)
    # fused before the z-score: the weight changes the normalised intrinsic stream
    a = _mix_rewards(FusedScorer([src, other], [0.9, 0.1]), records, r_ext)
    b = _mix_rewards(FusedScorer([src, other], [0.1, 0.9]), records, r_ext)
    assert not np.allclose(a[:, -1], b[:, -1])


def test_fusion_checks_its_arguments(cities, tmp_path) -> None:
    src = cities["scorer"]
    with pytest.raises(FusionError, match="at least one"):
        FusedScorer([], [])
    with pytest.raises(FusionError, match="as many weights"):
        FusedScorer([src, src], [1.0])
    with pytest.raises(FusionError, match="finite"):
        FusedScorer([src], [float("inf")])
    with pytest.raises(FusionError, match="score"):
        FusedScorer([object()], [1.0])
    path = src.save(tmp_path / "s.pt")
    loaded = load_fused_scorer([path, path])
    assert loaded.weights == (0.5, 0.5)
    records = random_records(8, seed=1)
    np.testing.assert_allclose(loaded.score(records), src.score(records), atol=1e-12)
