"""Per-signal geometry derived once from a network: approaches and movements.

An *approach* is a road that ends at a signal; approaches are put in four slots by the side the
traffic comes from, in the order ``N, E, S, W`` (a fifth road on a taken side goes to the nearest
free slot; more than four are ignored by per-approach statistics). A *movement* is a road link.

Movement pressure follows Advanced-MaxPressure's efficient pressure, per lane: the mean number of
vehicles on the movement's incoming lanes minus the mean number on its outgoing lanes (over the
distinct lanes of its lane links). A phase's pressure is the sum over its movements.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from c2t_env.scenarios.network import Network

#: Approach slot names, in slot order.
APPROACH_SIDES = ("N", "E", "S", "W")
N_APPROACHES = len(APPROACH_SIDES)


def _travel_direction(network: Network, road: int) -> tuple[float, float]:
    pts = network.road_points[
        network.road_point_offsets[road] : network.road_point_offsets[road + 1]
    ]
    dx, dy = pts[-1] - pts[-2]
    norm = float(np.hypot(dx, dy)) or 1.0
    return float(dx) / norm, float(dy) / norm


def _side_slot(dx: float, dy: float) -> np.ndarray:
    """Slots ordered by how well a road travelling ``(dx, dy)`` fits each side it comes from."""
    # coming from N means travelling south, from E travelling west, and so on
    fit = np.array([-dy, -dx, dy, dx])
    return np.argsort(-fit, kind="stable")


@dataclass(frozen=True, eq=False)
class SignalLayout:
    """Approaches and movements of every signal of an engine.

    Attributes:
        approach_road: Road in each approach slot, or -1, ``int32[n_signals, 4]``.
        approach_lane_offsets: CSR over ``n_signals * 4`` slots: the lanes of each approach.
        approach_lanes: ``int32[...]``.
        roadlink_in_offsets: CSR over road links: distinct start lanes.
        roadlink_in_lanes: ``int32[...]``.
        roadlink_out_offsets: CSR over road links: distinct end lanes.
        roadlink_out_lanes: ``int32[...]``.
        roadlink_approach: Approach slot of each road link's start road at its signal, or -1.
        incoming_lanes: Lanes of roads that end at a signal, ``int32[...]``.
        outgoing_lanes: Lanes of roads that start at a signal, ``int32[...]``.
        incoming_signal: Signal of each lane in ``incoming_lanes``.
        outgoing_signal: Signal of each lane in ``outgoing_lanes``.
        signal_lanes: The approach lanes of each signal, padded with 0, ``int64[n_signals, m]``.
        signal_lanes_mask: Which entries of ``signal_lanes`` are real lanes.
    """

    approach_road: np.ndarray
    approach_lane_offsets: np.ndarray
    approach_lanes: np.ndarray
    roadlink_in_offsets: np.ndarray
    roadlink_in_lanes: np.ndarray
    roadlink_out_offsets: np.ndarray
    roadlink_out_lanes: np.ndarray
    roadlink_approach: np.ndarray
    incoming_lanes: np.ndarray
    outgoing_lanes: np.ndarray
    incoming_signal: np.ndarray
    outgoing_signal: np.ndarray
    signal_lanes: np.ndarray
    signal_lanes_mask: np.ndarray

    @classmethod
    def build(cls, network: Network, signal_intersections: np.ndarray) -> SignalLayout:
        """Derive the layout of the given signals (intersection indices) of ``network``."""
        n_sig = len(signal_intersections)
        inter_signal = np.full(network.n_intersections, -1, dtype=np.int64)
        inter_signal[signal_intersections] = np.arange(n_sig)
        approach_road = np.full((n_sig, N_APPROACHES), -1, dtype=np.int32)
        for r in range(network.n_roads):
            s = inter_signal[network.road_end[r]]
            if s < 0:
                continue
            for slot in _side_slot(*_travel_direction(network, r)):
                if approach_road[s, slot] < 0:
                    approach_road[s, slot] = r
                    break
        lanes: list[int] = []
        offsets = [0]
        for s in range(n_sig):
            for slot in range(N_APPROACHES):
                r = approach_road[s, slot]
                if r >= 0:
                    lanes.extend(
                        range(network.road_lane_offsets[r], network.road_lane_offsets[r + 1])
                    )
                offsets.append(len(lanes))
        in_lanes: list[int] = []
        out_lanes: list[int] = []
        in_off = [0]
        out_off = [0]
        rl_links = [[] for _ in range(network.n_roadlinks)]
        for link, rl in enumerate(network.lanelink_roadlink.tolist()):
            rl_links[rl].append(link)
        roadlink_approach = np.full(network.n_roadlinks, -1, dtype=np.int32)
        for rl in range(network.n_roadlinks):
            links = rl_links[rl]
            in_lanes.extend(sorted({int(network.lanelink_start_lane[k]) for k in links}))
            out_lanes.extend(sorted({int(network.lanelink_end_lane[k]) for k in links}))
            in_off.append(len(in_lanes))
            out_off.append(len(out_lanes))
            s = inter_signal[network.roadlink_intersection[rl]]
            if s >= 0:
                hit = np.flatnonzero(approach_road[s] == network.roadlink_start_road[rl])
                roadlink_approach[rl] = hit[0] if len(hit) else -1
        lane_end_signal = inter_signal[network.road_end[network.lane_road]]
        lane_start_signal = inter_signal[network.road_start[network.lane_road]]
        incoming = np.flatnonzero(lane_end_signal >= 0).astype(np.int32)
        outgoing = np.flatnonzero(lane_start_signal >= 0).astype(np.int32)
        per_signal = [
            lanes[offsets[s * N_APPROACHES] : offsets[(s + 1) * N_APPROACHES]] for s in range(n_sig)
        ]
        width = max((len(g) for g in per_signal), default=1) or 1
        signal_lanes = np.zeros((n_sig, width), dtype=np.int64)
        signal_lanes_mask = np.zeros((n_sig, width), dtype=bool)
        for s, g in enumerate(per_signal):
            signal_lanes[s, : len(g)] = g
            signal_lanes_mask[s, : len(g)] = True
        return cls(
            approach_road=approach_road,
            approach_lane_offsets=np.asarray(offsets, dtype=np.int32),
            approach_lanes=np.asarray(lanes, dtype=np.int32),
            roadlink_in_offsets=np.asarray(in_off, dtype=np.int32),
            roadlink_in_lanes=np.asarray(in_lanes, dtype=np.int32),
            roadlink_out_offsets=np.asarray(out_off, dtype=np.int32),
            roadlink_out_lanes=np.asarray(out_lanes, dtype=np.int32),
            roadlink_approach=roadlink_approach,
            incoming_lanes=incoming,
            outgoing_lanes=outgoing,
            incoming_signal=lane_end_signal[incoming].astype(np.int64),
            outgoing_signal=lane_start_signal[outgoing].astype(np.int64),
            signal_lanes=signal_lanes,
            signal_lanes_mask=signal_lanes_mask,
        )

    def approach_sums(self, lane_values: np.ndarray) -> np.ndarray:
        """Sum of a per-lane quantity over each approach, ``float64[..., n_signals, 4]`` for
        ``lane_values[..., n_lanes]`` (any leading batch dimensions)."""
        sums = segment_sums(lane_values[..., self.approach_lanes], self.approach_lane_offsets)
        return sums.reshape(*sums.shape[:-1], -1, N_APPROACHES)

    def movement_pressure(self, lane_counts: np.ndarray) -> np.ndarray:
        """Per-lane pressure of every road link, ``float64[..., n_roadlinks]`` (see module doc)."""
        counts = lane_counts.astype(np.float64)
        n_in = np.diff(self.roadlink_in_offsets)
        n_out = np.diff(self.roadlink_out_offsets)
        mean_in = segment_sums(
            counts[..., self.roadlink_in_lanes], self.roadlink_in_offsets
        ) / np.maximum(n_in, 1)
        mean_out = segment_sums(
            counts[..., self.roadlink_out_lanes], self.roadlink_out_offsets
        ) / np.maximum(n_out, 1)
        return mean_in - mean_out

    def movement_pressure_sum(self, lane_counts: np.ndarray) -> np.ndarray:
        """LLMLight's pressure of every road link, ``float64[..., n_roadlinks]``: summed over its
        incoming lanes, each lane's count minus the sum over its outgoing lanes (the exit road's
        lanes in the datasets)."""
        counts = lane_counts.astype(np.float64)
        n_in = np.diff(self.roadlink_in_offsets)
        total_in = segment_sums(counts[..., self.roadlink_in_lanes], self.roadlink_in_offsets)
        total_out = segment_sums(counts[..., self.roadlink_out_lanes], self.roadlink_out_offsets)
        return total_in - n_in * total_out


def segment_sums(values: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """Sums of ``values[..., offsets[k]:offsets[k+1]]`` for every k along the last axis (empty
    segments give 0), ``float64[..., len(offsets) - 1]``."""
    values = np.asarray(values)
    csum = np.zeros((*values.shape[:-1], values.shape[-1] + 1))
    np.cumsum(values, axis=-1, dtype=np.float64, out=csum[..., 1:])
    return csum[..., offsets[1:]] - csum[..., offsets[:-1]]
