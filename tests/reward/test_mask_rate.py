"""The safety mask's activation rate per time bin (c2t_reward.shape.mask_rate)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from c2t_reward.records import RewardError, empty_records, random_records
from c2t_reward.shape.mask_rate import mask_activation_series, time_bins
from c2t_reward.shape.wrapper import SafetyMask


def _brute_force(records: np.ndarray, mask: SafetyMask, bin_s: float, n_bins: int):
    """One record at a time, with the mask's definition written out."""
    active = [[] for _ in range(n_bins)]
    for r in records:
        unsafe = (
            (not math.isnan(r["ttc_p10"]) and r["ttc_p10"] < mask.ttc_min)
            or (not math.isnan(r["near_acc"]) and abs(r["near_acc"]) > mask.a_max)
            or (mask.red_light and bool(r["red_light_risk"]))
        )
        k = max(math.ceil(r["time"] / bin_s) - 1, 0)
        active[k].append(unsafe)
    return [np.mean(a) if a else math.nan for a in active], [len(a) for a in active]


@pytest.mark.parametrize("bin_s", [30.0, 60.0, 45.0])
def test_rate_per_bin_matches_a_record_by_record_count(bin_s: float) -> None:
    records = random_records(400, n_junctions=4, interval=15.0, seed=2)  # times 15 .. 1500 s
    mask = SafetyMask()
    out = mask_activation_series(records, mask=mask, bin_s=bin_s)
    n_bins = math.ceil(records["time"].max() / bin_s)
    rate, count = _brute_force(records, mask, bin_s, n_bins)
    np.testing.assert_allclose(out["mask_rate"], rate, equal_nan=True)
    assert out["decisions"].tolist() == count and out["decisions"].sum() == len(records)
    np.testing.assert_allclose(out["time"], bin_s * np.arange(1, n_bins + 1))
    assert 0 < np.nanmean(out["mask_rate"]) < 1  # the data have both safe and unsafe records


def test_mask_thresholds_move_the_rate() -> None:
    records = random_records(300, seed=4)
    strict = mask_activation_series(records, mask=SafetyMask(ttc_min=5.0))["mask_rate"]
    default = mask_activation_series(records)["mask_rate"]
    off = SafetyMask(ttc_min=0.0, a_max=1e9, red_light=False)
    assert np.all(mask_activation_series(records, mask=off)["mask_rate"] == 0.0)
    assert np.all(strict >= default) and np.any(strict > default)


def test_per_decision_bins_empty_bins_values_and_times() -> None:
    rec = empty_records(5)
    rec["time"] = [0.0, 10.0, 10.0, 130.0, 130.0]
    rec["ttc_p10"] = [np.nan, 1.0, 3.0, 0.5, np.nan]  # NaN: no closing pair, safe
    rec["near_acc"] = np.nan
    rec["red_light_risk"] = False
    queue = np.array([1.0, 2.0, 4.0, 6.0, 8.0])
    per_decision = mask_activation_series(rec, bin_s=None, values={"queue": queue})
    assert per_decision["time"].tolist() == [0.0, 10.0, 130.0]
    assert per_decision["mask_rate"].tolist() == [0.0, 0.5, 0.5]
    assert per_decision["queue"].tolist() == [1.0, 3.0, 7.0]
    binned = mask_activation_series(rec, bin_s=60.0, horizon=300.0)
    assert binned["time"].tolist() == [60.0, 120.0, 180.0, 240.0, 300.0]
    assert binned["decisions"].tolist() == [3, 0, 2, 0, 0]
    assert binned["mask_rate"][0] == pytest.approx(1 / 3) and math.isnan(binned["mask_rate"][1])
    # explicit times replace the records' own
    shifted = mask_activation_series(rec, bin_s=60.0, times=rec["time"] + 100.0)
    assert shifted["decisions"].tolist() == [0, 3, 0, 2]


def test_bad_inputs_fail_clearly() -> None:
    rec = random_records(4)
    with pytest.raises(RewardError, match="bin_s"):
        mask_activation_series(rec, bin_s=0.0)
    with pytest.raises(RewardError, match="times"):
        mask_activation_series(rec, times=np.zeros(3))
    with pytest.raises(RewardError, match="values"):
        mask_activation_series(rec, values={"queue": np.zeros(2)})
    with pytest.raises(RewardError, match="ttc_p10"):
        mask_activation_series(np.zeros(3, dtype=[("time", "f8")]))
    with pytest.raises(RewardError, match="finite"):
        time_bins(np.array([np.nan]), 60.0)
