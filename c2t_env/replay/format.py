"""The ``.c2treplay`` file: an episode, step by step, streamed to disk in compressed chunks.

Layout (all integers little-endian)::

    b"C2TREPLAY" version:uint8                      magic, then the format version (1)
    block*                                          until the end of the file

    block  = kind:1 byte  length:uint32  payload[length]
    kind H = header:  zlib(JSON)                     the first block, exactly once
    kind V = vehicles: zlib(arrays)                  once, after the header
    kind C = chunk:   first_step:uint32 n_steps:uint32 zlib(arrays)
    kind E = end:     zlib(JSON)                     the last block of a finished recording

    arrays = meta_length:uint32 meta:JSON bytes*
    meta   = {"arrays": [[name, dtype, shape], ...], ...more keys}   the arrays follow in order,
             each byte-shuffled (all first bytes of its items, then all second bytes, ...: the
             high bytes of small integers become long zero runs that zlib removes)

A chunk holds ``n_steps`` consecutive steps (60 by default). Vehicle columns are concatenated
over the steps, ``n_vehicles[k]`` rows for step ``k``, each step's vehicles in ascending index
(their emission order, ``vehicles`` block row):

* ``n_vehicles int32[K]``; ``vehicle int32[n]``; ``drivable int32[n]`` (lanes then lane links, as
  :mod:`c2t_env.core.state`); ``dis_cm int32[n]`` distance of the front bumper from the
  drivable's start (cm); ``speed_cms uint16[n]`` (cm/s).
* ``phase int8[K, n_signals]``, ``mode int8[K, n_signals]`` (0 green, 1 yellow, 2 all-red),
  ``light int8[K, n_roadlinks]`` (0 red, 1 green, 2 yellow), ``stopped int16[K, n_lanes]``
  (vehicles slower than 0.1 m/s per lane), ``stats float32[K, 5]`` (time s, running, waiting to
  enter, finished, ATT s).
* Events of the step, each a count per step and the concatenated values: ``harsh_count
  int32[K]`` / ``harsh int32[...]`` (onsets of braking harder than the engine's harsh threshold),
  ``red_count`` / ``red`` (vehicles that entered a junction on red), ``ttc_count`` /
  ``ttc_follower``, ``ttc_leader`` (``int32``), ``ttc_ms uint16`` (follower-leader pairs whose
  rear-end time-to-collision is below the header's ``ttc_threshold``, in ms).

A chunk's meta also holds ``records``: the per-intersection records of the decisions taken in its
steps, each ``{"step", "signal", "record": {field: value}}`` (fields of
:data:`c2t_env.metrics.RECORD_DTYPE`, NaN as ``null``), plus ``caption`` (str) and ``streams``
(the C2T reward's ``c2t/*`` values) when the recorder had them.

The header (JSON) holds the run (scenario, controller or policy, seed, dt, timing, seconds) and
the network to draw: drivable polylines (lanes then lane links, metres, CSR), lane roads, road ids
and points, intersections (ids, points, widths, virtual flags, the roads at each), signals, road
links (intersection, start/end roads, lane links) and the green phases of each signal. The
vehicles block holds ``flow int32``, ``index_in_flow int32``, ``length float32``, ``width
float32`` per vehicle (CityFlow's ids are ``flow_<flow>_<index_in_flow>``).

A recording cut short (a crash, Ctrl-C) lacks the end block: :class:`ReplayReader` still reads
every whole chunk and says ``complete=False``. Positions are not stored: the drivable and the
distance along it are smaller and exact, and :class:`~c2t_env.replay.geometry.DrivableGeometry`
turns them into points and headings. Lane-change shadows (:mod:`c2t_env.core.lanechange`) are not
vehicles and are left out; a vehicle changing lanes is drawn on its lane (the lateral offset of a
change under way is not recorded).
"""

from __future__ import annotations

import json
import math
import struct
import zlib
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np

from c2t_env.errors import C2TError

MAGIC = b"C2TREPLAY"
VERSION = 1
#: File name suffix of a replay.
SUFFIX = ".c2treplay"
#: Steps per chunk by default.
CHUNK_STEPS = 60
_ZLIB_LEVEL = 6
_BLOCK = struct.Struct("<cI")
_CHUNK_HEAD = struct.Struct("<II")


class ReplayError(C2TError):
    """A replay file is missing, not a replay, of another version, or damaged."""


def json_safe(value: Any) -> Any:
    """``value`` with NumPy scalars and arrays as Python values and NaN/inf as ``None``."""
    if isinstance(value, dict):
        return {str(k): json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [json_safe(v) for v in value]
    if isinstance(value, np.ndarray):
        return json_safe(value.tolist())
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def _plain_default(value: Any) -> Any:
    if isinstance(value, np.ndarray | np.generic):
        return json_safe(value)
    raise TypeError(f"{type(value).__name__} is not JSON serialisable")


def _shuffle(raw: bytes, itemsize: int) -> bytes:
    if itemsize == 1 or not raw:
        return raw
    return np.frombuffer(raw, np.uint8).reshape(-1, itemsize).T.tobytes()


def _unshuffle(raw: bytes, itemsize: int) -> bytes:
    if itemsize == 1 or not raw:
        return raw
    return np.frombuffer(raw, np.uint8).reshape(itemsize, -1).T.tobytes()


def encode_arrays(arrays: dict[str, np.ndarray], meta: dict[str, Any] | None = None) -> bytes:
    """``arrays`` (and the JSON ``meta``) as one compressed payload (see the module doc)."""
    head = dict(meta or {})
    specs, parts = [], []
    for name, value in arrays.items():
        arr = np.ascontiguousarray(value)
        specs.append([name, arr.dtype.str, list(arr.shape)])
        parts.append(_shuffle(arr.tobytes(), arr.dtype.itemsize))
    head["arrays"] = specs
    text = json.dumps(json_safe(head), separators=(",", ":"), allow_nan=False).encode()
    return zlib.compress(struct.pack("<I", len(text)) + text + b"".join(parts), _ZLIB_LEVEL)


def decode_arrays(payload: bytes) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """The inverse of :func:`encode_arrays`: ``(meta, arrays)``."""
    raw = zlib.decompress(payload)
    (n,) = struct.unpack_from("<I", raw)
    meta = json.loads(raw[4 : 4 + n])
    pos = 4 + n
    arrays = {}
    for name, dtype, shape in meta.pop("arrays"):
        dt = np.dtype(dtype)
        size = int(np.prod(shape, dtype=np.int64)) * dt.itemsize
        data = _unshuffle(raw[pos : pos + size], dt.itemsize)
        arrays[name] = np.frombuffer(data, dtype=dt).reshape(shape)
        pos += size
    return meta, arrays


def _write_block(out: BinaryIO, kind: bytes, payload: bytes) -> None:
    out.write(_BLOCK.pack(kind, len(payload)))
    out.write(payload)


#: Names of the per-step columns of a chunk, and their dtypes.
STEP_ARRAYS: dict[str, str] = {
    "n_vehicles": "<i4",
    "vehicle": "<i4",
    "drivable": "<i4",
    "dis_cm": "<i4",
    "speed_cms": "<u2",
    "phase": "i1",
    "mode": "i1",
    "light": "i1",
    "stopped": "<i2",
    "stats": "<f4",
    "harsh_count": "<i4",
    "harsh": "<i4",
    "red_count": "<i4",
    "red": "<i4",
    "ttc_count": "<i4",
    "ttc_follower": "<i4",
    "ttc_leader": "<i4",
    "ttc_ms": "<u2",
}
#: Columns with one row per step (the others are concatenated, with a ``*_count``/``n_vehicles``).
_PER_STEP = ("n_vehicles", "phase", "mode", "light", "stopped", "stats")
_EVENT_COLUMNS = {
    "n_vehicles": ("vehicle", "drivable", "dis_cm", "speed_cms"),
    "harsh_count": ("harsh",),
    "red_count": ("red",),
    "ttc_count": ("ttc_follower", "ttc_leader", "ttc_ms"),
}
_PER_STEP_COUNTS = ("harsh_count", "red_count", "ttc_count")


class ReplayWriter:
    """Streams an episode to a ``.c2treplay`` file, a chunk of steps at a time.

    Args:
        path: The file to write (created or replaced).
        header: The run and the network (see the module doc), JSON-serialisable.
        vehicles: The vehicles block's arrays (``flow``, ``index_in_flow``, ``length``,
            ``width``).
        chunk_steps: Steps per chunk.

    Raises:
        ReplayError: The file cannot be created.
    """

    def __init__(
        self,
        path: str | Path,
        header: dict[str, Any],
        vehicles: dict[str, np.ndarray],
        chunk_steps: int = CHUNK_STEPS,
    ) -> None:
        if chunk_steps < 1:
            raise ReplayError(f"chunk_steps must be >= 1, got {chunk_steps}")
        self.path = Path(path)
        try:
            self._out: BinaryIO = open(self.path, "wb")  # noqa: SIM115 - closed in close()
        except OSError as exc:
            raise ReplayError(f"cannot write {self.path}: {exc.strerror or exc}") from None
        self._out.write(MAGIC + bytes([VERSION]))
        head = {**header, "format_version": VERSION, "chunk_steps": int(chunk_steps)}
        # the header is mostly plain lists already: NumPy values only need converting, not a
        # walk over every coordinate (json_safe of a Jinan network takes half a second)
        text = json.dumps(
            head, separators=(",", ":"), allow_nan=False, default=_plain_default
        ).encode()
        _write_block(self._out, b"H", zlib.compress(text, _ZLIB_LEVEL))
        _write_block(self._out, b"V", encode_arrays(vehicles))
        self.chunk_steps = int(chunk_steps)
        self.steps_written = 0
        self._steps: list[dict[str, np.ndarray]] = []
        self._records: list[dict[str, Any]] = []
        self._first_step = 0

    def add_step(self, step: int, columns: dict[str, np.ndarray]) -> None:
        """Append one step: every name of :data:`STEP_ARRAYS`; per-step columns one row, the
        others this step's values (``n_vehicles`` and the ``*_count`` columns are scalars)."""
        if not self._steps:
            self._first_step = int(step)
        self._steps.append(columns)
        if len(self._steps) >= self.chunk_steps:
            self.flush()

    def add_record(self, entry: dict[str, Any]) -> None:
        """Append a decision's record (``{"step", "signal", "record", ...}``) to the current
        chunk."""
        self._records.append(entry)

    def flush(self) -> None:
        """Write the steps gathered so far as one chunk (nothing if there are none)."""
        if not self._steps:
            return
        arrays = {}
        for name, dtype in STEP_ARRAYS.items():
            parts = [np.asarray(s[name], dtype=dtype) for s in self._steps]
            if name in _PER_STEP or name in _PER_STEP_COUNTS:
                arrays[name] = np.stack(parts)
            else:
                arrays[name] = np.concatenate(parts) if parts else np.zeros(0, dtype)
        payload = _CHUNK_HEAD.pack(self._first_step, len(self._steps)) + encode_arrays(
            arrays, {"records": self._records}
        )
        _write_block(self._out, b"C", payload)
        self._out.flush()
        self.steps_written += len(self._steps)
        self._steps, self._records = [], []

    def close(self, summary: dict[str, Any] | None = None) -> None:
        """Write the last chunk and the end block (``summary``: the run's metrics), and close."""
        if self._out.closed:
            return
        self.flush()
        text = json.dumps(json_safe(summary or {}), separators=(",", ":"), allow_nan=False)
        _write_block(self._out, b"E", zlib.compress(text.encode(), _ZLIB_LEVEL))
        self._out.close()

    def abort(self) -> None:
        """Close without an end block (the file reads as an incomplete recording)."""
        if not self._out.closed:
            self._out.close()


@dataclass(frozen=True)
class Chunk:
    """One decoded chunk: ``n_steps`` steps from ``first_step``.

    Attributes:
        first_step: Step index of its first step (steps since reset; the state after it).
        n_steps: Steps it holds.
        arrays: Its columns (:data:`STEP_ARRAYS`).
        records: The decisions' records taken in its steps.
    """

    first_step: int
    n_steps: int
    arrays: dict[str, np.ndarray]
    records: list[dict[str, Any]]

    def step_slices(self, count: str = "n_vehicles") -> np.ndarray:
        """Offsets of each step's rows in the columns counted by ``count``, ``int64[K + 1]``."""
        offsets = np.zeros(self.n_steps + 1, dtype=np.int64)
        np.cumsum(self.arrays[count], out=offsets[1:])
        return offsets

    def step(self, k: int) -> dict[str, np.ndarray]:
        """The columns of the chunk's ``k``-th step (per-step rows, and that step's values)."""
        out = {name: self.arrays[name][k] for name in _PER_STEP}
        for count, names in _EVENT_COLUMNS.items():
            off = self.step_slices(count)
            for name in names:
                out[name] = self.arrays[name][off[k] : off[k + 1]]
        return out


class ReplayReader:
    """Reads a ``.c2treplay`` file: the header at once, chunks on demand.

    Args:
        path: The file.

    Raises:
        ReplayError: No such file, not a replay, another format version, or a damaged
            header (a damaged chunk raises when it is read).
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        try:
            data = self.path.read_bytes()
        except OSError as exc:
            raise ReplayError(f"cannot read replay {self.path}: {exc.strerror or exc}") from None
        if not data.startswith(MAGIC):
            raise ReplayError(f"{self.path}: not a C2T replay (it does not start with {MAGIC!r})")
        version = data[len(MAGIC)] if len(data) > len(MAGIC) else None
        if version != VERSION:
            raise ReplayError(
                f"{self.path}: replay format version {version}, this C2T reads {VERSION}"
            )
        self._data = data
        self.header: dict[str, Any] = {}
        self.vehicles: dict[str, np.ndarray] = {}
        self.summary: dict[str, Any] | None = None
        #: ``(payload offset, payload length, first_step, n_steps)`` of every chunk.
        self.chunks: list[tuple[int, int, int, int]] = []
        for kind, start, length in self._blocks():
            payload = data[start : start + length]
            try:
                if kind == b"H":
                    self.header = json.loads(zlib.decompress(payload))
                elif kind == b"V":
                    self.vehicles = decode_arrays(payload)[1]
                elif kind == b"C":
                    first, n = _CHUNK_HEAD.unpack_from(payload)
                    self.chunks.append(
                        (start + _CHUNK_HEAD.size, length - _CHUNK_HEAD.size, first, n)
                    )
                elif kind == b"E":
                    self.summary = json.loads(zlib.decompress(payload))
            except (zlib.error, ValueError, struct.error) as exc:
                raise ReplayError(f"{self.path}: damaged {kind.decode()} block: {exc}") from None
        if not self.header:
            raise ReplayError(f"{self.path}: the replay has no header block")
        self._cache: dict[int, Chunk] = {}

    def _blocks(self) -> Iterator[tuple[bytes, int, int]]:
        pos = len(MAGIC) + 1
        data = self._data
        while pos + _BLOCK.size <= len(data):
            kind, length = _BLOCK.unpack_from(data, pos)
            start = pos + _BLOCK.size
            if start + length > len(data):  # a block cut off by a crash mid-write
                return
            yield kind, start, length
            pos = start + length

    @property
    def complete(self) -> bool:
        """Whether the recording was closed (it has its end block)."""
        return self.summary is not None

    @property
    def n_steps(self) -> int:
        """Steps recorded."""
        return sum(c[3] for c in self.chunks)

    @property
    def first_step(self) -> int:
        """Step index of the first recorded step."""
        return self.chunks[0][2] if self.chunks else 0

    def chunk(self, i: int) -> Chunk:
        """Chunk ``i`` (decoded once, then cached)."""
        if not 0 <= i < len(self.chunks):
            raise ReplayError(f"{self.path}: chunk {i} out of range (0..{len(self.chunks) - 1})")
        if i not in self._cache:
            start, length, first, n = self.chunks[i]
            try:
                meta, arrays = decode_arrays(self._data[start : start + length])
            except (zlib.error, ValueError, struct.error) as exc:
                raise ReplayError(f"{self.path}: damaged chunk {i}: {exc}") from None
            if len(self._cache) > 8:
                self._cache.pop(next(iter(self._cache)))
            self._cache[i] = Chunk(first, n, arrays, meta.get("records", []))
        return self._cache[i]

    def iter_chunks(self) -> Iterator[Chunk]:
        """Every chunk in order."""
        for i in range(len(self.chunks)):
            yield self.chunk(i)

    def locate(self, step: int) -> tuple[int, int]:
        """``(chunk, row)`` of step ``step``."""
        for i, (_, _, first, n) in enumerate(self.chunks):
            if first <= step < first + n:
                return i, step - first
        raise ReplayError(
            f"{self.path}: step {step} not recorded (steps {self.first_step}.."
            f"{self.first_step + self.n_steps - 1})"
        )

    def records(self) -> list[dict[str, Any]]:
        """Every decision's record, in time order."""
        return [r for c in self.iter_chunks() for r in c.records]
