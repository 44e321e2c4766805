"""Protobuf messages of fixed layout, packed and viewed with numpy (docs/recording.md, Encoding).

A sampled channel's message is a run of (key, fixed-width value) pairs, every field present
(proto3 ``optional``), so all its messages have the same bytes. The writer builds whole MCAP
Message records (31-byte header + payload) as ONE numpy structured array per call; the reader
views each run of consecutive records in a decompressed chunk as a structured array and copies out
only the columns asked for. Nothing here loops over messages in Python, except:

* events and log messages (variable-length strings; a few hundred per session), which go through
  the protobuf runtime (``sessions.schemas.message_class``);
* payloads that do not have the fixed layout (a file written by another protobuf writer that, for
  instance, omits a field), which are decoded by the protobuf runtime too, so that any valid
  protobuf message reads correctly, only slower.
"""

from __future__ import annotations

import functools

from typing import Any, Mapping, Optional, Sequence

import numpy as np

from sessions.messages import TopicMessages
from sessions.schemas import EMG_BLOCK, LOG, ChannelSpec, message_class, payload_dtype, tag_values, varint

MESSAGE_OPCODE = 0x05
#: MCAP Message record header: opcode, record length, channel id, sequence, log time, publish
#: time. numpy packs structured dtypes without padding: exactly the 31 bytes of the spec.
MESSAGE_HEADER = np.dtype(
    [("opcode", "u1"), ("length", "<u8"), ("channel_id", "<u2"), ("sequence", "<u4"), ("log_time", "<u8"), ("publish_time", "<u8")]
)
HEADER_SIZE = MESSAGE_HEADER.itemsize  # 31
RECORD_PREFIX = 9  # opcode + length


@functools.lru_cache(maxsize=None)
def _with_header(payload: np.dtype) -> np.dtype:
    return np.dtype(MESSAGE_HEADER.descr + [(n, payload.fields[n][0]) for n in payload.names])


#: Significant mantissa bits kept of every recorded ``float`` sample and raw EMG sample
#: (``sessions.writer.WriterOptions.float_keep_bits``): see :func:`round_float32`.
DEFAULT_FLOAT_KEEP_BITS = 16
_F32_MANTISSA_BITS = 23
_F32_EXPONENT = np.uint32(0x7F800000)


def _bitround_inplace(bits: np.ndarray, keep_bits: Optional[int]) -> None:
    """:func:`round_float32` in place on the uint32 view of float32 values (any strides, also
    unaligned: the float fields of packed records)."""
    if keep_bits is None or keep_bits >= _F32_MANTISSA_BITS or bits.size == 0:
        return
    drop = _F32_MANTISSA_BITS - keep_bits
    # Round half to even on the kept mantissa: add half a quantum less one, plus the lowest kept
    # bit, then clear the dropped bits (a carry into the exponent is the correct rounding up).
    step = bits >> np.uint32(drop)
    step &= np.uint32(1)
    step += np.uint32((1 << (drop - 1)) - 1)
    mask = np.uint32((0xFFFFFFFF >> drop) << drop)
    if np.maximum.reduce(bits & _F32_EXPONENT, axis=None) != _F32_EXPONENT:
        bits += step  # all finite (the usual case): in place
        bits &= mask
        return
    special = (bits & _F32_EXPONENT) == _F32_EXPONENT  # inf and NaN keep their bits
    rounded = bits + step
    rounded &= mask
    np.copyto(bits, rounded, where=~special)


def round_float32(values: Any, keep_bits: Optional[int]) -> np.ndarray:
    """Values as the recording stores them: float32, rounded to ``keep_bits`` significant mantissa
    bits ("BitRound", Klöwer et al. 2021, Nat. Comput. Sci. 1:713; the ``quantize`` BitRound mode
    of netCDF-4 / HDF5 and numcodecs' ``BitRound``).

    Round to nearest, ties to even, on the binary mantissa, which is IEEE rounding to a float
    with a ``keep_bits``-bit mantissa: the relative error is at most ``2**-(keep_bits + 1)``.
    The dropped bits are zeros that zstd then removes; for sensor data they hold only noise: a
    16-bit DAQ resolves full scale / 2**16, and with 16 kept bits the error, <= |v| * 2**-17 <=
    full scale * 2**-17, is a quarter of its LSB (the argument of "bit grooming", Zender 2016,
    Geosci. Model Dev. 9:3199). Infinities and NaN are kept as they are; finite values beyond the
    largest such float round to infinity, as IEEE rounding does.

    Parameters
    ----------
    values : array_like
        Any shape; converted to float32 first (the wire type) when it is not.
    keep_bits : int or None
        1..23; None (or 23) keeps full float32.

    Returns
    -------
    ndarray of float32, the shape of ``values`` (a new array).
    """
    out = np.array(values, dtype=np.float32)  # a copy
    _bitround_inplace(out.reshape(-1).view(np.uint32), keep_bits)
    return out


class _Packer:
    """The records of one fixed layout: its dtype, and one record's constant bytes (opcode,
    length, channel id, field keys), built once; packing N records is a broadcast copy of those
    bytes plus one assignment per varying field (a few microseconds for a 0.25 s window)."""

    def __init__(self, dtype: np.dtype, channel_id: int, keys: Mapping[str, int], floats: Sequence[str] = ()) -> None:
        self.dtype = dtype
        self.field_names: tuple[str, ...] = ()  # a channel's fields (set by _channel_packer)
        #: The float32 values of a record as runs of equally spaced ones: (byte offset of the
        #: first, count, spacing), for rounding them all with one strided view per run.
        self.float_runs: list[tuple[int, int, int]] = []
        for name in floats:
            base, shape = dtype.fields[name][1], dtype.fields[name][0].shape
            if shape:  # a block of samples: contiguous
                self.float_runs.append((base, int(np.prod(shape)), 4))
                continue
            if self.float_runs:
                first, count, spacing = self.float_runs[-1]
                if count == 1 and base > first:
                    self.float_runs[-1] = (first, 2, base - first)
                    continue
                if base == first + count * spacing:
                    self.float_runs[-1] = (first, count + 1, spacing)
                    continue
            self.float_runs.append((base, 1, 4))
        one = np.zeros(1, dtype=dtype)
        one["opcode"] = MESSAGE_OPCODE
        one["length"] = dtype.itemsize - RECORD_PREFIX
        one["channel_id"] = channel_id
        for key, value in keys.items():
            one[key] = value
        self._constant = one.view(np.uint8)

    def empty(self, log_times: np.ndarray, seq0: int) -> np.ndarray:
        """N records with the header and keys filled in, values still to be assigned."""
        return self.fill(np.empty(len(log_times) * self.dtype.itemsize, dtype=np.uint8), log_times, seq0)

    def fill(self, raw: np.ndarray, log_times: np.ndarray, seq0: int) -> np.ndarray:
        """The same in ``raw``, a contiguous uint8 array of N records' bytes (the writer packs
        into its buffer this way): returns the structured view of it."""
        n = len(log_times)
        raw = raw.reshape(n, self.dtype.itemsize)
        raw[:] = self._constant
        rec = raw.view(self.dtype).reshape(n)
        rec["sequence"] = np.arange(seq0, seq0 + n, dtype=np.uint32)
        rec["log_time"] = log_times
        rec["publish_time"] = log_times
        return rec

    def round_floats(self, raw: np.ndarray, n: int, keep_bits: Optional[int]) -> None:
        """Round the float32 values of the n records in ``raw`` (their contiguous uint8 bytes) in
        place (:func:`round_float32`), one strided uint32 view per run of float fields."""
        if keep_bits is None or keep_bits >= _F32_MANTISSA_BITS or not n:
            return
        size = self.dtype.itemsize
        for offset, count, spacing in self.float_runs:
            view = np.ndarray((n, count), dtype="<u4", buffer=raw, offset=offset, strides=(size, spacing))
            bits = view.copy()  # aligned: the arithmetic on the unaligned view costs 3x more
            _bitround_inplace(bits, keep_bits)
            view[...] = bits


_PACKERS: dict[int, tuple[ChannelSpec, _Packer]] = {}


def _channel_packer(spec: ChannelSpec) -> _Packer:
    # Keyed by identity: hashing a ChannelSpec (a frozen dataclass of its whole field table) for
    # an lru_cache costs more than packing a window.
    hit = _PACKERS.get(id(spec))
    if hit is None or hit[0] is not spec:
        floats = [f.name for f in spec.fields if f.wire == "float"]
        hit = _PACKERS[id(spec)] = (spec, _Packer(_with_header(payload_dtype(spec)), spec.channel_id, tag_values(spec), floats))
        hit[1].field_names = spec.field_names
    return hit[1]


def fill_columns(spec: ChannelSpec, rec: np.ndarray, columns: Sequence[Any], keep_bits: Optional[int]) -> None:
    """Assign a fixed-layout channel's values to its records (:func:`encode_records`): ``rec`` a
    contiguous array of the channel's records, ``columns`` in field order (an array of shape (N,),
    or None for NaN); then the ``float`` fields are rounded as :func:`round_float32`, in place."""
    packer = _channel_packer(spec)
    for name, col in zip(packer.field_names, columns):
        rec[name] = np.nan if col is None else col
    packer.round_floats(rec.view(np.uint8), len(rec), keep_bits)


def encode_records(spec: ChannelSpec, columns: Mapping[str, np.ndarray], log_times: np.ndarray, seq0: int,
                   keep_bits: Optional[int] = None) -> np.ndarray:
    """MCAP Message records of a fixed-layout channel, one structured array.

    Parameters
    ----------
    spec : ChannelSpec
        A channel whose fields are all fixed-width.
    columns : mapping of field -> ndarray, shape (N,)
        Every field (float fields are rounded to their wire width: float32 for ``float``).
    log_times : ndarray of int64, shape (N,)
        Log time of each message, ns (also its publish time).
    seq0 : int
        Sequence number of the first message.
    keep_bits : int or None
        ``float`` fields rounded to this many mantissa bits (:func:`round_float32`); None: full float32.

    Returns
    -------
    ndarray, shape (N,)
        ``.tobytes()`` is the N records back to back.
    """
    rec = _channel_packer(spec).empty(log_times, seq0)
    fill_columns(spec, rec, [columns[name] for name in spec.field_names], keep_bits)
    return rec


def _emg_payload_dtype(n: int) -> tuple[np.dtype, bytes]:
    t0, fs, samples = EMG_BLOCK.fields
    length = varint(4 * n)
    dt = np.dtype(
        [
            ("_k_t0_s", "u1"), ("t0_s", "<f8"), ("_k_fs_hz", "u1"), ("fs_hz", "<f8"),
            ("_k_samples_V", "u1"), ("_len", "u1", (len(length),)), ("samples_V", "<f4", (n,)),
        ]
    )
    return dt, samples.tag[0:1] + length


@functools.lru_cache(maxsize=64)
def _emg_packer(n: int) -> _Packer:
    payload, key_and_len = _emg_payload_dtype(n)
    t0f, fsf, _ = EMG_BLOCK.fields
    keys = {"_k_t0_s": t0f.tag[0], "_k_fs_hz": fsf.tag[0], "_k_samples_V": key_and_len[0]}
    packer = _Packer(_with_header(payload), EMG_BLOCK.channel_id, keys, floats=("samples_V",))
    packer._constant.view(packer.dtype)["_len"] = np.frombuffer(key_and_len[1:], dtype=np.uint8)
    return packer


def encode_emg_records(t0_s: np.ndarray, fs_hz: float, samples_V: np.ndarray, log_times: np.ndarray, seq0: int,
                       keep_bits: Optional[int] = None) -> np.ndarray:
    """``/emg/raw`` records of K blocks of n samples each (one structured array).

    Parameters
    ----------
    t0_s : ndarray, shape (K,)
        Time of each block's first sample, s.
    fs_hz : float
    samples_V : ndarray, shape (K * n,)
        The samples, V (stored as float32: a 16-bit amplifier needs no more).
    log_times : ndarray of int64, shape (K,)
    seq0 : int
    keep_bits : int or None
        Samples rounded to this many mantissa bits (:func:`round_float32`); None: full float32.
    """
    k = len(t0_s)
    n = samples_V.size // k
    return _fill_emg_records(_emg_packer(n).empty(log_times, seq0), t0_s, fs_hz, samples_V, keep_bits)


def emg_record_size(n: int) -> int:
    """Bytes of one ``/emg/raw`` record of n samples."""
    return _emg_packer(n).dtype.itemsize


def pack_emg_records(raw: np.ndarray, t0_s: np.ndarray, fs_hz: float, samples_V: np.ndarray, log_times: np.ndarray, seq0: int,
                     keep_bits: Optional[int] = None) -> np.ndarray:
    """:func:`encode_emg_records` into ``raw`` (uint8, K * ``emg_record_size(n)`` bytes)."""
    k = len(t0_s)
    return _fill_emg_records(_emg_packer(samples_V.size // k).fill(raw, log_times, seq0), t0_s, fs_hz, samples_V, keep_bits)


def _fill_emg_records(rec: np.ndarray, t0_s: np.ndarray, fs_hz: float, samples_V: np.ndarray, keep_bits: Optional[int]) -> np.ndarray:
    k = len(t0_s)
    n = samples_V.size // k
    rec["t0_s"] = t0_s
    rec["fs_hz"] = fs_hz
    rec["samples_V"] = samples_V.reshape(k, n)
    _emg_packer(n).round_floats(rec.view(np.uint8), k, keep_bits)
    return rec


def encode_message(spec: ChannelSpec, values: Mapping[str, Any]) -> bytes:
    """One payload through the protobuf runtime (events, log)."""
    cls = message_class(spec)
    if spec is LOG:
        msg = cls(level=int(values["level"]), message=values["message"], name=values["name"], file=values["file"], line=int(values["line"]))
        msg.timestamp.seconds = int(values["timestamp_ns"]) // 1_000_000_000
        msg.timestamp.nanos = int(values["timestamp_ns"]) % 1_000_000_000
        return msg.SerializeToString(deterministic=True)
    return cls(**values).SerializeToString(deterministic=True)


def record_bytes(channel_id: int, sequence: int, log_time: int, payload: bytes) -> bytes:
    """One MCAP Message record."""
    head = np.zeros(1, dtype=MESSAGE_HEADER)
    head["opcode"] = MESSAGE_OPCODE
    head["length"] = HEADER_SIZE - RECORD_PREFIX + len(payload)
    head["channel_id"] = channel_id
    head["sequence"] = sequence
    head["log_time"] = log_time
    head["publish_time"] = log_time
    return head.tobytes() + payload


# -- decoding ----------------------------------------------------------------------------------

def _strided_gather(data: np.ndarray, starts: np.ndarray, dtype: np.dtype) -> np.ndarray:
    """``dtype`` items at byte offsets ``starts`` of ``data``, copied into one array (one view per
    run of equally spaced items, so a chunk's worth of records is one copy)."""
    n = starts.size
    if n == 0:
        return np.zeros(0, dtype=dtype)
    if n == 1:
        return data[int(starts[0]) : int(starts[0]) + dtype.itemsize].copy().view(dtype)
    step = np.diff(starts)
    # A run: items at a constant spacing (the records of one channel inside one chunk).
    brk = np.flatnonzero(step[1:] != step[:-1]) + 1
    bounds = np.concatenate(([0], brk, [n]))
    pieces = []
    size = dtype.itemsize
    for a, b in zip(bounds[:-1].tolist(), bounds[1:].tolist()):
        count = b - a
        stride = int(starts[a + 1] - starts[a]) if count > 1 else size
        if stride < size:
            # Overlapping items cannot be one view: one at a time (never in our files).
            pieces.extend(data[int(s) : int(s) + size].reshape(1, size) for s in starts[a:b].tolist())
            continue
        # Raw bytes, (count, size): joining plain uint8 arrays is far cheaper than joining
        # structured ones.
        pieces.append(np.ndarray((count, size), dtype=np.uint8, buffer=data, offset=int(starts[a]), strides=(stride, 1)))
    raw = np.concatenate(pieces) if len(pieces) > 1 else pieces[0].copy()
    return raw.reshape(-1).view(dtype)


def _keys_match(values: np.ndarray, expected: Mapping[str, int]) -> bool:
    """Every row's key fields hold the expected keys: the key bytes of all rows compared at once
    (one column selection of the rows' raw bytes), not one field at a time."""
    if not len(values) or not expected:
        return True
    dt = values.dtype
    cols, want = [], []
    for k, v in expected.items():
        field, offset = dt.fields[k][:2]
        cols.extend(range(offset, offset + field.itemsize))
        want.extend(int(v).to_bytes(field.itemsize, "little"))
    raw = values.view(np.uint8).reshape(len(values), dt.itemsize)
    return bool((raw[:, cols] == np.array(want, dtype=np.uint8)).all())


def _runtime_columns(spec: ChannelSpec, msgs: TopicMessages, names: Sequence[str]) -> dict[str, np.ndarray]:
    """Columns through the protobuf runtime, one message at a time (events, log, foreign layouts)."""
    cls = message_class(spec)
    out: dict[str, list] = {n: [] for n in names}
    # A float field a message lacks (written before the field was appended) reads as NaN.
    optional_floats = {f.name for f in spec.fields if f.wire == "float" and f.name in names and spec is not LOG}
    for payload in msgs.payloads():
        try:
            m = cls.FromString(payload)
        except Exception as exc:  # google.protobuf.message.DecodeError
            raise ValueError(f"{spec.topic}: a message does not decode as {spec.schema_name} ({exc})") from None
        for n in names:
            out[n].append(getattr(m, n) if n not in optional_floats or m.HasField(n) else float("nan"))
    cols: dict[str, np.ndarray] = {}
    for f in spec.fields:
        if f.name not in out:
            continue
        if f.kind == "float":
            cols[f.name] = np.array(out[f.name], dtype=np.float64)
        elif f.kind == "int":
            cols[f.name] = np.array(out[f.name], dtype=np.int64)
        elif f.kind == "str":
            cols[f.name] = np.array(out[f.name], dtype=object)
        else:
            cols[f.name] = [np.asarray(v, dtype=np.float64) for v in out[f.name]]
    return cols


def decode_columns(spec: ChannelSpec, msgs: TopicMessages, names: Sequence[str] | None = None) -> dict[str, np.ndarray]:
    """Columns of a channel's messages, in the order the messages are held.

    Parameters
    ----------
    spec : ChannelSpec
        Not ``/emg/raw`` (see :func:`decode_emg`).
    msgs : TopicMessages
    names : sequence of str, optional
        The fields to decode (default all), in any order; the others are not copied.

    Returns
    -------
    dict of field -> ndarray, shape (N,)
        float fields as float64, indexes as int64, text as object arrays.

    Raises
    ------
    ValueError
        A message that does not decode.
    """
    names = list(spec.field_names if names is None else names)
    if len(msgs) == 0:
        empty = {"float": np.float64, "int": np.int64, "str": object}
        return {f.name: np.zeros(0, dtype=empty[f.kind]) for f in spec.fields if f.name in names}
    if spec.fixed_layout:
        full = payload_dtype(spec)
        size = int(msgs.sizes[0])
        if bool(np.all(msgs.sizes == size)):
            # The channel's layout, or (a file of an earlier format) the layout of its first m
            # fields, when the fields appended since are floats: those read as NaN.
            m = len(spec.fields)
            dt = full
            if size != full.itemsize:
                m = next((j for j in range(len(spec.fields) - 1, 0, -1) if _prefix_dtype(full, j).itemsize == size), 0)
                dt = _prefix_dtype(full, m) if m else None
                if m and any(f.kind != "float" for f in spec.fields[m:]):
                    dt = None
            if dt is not None:
                rows = _strided_gather(msgs.data, msgs.starts, dt)
                tags = tag_values(spec)
                if _keys_match(rows, {k: v for k, v in tags.items() if k in dt.names}):
                    out = {}
                    for f in spec.fields:
                        if f.name in names:
                            if f.name in dt.names:
                                out[f.name] = rows[f.name].astype(np.float64 if f.kind == "float" else np.int64)
                            else:
                                out[f.name] = np.full(len(rows), np.nan)
                    return out
    return _runtime_columns(spec, msgs, names)


def _prefix_dtype(full: np.ndarray, m: int) -> np.dtype:
    """The payload dtype of a channel's first m fields (key and value each)."""
    return np.dtype(full.descr[: 2 * m])


def decode_emg(msgs: TopicMessages) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The raw EMG of ``/emg/raw`` messages, in the order held.

    Returns
    -------
    t_s : ndarray, shape (M,)
        Time of every sample, s.
    samples_V : ndarray, shape (M,)
    fs_hz : ndarray, shape (K,)
        Rate of each block.
    lengths : ndarray of int64, shape (K,)
        Samples per block.
    """
    k = len(msgs)
    if k == 0:
        z = np.zeros(0)
        return z, z, z, np.zeros(0, dtype=np.int64)
    t0 = np.empty(k)
    fs = np.empty(k)
    lengths = np.empty(k, dtype=np.int64)
    pieces: list[tuple[np.ndarray, np.ndarray]] = []  # (message indexes, samples of shape (len, n))
    sizes = msgs.sizes
    for size in np.unique(sizes).tolist():
        idx = np.flatnonzero(sizes == size)
        done = False
        for len_bytes in (1, 2, 3):
            n4 = size - 19 - len_bytes
            if n4 < 0 or n4 % 4:
                continue
            dt, key_and_len = _emg_payload_dtype(n4 // 4)
            if dt.itemsize != size or len(key_and_len) != 1 + len_bytes:
                continue
            rows = _strided_gather(msgs.data, msgs.starts[idx], dt)
            t0f, fsf, sf = EMG_BLOCK.fields
            ok = (
                np.all(rows["_k_t0_s"] == t0f.tag[0]) and np.all(rows["_k_fs_hz"] == fsf.tag[0])
                and np.all(rows["_k_samples_V"] == sf.tag[0])
                and np.all(rows["_len"] == np.frombuffer(key_and_len[1:], dtype=np.uint8))
            )
            if ok:
                t0[idx], fs[idx], lengths[idx] = rows["t0_s"], rows["fs_hz"], n4 // 4
                pieces.append((idx, rows["samples_V"]))  # float32, widened as it is copied below
                done = True
                break
        if not done:
            cols = _runtime_columns(EMG_BLOCK, msgs.take(idx), EMG_BLOCK.field_names)
            t0[idx], fs[idx] = cols["t0_s"], cols["fs_hz"]
            lengths[idx] = [v.size for v in cols["samples_V"]]
            for j, v in zip(idx.tolist(), cols["samples_V"]):
                pieces.append((np.array([j]), v.reshape(1, -1)))
    # Samples in message order: block j's samples go to [offset[j], offset[j] + lengths[j]). Copied
    # per run of consecutive messages of one block length (our files: a few runs, the short
    # blocks before rests), each sample's time t0 + i / fs computed per block row.
    offset = np.concatenate(([0], np.cumsum(lengths)))
    samples = np.empty(int(offset[-1]))
    t = np.empty(int(offset[-1]))
    group = np.empty(k, dtype=np.int64)  # which piece holds message j, at which row
    row = np.empty(k, dtype=np.int64)
    for g, (idx, _) in enumerate(pieces):
        group[idx] = g
        row[idx] = np.arange(idx.size)
    cuts = np.flatnonzero((np.diff(group) != 0) | (np.diff(row) != 1)) + 1
    for a, b in zip(np.concatenate(([0], cuts)).tolist(), np.concatenate((cuts, [k])).tolist()):
        block = pieces[int(group[a])][1]
        r0 = int(row[a])
        rows_ab = block[r0 : r0 + (b - a)]
        n = rows_ab.shape[1]
        if n == 0:
            continue
        lo, hi = int(offset[a]), int(offset[b])
        samples[lo:hi].reshape(b - a, n)[...] = rows_ab  # one pass: gathered, and float32 widened
        t[lo:hi] = (t0[a:b, None] + np.arange(n)[None, :] / fs[a:b, None]).ravel()
    return t, samples, fs, lengths


__all__ = [
    "DEFAULT_FLOAT_KEEP_BITS", "HEADER_SIZE", "round_float32", "fill_columns", "MESSAGE_HEADER", "decode_columns", "decode_emg", "encode_emg_records", "encode_message",
    "encode_records", "record_bytes",
]
