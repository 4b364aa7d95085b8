"""The .c2treplay container: round trips, cut-off files, foreign files."""

from __future__ import annotations

import numpy as np
import pytest

from c2t_env.replay.format import (
    MAGIC,
    STEP_ARRAYS,
    ReplayError,
    ReplayReader,
    ReplayWriter,
    decode_arrays,
    encode_arrays,
)


def test_arrays_round_trip_with_meta():
    arrays = {
        "a": np.arange(1000, dtype=np.int32) * 7,
        "b": np.linspace(0, 1, 17, dtype=np.float32).reshape(1, 17),
        "c": np.array([-1, 2, -3], dtype=np.int8),
        "empty": np.zeros(0, dtype=np.uint16),
    }
    meta, back = decode_arrays(encode_arrays(arrays, {"records": [{"x": float("nan")}]}))
    assert meta == {"records": [{"x": None}]}
    for name, value in arrays.items():
        assert back[name].dtype == value.dtype and np.array_equal(back[name], value)


def _step(k: int, n_sig: int = 2) -> dict:
    n = k % 3
    cols = {name: np.zeros(0, dtype=dtype) for name, dtype in STEP_ARRAYS.items()}
    cols.update(
        n_vehicles=n,
        vehicle=np.arange(n),
        drivable=np.full(n, k),
        dis_cm=np.full(n, 100 * k),
        speed_cms=np.full(n, 5),
        phase=np.full(n_sig, k % 4),
        mode=np.zeros(n_sig),
        light=np.ones(3),
        stopped=np.zeros(4),
        stats=np.array([k, n, 0, 0, 0.0]),
        harsh_count=1,
        harsh=np.array([k]),
        red_count=0,
        ttc_count=0,
    )
    return cols


def _write(path, steps: int, chunk_steps: int = 4, close: bool = True) -> None:
    w = ReplayWriter(
        path, {"run": {"scenario": "toy"}, "network": {}}, {"flow": np.zeros(3)}, chunk_steps
    )
    for k in range(steps):
        w.add_step(k, _step(k))
        if k == 5:
            w.add_record({"step": k, "signal": 1, "record": {"time": 5.0}})
    if close:
        w.close({"metrics": {"att": 1.5}})
    else:
        w.flush()
        w.abort()


def test_writer_reader_round_trip(tmp_path):
    path = tmp_path / "toy.c2treplay"
    _write(path, 10)
    r = ReplayReader(path)
    assert r.complete and r.summary == {"metrics": {"att": 1.5}}
    assert r.n_steps == 10 and [c[3] for c in r.chunks] == [4, 4, 2]
    assert r.header["run"] == {"scenario": "toy"} and r.header["chunk_steps"] == 4
    for k in range(10):
        i, row = r.locate(k)
        step = r.chunk(i).step(row)
        assert len(step["vehicle"]) == k % 3 and np.all(step["dis_cm"] == 100 * k)
        assert step["phase"].tolist() == [k % 4] * 2 and step["harsh"].tolist() == [k]
    assert r.records() == [{"step": 5, "signal": 1, "record": {"time": 5.0}}]
    with pytest.raises(ReplayError, match="step 10 not recorded"):
        r.locate(10)


def test_a_file_cut_off_mid_chunk_reads_its_whole_chunks(tmp_path):
    path = tmp_path / "cut.c2treplay"
    _write(path, 10, close=False)
    data = path.read_bytes()
    path.write_bytes(data[:-7])  # the last chunk loses its tail, as in a crash mid-write
    r = ReplayReader(path)
    assert not r.complete and r.n_steps == 8


def test_foreign_and_future_files_are_refused(tmp_path):
    other = tmp_path / "x.c2treplay"
    other.write_bytes(b"PK\x03\x04 not ours")
    with pytest.raises(ReplayError, match="not a C2T replay"):
        ReplayReader(other)
    other.write_bytes(MAGIC + bytes([99]))
    with pytest.raises(ReplayError, match="version 99"):
        ReplayReader(other)
    with pytest.raises(ReplayError, match="cannot read replay"):
        ReplayReader(tmp_path / "missing.c2treplay")
