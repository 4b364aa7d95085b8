"""The safety mask's activation rate over an episode, in time bins (the paper's stress tests).

Section ``sec:stress`` tracks "stability and frequency of risk-mask activation" over a 24-hour
cycle. The mask is active on an (intersection, decision) pair when :class:`SafetyMask` finds
the pair's record of o' unsafe (m = 0: TTC P10 < ``ttc_min``, |a_near| > ``a_max``, a red-light
risk, or, when set, too many harsh brakes); the rate of a time bin is the fraction of the
pairs decided in that bin with an active mask. It is what the wrapper's ``c2t/safe`` info
says, computed from the records alone, so a controller or a policy trained without the C2T
reward can be measured the same way.

Bins: a record's ``time`` is the end of its decision interval; bin ``k`` (``k = 1, 2, ...``)
holds the records with ``(k - 1) * bin_s < time <= k * bin_s`` and is labelled by its end
``k * bin_s`` (a record at time 0, before any decision, falls into the first bin). With
``bin_s=None`` each distinct decision time is a bin of its own. Bins without a decision are
kept (rate NaN, count 0), so that the series of two runs line up.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np

from c2t_reward.records import RewardError
from c2t_reward.shape.wrapper import SafetyMask


def mask_active(records: np.ndarray, mask: SafetyMask | None = None) -> np.ndarray:
    """``bool[m]``: True where the mask is active (m = 0, the record is unsafe).

    Args:
        records: ``structured[m]`` records (the record protocol, or at least the mask's
            :attr:`SafetyMask.fields`).
        mask: The mask (default ``SafetyMask()``: TTC P10 1.5 s, |a_near| 3 m/s^2, red light).
    """
    mask = SafetyMask() if mask is None else mask
    names = records.dtype.names or ()
    missing = [f for f in mask.fields if f not in names]
    if missing:
        raise RewardError(f"records lack the safety mask's field(s) {', '.join(missing)}")
    return ~np.asarray(mask(records), dtype=bool)


def time_bins(
    times: np.ndarray, bin_s: float | None, horizon: float | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Bin labels and each time's bin (see the module doc).

    Args:
        times: ``float[m]`` times (s).
        bin_s: Bin width (s, > 0), or ``None`` for one bin per distinct time.
        horizon: With ``bin_s``: bins up to this time at least (an episode's length), so that
            trailing bins without a decision are present too.

    Returns:
        ``(labels, index)``: ``float64[k]`` bin end times and ``int64[m]`` bin of each time.
    """
    times = np.asarray(times, dtype=np.float64)
    if not np.all(np.isfinite(times)):
        raise RewardError("record times must be finite")
    if bin_s is None:
        labels, index = np.unique(times, return_inverse=True)
        return labels, index.reshape(-1).astype(np.int64)
    if not (isinstance(bin_s, int | float) and math.isfinite(bin_s) and bin_s > 0):
        raise RewardError(f"bin_s must be a number > 0 or None, got {bin_s!r}")
    index = np.maximum(np.ceil(times / bin_s).astype(np.int64) - 1, 0)
    end = float(times.max(initial=0.0))
    if horizon is not None:
        end = max(end, float(horizon))
    n_bins = max(math.ceil(end / bin_s), 1)
    return np.arange(1, n_bins + 1, dtype=np.float64) * bin_s, index


def binned_mean(index: np.ndarray, values: np.ndarray, n_bins: int) -> np.ndarray:
    """``float64[n_bins]``: the mean of ``values`` in each bin (NaN where a bin is empty)."""
    values = np.asarray(values, dtype=np.float64)
    count = np.bincount(index, minlength=n_bins)[:n_bins]
    total = np.bincount(index, weights=values, minlength=n_bins)[:n_bins]
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(count > 0, total / np.maximum(count, 1), math.nan)


def mask_activation_series(
    records: np.ndarray,
    *,
    mask: SafetyMask | None = None,
    bin_s: float | None = 60.0,
    times: np.ndarray | None = None,
    horizon: float | None = None,
    values: Mapping[str, np.ndarray] | None = None,
) -> dict[str, np.ndarray]:
    """The mask's activation rate per time bin over an episode's (intersection, decision) pairs.

    Args:
        records: ``structured[m]`` one record per (intersection, decision) pair, e.g. every
            acting agent's record after each step of an episode (``c2t_env`` gives them:
            ``VectorTrafficEnv.records()[acting]``, ``intersection_records``).
        mask: The safety mask (default ``SafetyMask()``, ttc_min 1.5 s).
        bin_s: Bin width (s; default 60), or ``None``: one bin per decision time.
        times: ``float[m]`` the pairs' times (default: the records' ``time`` field).
        horizon: The episode's length (s), to keep trailing empty bins.
        values: Other per-pair quantities (``float[m]`` each, e.g. the intersection's queue)
            to average per bin under the same names.

    Returns:
        ``time`` (``float64[k]`` bin ends, s), ``mask_rate`` (``float64[k]`` fraction of the
        bin's pairs with an active mask; NaN for an empty bin), ``decisions`` (``int64[k]``
        pairs per bin), and each of ``values`` as ``float64[k]`` bin means.

    Raises:
        RewardError: Missing fields, times that are not finite or not one per record, a bad
            ``bin_s``, or a value array of another length.
    """
    records = np.asarray(records)
    if records.dtype.names is None or records.ndim != 1:
        raise RewardError("records must be a 1-D structured array (one row per decision)")
    if times is None:
        if "time" not in records.dtype.names:
            raise RewardError("records lack the 'time' field: pass times=")
        times = records["time"]
    times = np.asarray(times, dtype=np.float64)
    if times.shape != records.shape:
        raise RewardError(f"got {len(times)} times for {len(records)} records")
    active = mask_active(records, mask)
    labels, index = time_bins(times, bin_s, horizon)
    k = len(labels)
    out = {
        "time": labels,
        "mask_rate": binned_mean(index, active, k),
        "decisions": np.bincount(index, minlength=k)[:k].astype(np.int64),
    }
    for name, column in (values or {}).items():
        column = np.asarray(column, dtype=np.float64)
        if column.shape != records.shape:
            raise RewardError(f"values[{name!r}] has {len(column)} rows for {len(records)} records")
        out[name] = binned_mean(index, column, k)
    return out


__all__ = ["binned_mean", "mask_activation_series", "mask_active", "time_bins"]
