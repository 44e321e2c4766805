"""Read a recorded session back: ``read_session(path) -> Session``.

A session is one or more segment files (``sessions.layout``) read in segment order as one. Each
file is scanned front to back with ``mcap``'s stream reader (``sessions.mcapfile.scan_records``);
its chunks are decompressed back to back into one buffer, CRC-checked, and their records found a
run at a time (``sessions.mcapfile.walk_chunk``), so a topic's messages are offsets into that
buffer (``sessions.messages.TopicMessages``) and a channel decodes as numpy views of its fixed
layout (``sessions.codec``). A complete file's summary is read by ``mcap``'s reader and checked
against what the scan found. A complete file is read through its summary instead: the file in one
read, each chunk where its chunk index says, and its messages through its MessageIndex records
(checked to tile the chunk, each entry the message of its channel and log time; otherwise the
chunk is walked).

Recording formats 2 and 3 read; format 2's ``/emg/envelope`` channel is ``Session.envelope``
as format 3's ``/device/state.emg_envelope_V`` is.

A file that was cut off (no footer, a partial last chunk) is detected at the first record that
cannot be read. By default such a file is an error that says how to repair it
(``isotonic sessions recover FILE --in-place``); ``allow_truncated=True`` reads everything up to
that point instead (``Session.complete`` is then False). A segment followed by a later one (the
session was resumed after its writer died) is always read that way: the resumption acknowledged
the loss.

Segments join with no sample counted twice: a resumed segment starts again at the block that was
interrupted, so the earlier segments' messages from that time on (the interrupted block's partial
data, on every channel) are dropped. Faults and log lines of the dropped stretch are kept.

Files of recording format 1 (JSON messages) are refused with an error that names the version.

Nothing here can hang or grow without bound on a damaged or foreign file: every length read from
the file is checked against the file size (and a chunk's uncompressed size against
``MAX_CHUNK_BYTES``) before anything is allocated.
"""

from __future__ import annotations

import io
import json
import struct
from dataclasses import dataclass, field, replace
from functools import cached_property
from pathlib import Path
from typing import Any, Optional, Sequence

import numpy as np
import pandas as pd
from mcap.reader import make_reader
from mcap.records import Attachment, Channel, Chunk, DataEnd, Header, Message, Metadata, Schema

from sessions import layout
from sessions.codec import HEADER_SIZE, decode_columns, decode_emg
from sessions.mcapfile import MAGIC, MAX_CHUNK_BYTES, ChunkRecords, ScanResult, decompress_chunk_into, scan_records, walk_chunk
from sessions.messages import TopicMessages
from sessions.schemas import BY_KEY, BY_TOPIC, DEVICE_STATE, EMG_BLOCK, EVENT, LOG, MESSAGE_ENCODING, READABLE_FORMAT_VERSIONS, ChannelSpec
from subjects.errors import IsotonicError


@dataclass
class FileContents:
    """What one MCAP file holds, undecoded."""

    path: Path
    complete: bool  # data section, summary and footer all present and consistent
    problem: str  # why not complete ("" when complete)
    messages: dict[str, TopicMessages] = field(default_factory=dict)  # topic -> its messages, in file order
    encodings: dict[str, str] = field(default_factory=dict)  # topic -> message encoding
    metadata: list[tuple[str, dict[str, str]]] = field(default_factory=list)
    attachments: list[Attachment] = field(default_factory=list)
    header_library: str = ""
    superseded: bool = False  # truncated, and a later segment resumed the session


def _recover_hint(path: Path) -> str:
    return (
        f"run `isotonic sessions recover {path} --in-place` (it keeps every intact chunk and saves the damaged "
        f"original as {path.name}.damaged), then read the session again"
    )


class _Problem(Exception):
    pass


def read_file(path: str | Path, *, allow_truncated: bool = False) -> FileContents:
    """Read every message, metadata record and attachment of one MCAP file.

    Parameters
    ----------
    path : str or Path
    allow_truncated : bool
        Return what is readable from a file that was cut off or is damaged part-way (with
        ``complete=False``) instead of raising.

    Raises
    ------
    IsotonicError
        Not a file, not an MCAP file, or (without ``allow_truncated``) truncated or damaged.
    """
    path = Path(path)
    if not path.is_file():
        raise IsotonicError(f"{path}: no such file")
    size = path.stat().st_size
    try:
        f = open(path, "rb")
    except OSError as exc:
        raise IsotonicError(f"cannot read {path}: {exc.strerror or exc}") from None
    with f:
        head = f.read(len(MAGIC))
        f.seek(0)
        if head != MAGIC:
            raise IsotonicError(f"{path}: not an MCAP file (it does not start with the MCAP magic bytes)")
        indexed = _read_indexed(f, path)
        if indexed is not None:
            return indexed
        f.seek(0)
        out = FileContents(path=path, complete=False, problem="")
        scan = ScanResult()
        # The whole data section first (chunks stay compressed), then every chunk decompressed
        # into one buffer and its records found; then the records in file order, as a stream
        # reader would meet them, stopping at the first problem.
        entries = [(record, f.tell()) for record in scan_records(f, size, scan)]
        chunks = [r for r, _ in entries if isinstance(r, Chunk)]
        data, walks, chunk_failed, chunk_error = _decompress_and_walk(chunks)
        schemas: dict[int, Schema] = {}
        channels: dict[int, Channel] = {}
        known = np.zeros(1 << 16, dtype=bool)  # channel ids defined so far (ids are u16)
        loose: list[tuple[int, Message]] = []  # messages outside chunks, with their place in the file
        used: list[tuple[int, ChunkRecords]] = []  # (place in the file, records) of the chunks read
        problem = ""

        def add_channel(ch: Channel) -> str:
            if ch.schema_id != 0 and ch.schema_id not in schemas:
                return f"channel {ch.topic} refers to unknown schema {ch.schema_id}"
            channels[ch.id] = ch
            known[ch.id] = True
            out.encodings.setdefault(ch.topic, ch.message_encoding)
            return ""

        def unknown_channels(cids: np.ndarray) -> str:
            # A message on a channel not defined before it means the file is corrupt here.
            if cids.size and not known[cids].all():
                return f"messages on unknown channel ids {sorted(set(cids[~known[cids]].tolist()))}"
            return ""

        chunk_no = 0
        for entry_no, (record, pos) in enumerate(entries):
            if isinstance(record, Schema):
                schemas[record.id] = record
            elif isinstance(record, Channel):
                problem = add_channel(record)
            elif isinstance(record, Chunk):
                if chunk_no == chunk_failed:
                    problem = f"damaged chunk before byte {pos} ({chunk_error})"
                    break
                w = walks[chunk_no]
                for sc in w.schemas:
                    schemas[sc.id] = sc
                for ch in w.channels:
                    problem = problem or add_channel(ch)
                problem = problem or unknown_channels(np.asarray(w.run_channels, dtype=np.int64))
                if not problem:
                    used.append((entry_no, w))
                    chunk_no += 1
            elif isinstance(record, Message):
                problem = unknown_channels(np.array([record.channel_id]))
                if not problem:
                    loose.append((entry_no, record))
            elif isinstance(record, Metadata):
                out.metadata.append((record.name, dict(record.metadata)))
            elif isinstance(record, Attachment):
                out.attachments.append(record)
            elif isinstance(record, DataEnd):
                pass
            elif isinstance(record, Header):
                out.header_library = record.library
            if problem:
                problem = f"{problem} (before byte {pos})"
                break
        _check_format(path, out, channels)
        out.messages = _messages_by_topic(data, used, loose, {cid: ch.topic for cid, ch in channels.items()})
        if not problem and not scan.complete:
            problem = scan.reason or "file ends without a footer"
        if not problem:
            problem = _check_summary(f, out)
        out.complete = not problem
        out.problem = problem
    if problem and not allow_truncated:
        if _is_truncation(problem):
            raise IsotonicError(f"{path}: truncated, the writer did not finish it ({problem}); {_recover_hint(path)}")
        raise IsotonicError(f"{path}: damaged ({problem}); {_recover_hint(path)}")
    return out


def _read_indexed(f, path: Path) -> Optional[FileContents]:
    """A complete file read through its summary (``mcap``'s reader): schemas and channels from
    the summary, each chunk located by its chunk index, metadata and attachments by their
    indexes. None when the file is not one that reads this way (no summary or footer, a summary
    CRC that fails, messages outside chunks, a chunk that fails its CRC, counts that disagree):
    the record-by-record scan then reads it and says what is wrong."""
    try:
        _check_summary_crc(f)
        f.seek(0)
        reader = make_reader(f)
        summary = reader.get_summary()
        if summary is None or summary.statistics is None:
            return None
        indexes = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
        if sum(summary.statistics.channel_message_counts.values()) != summary.statistics.message_count:
            return None
        # The file in one read; each chunk's header unpacked where its index says it is (the
        # layout of mcap's Chunk record), its compressed bytes a view of the file's.
        f.seek(0)
        whole = memoryview(f.read())
        chunks = []
        for ci in indexes:
            at, length = ci.chunk_start_offset, ci.chunk_length
            if at + length > len(whole) or length < _CHUNK_HEAD.size + 8 or whole[at] != 0x06:
                return None
            _, body, t0, t1, usize, crc, clen = _CHUNK_HEAD.unpack_from(whole, at)
            c_at = at + _CHUNK_HEAD.size
            if c_at + clen + 8 > at + length:
                return None
            (dlen,) = _U64.unpack_from(whole, c_at + clen)
            d_at = c_at + clen + 8
            if body != length - 9 or d_at + dlen != at + length:
                return None
            chunks.append(Chunk(compression=bytes(whole[c_at : c_at + clen]).decode(), data=whole[d_at : d_at + dlen],
                                message_start_time=t0, message_end_time=t1, uncompressed_crc=crc, uncompressed_size=usize))
        data, walks, failed, _error = _decompress_and_walk(chunks, walk=False)
        if failed != len(chunks):
            return None
        bounds = np.concatenate(([0], np.cumsum([c.uncompressed_size for c in chunks]))).tolist()
        records = _index_messages(whole, indexes, bounds, data)
        if records is None:  # not accounted for by the message indexes: walk the chunks
            walks, failed, _error = _walk_chunks(data, bounds, failed, _error)
            if failed != len(chunks):
                return None
        out = FileContents(path=path, complete=True, problem="")
        out.header_library = reader.get_header().library
        channels = dict(summary.channels)
        for w in walks:
            for ch in w.channels:
                channels.setdefault(ch.id, ch)
        for ch in channels.values():
            out.encodings.setdefault(ch.topic, ch.message_encoding)
        out.metadata = [(m.name, dict(m.metadata)) for m in reader.iter_metadata()]
        out.attachments = list(reader.iter_attachments())
        _check_format(path, out, channels)
        used = list(enumerate(walks))
        out.messages = _messages_by_topic(data, used, [], {cid: ch.topic for cid, ch in channels.items()}, records)
        held = sum(len(m) for m in out.messages.values())
        if held != summary.statistics.message_count:
            return None  # messages outside chunks, or an index that misses chunks
        return out
    except IsotonicError:
        raise
    except Exception:
        return None


_CHUNK_HEAD = struct.Struct("<BQQQQII")  # opcode, record length, start, end, uncompressed size, CRC, compression length
_INDEX_HEAD = struct.Struct("<BQHI")  # MessageIndex: opcode, record length, channel id, entries' byte length
_U64 = struct.Struct("<Q")


def _check_format(path: Path, out: FileContents, channels: dict[int, Channel]) -> None:
    """Refuse a file of another recording format version, naming it."""
    ours = [ch for ch in channels.values() if ch.topic in BY_TOPIC]
    recording = dict(out.metadata).get("recording", {})
    version = recording.get("format_version")
    if any(ch.message_encoding == "json" for ch in ours) or (recording and version is None and ours):
        raise IsotonicError(
            f"{path}: recorded in isotonic recording format 1 (JSON messages, written by isotonic before format "
            f"2); this version reads formats {' and '.join(map(str, READABLE_FORMAT_VERSIONS))} (protobuf). Record the session again with "
            "`isotonic run` / `isotonic cohort`, or read it with the isotonic release that wrote it"
        )
    if version is not None:
        try:
            v = int(version)
        except ValueError:
            v = -1
        if v not in READABLE_FORMAT_VERSIONS:
            raise IsotonicError(
                f"{path}: recording format version {version!r}; this version of isotonic reads formats "
                f"{', '.join(map(str, READABLE_FORMAT_VERSIONS))}"
            )


def _decompress_and_walk(chunks: list[Chunk], *, walk: bool = True) -> tuple[np.ndarray, list[ChunkRecords], int, str]:
    """Decompress chunks back to back into one buffer and find their records, up to the first
    that fails.

    Returns (buffer, the records of each chunk read, the index of the failed chunk (C if none),
    why it failed). A chunk read is emptied of its compressed data, so that a long recording is
    not held in memory twice. ``walk=False``: decompress only (the records list stays empty).
    """
    sizes = np.array([c.uncompressed_size if c.uncompressed_size <= MAX_CHUNK_BYTES else 0 for c in chunks], dtype=np.int64)
    bounds = np.concatenate(([0], np.cumsum(sizes))).tolist()
    data = np.empty(bounds[-1], dtype=np.uint8)
    view = memoryview(data)
    failed, error = len(chunks), ""
    for c, chunk in enumerate(chunks):
        try:
            decompress_chunk_into(chunk, view[bounds[c] : bounds[c + 1]])
        except ValueError as exc:
            failed, error = c, str(exc)
            break
        chunk.data = b""  # the scan's copy of the compressed bytes is not needed again
    walks: list[ChunkRecords] = []
    if walk:
        walks, failed, error = _walk_chunks(data, bounds, failed, error)
    return data, walks, failed, error


def _walk_chunks(data: np.ndarray, bounds: list[int], failed: int, error: str) -> tuple[list[ChunkRecords], int, str]:
    """The records of the decompressed chunks before ``failed``, up to the first that is damaged."""
    walks: list[ChunkRecords] = []
    for c in range(failed):
        w = ChunkRecords()
        problem = walk_chunk(data, bounds[c], bounds[c + 1], w)
        if problem:
            return walks, c, problem
        walks.append(w)
    return walks, failed, error


def _gather_le(data: np.ndarray, at: np.ndarray, nbytes: int) -> np.ndarray:
    """The little-endian unsigned integers of ``nbytes`` bytes at offsets ``at`` of ``data`` (each
    within it): rows of a sliding window over the bytes, so the index is one entry per value."""
    window = np.lib.stride_tricks.as_strided(data, shape=(data.size - nbytes + 1, nbytes), strides=(data.strides[0], data.strides[0]), writeable=False)
    return np.ascontiguousarray(window[at]).view({1: "u1", 2: "<u2", 4: "<u4", 8: "<u8"}[nbytes]).ravel().astype(np.int64)


def _index_messages(whole: memoryview, indexes: list, bounds: list[int], data: np.ndarray):
    """Every message record of the decompressed chunks found through the chunks' MessageIndex
    records (the file's own index of them, read with numpy for all chunks at once) instead of a
    walk over the records: (record start, record size, channel id, log time), each (N,), in file
    order.

    None when the index does not account for the chunks exactly (a chunk holding other records
    than messages, an entry that does not point at a message record of its channel and log time,
    records that do not tile the chunks): the walk then finds the records.
    """
    total = bounds[-1]
    at = np.fromiter((v for ci in indexes for v in ci.message_index_offsets.values()), dtype=np.int64)
    if not at.size:
        return None if total else (np.zeros(0, dtype=np.int64),) * 4
    per_chunk = np.fromiter((len(ci.message_index_offsets) for ci in indexes), dtype=np.int64, count=len(indexes))
    base = np.repeat(np.asarray(bounds[:-1], dtype=np.int64), per_chunk)  # each index's chunk's place in `data`
    file = np.frombuffer(whole, dtype=np.uint8)
    # MessageIndex: opcode 0x07, record length (u64), channel id (u16), entries' byte length (u32),
    # then (log time u64, offset u64) entries.
    if int(at.min()) < 0 or int(at.max()) + 15 > file.size or not bool(np.all(file[at] == 0x07)):
        return None
    length = _gather_le(file, at + 1, 8)
    cid = _gather_le(file, at + 9, 2)
    nbytes = _gather_le(file, at + 11, 4)
    if bool(np.any(nbytes % 16)) or not bool(np.all(length == 6 + nbytes)) or int((at + 15 + nbytes).max()) > file.size:
        return None
    counts = nbytes // 16
    # The entries of every index joined (a slice each: cheaper than gathering them value by value).
    begin = at + 15
    entries = np.frombuffer(b"".join([whole[a:b] for a, b in zip(begin.tolist(), (begin + nbytes).tolist())]), dtype="<u8").reshape(-1, 2)
    times = entries[:, 0].astype(np.int64)
    starts = entries[:, 1].astype(np.int64) + np.repeat(base, counts)
    channel = np.repeat(cid, counts)
    if starts.size > 1 and not bool(np.all(starts[1:] > starts[:-1])):
        order = np.argsort(starts, kind="stable")
        starts, times, channel = starts[order], times[order], channel[order]
    if starts[0] != 0 or starts[-1] + 9 + 22 > total:
        return None
    if not bool(np.all(data[starts] == 0x05)):
        return None
    sizes = 9 + _gather_le(data, starts + 1, 8)
    ends = starts + sizes
    # The records tile the chunks (so nothing else hides in them), each the message of its
    # index entry: channel and log time.
    if ends[-1] != total or not bool(np.all(ends[:-1] == starts[1:])) or bool(np.any(sizes < 9 + 22)):
        return None
    if not bool(np.all(_gather_le(data, starts + 9, 2) == channel)) or not bool(np.all(_gather_le(data, starts + 15, 8) == times)):
        return None
    return starts, sizes, channel, times


def _messages_by_topic(data: np.ndarray, used: list[tuple[int, ChunkRecords]], loose: list[tuple[int, Message]], topic_of: dict[int, str],
                       records: Optional[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = None) -> dict[str, TopicMessages]:
    """Group the messages read (those of the chunks used, and the loose ones) by topic, each topic
    in file order; several channels may share a topic. ``records``: the chunks' message records
    already found (:func:`_index_messages`), instead of the walks in ``used``."""
    out = {topic: TopicMessages.empty() for topic in topic_of.values()}
    merged = ChunkRecords()
    per_chunk = []
    for _, w in used:
        per_chunk.append(sum(w.run_counts))
        merged.run_starts.extend(w.run_starts)
        merged.run_sizes.extend(w.run_sizes)
        merged.run_counts.extend(w.run_counts)
        merged.run_channels.extend(w.run_channels)
    starts, sizes, cids, times = merged.messages(data) if records is None else records
    starts = starts + HEADER_SIZE
    sizes = sizes - HEADER_SIZE
    if loose:
        # Messages outside chunks (other writers): their payloads after the chunks' in the buffer,
        # and an order key (the record's place in the file) to merge them into file order.
        bodies = [bytes(msg.data) for _, msg in loose]
        lengths = np.array([len(b) for b in bodies], dtype=np.int64)
        loose_starts = data.size + np.cumsum(lengths) - lengths
        data = np.concatenate([data, np.frombuffer(b"".join(bodies), dtype=np.uint8)])
        # Chunked messages keep their order; a loose one goes after the chunks before it.
        chunk_entry = np.repeat(np.array([e for e, _ in used], dtype=np.int64), np.array(per_chunk, dtype=np.int64))
        key = np.concatenate([chunk_entry, np.array([e for e, _ in loose], dtype=np.int64)])
        order = np.argsort(key, kind="stable")
        cids = np.concatenate([cids, [msg.channel_id for _, msg in loose]])[order]
        times = np.concatenate([times, [msg.log_time for _, msg in loose]])[order]
        starts = np.concatenate([starts, loose_starts])[order]
        sizes = np.concatenate([sizes, lengths])[order]
    if not cids.size:
        return out
    topics = sorted(set(topic_of.values()))
    code = np.zeros(1 << 16, dtype=np.uint16)
    for cid, topic in topic_of.items():
        code[cid] = topics.index(topic)
    by = code[cids]
    order = np.argsort(by, kind="stable")  # keeps file order within a topic
    bounds = np.searchsorted(by[order], np.arange(len(topics) + 1))
    for k, topic in enumerate(topics):
        sel = order[bounds[k] : bounds[k + 1]]
        if sel.size:
            out[topic] = TopicMessages(times[sel], data, starts[sel], sizes[sel])
    return out


def _check_summary(f, out: FileContents) -> str:
    # The summary is what indexed readers (Foxglove) use: it must be intact and agree with the
    # data section (its message counts). mcap's reader parses it.
    try:
        _check_summary_crc(f)
        f.seek(0)
        summary = make_reader(f).get_summary()
    except Exception as exc:
        return f"unreadable summary ({exc})"
    if summary is None:
        return "the file has no summary section"
    if summary.statistics is not None:
        by_topic: dict[str, int] = {}
        for cid, n in summary.statistics.channel_message_counts.items():
            if cid in summary.channels:  # several channels may share a topic
                topic = summary.channels[cid].topic
                by_topic[topic] = by_topic.get(topic, 0) + n
        for topic, n in by_topic.items():
            held = len(out.messages.get(topic, TopicMessages.empty()))
            if held != n:
                return f"summary counts {n} messages on {topic}, the data section holds {held}"
    return ""


def _check_summary_crc(f) -> None:
    """The footer's summary CRC (mcap's reader parses the summary but does not check it)."""
    import zlib

    from mcap.data_stream import ReadDataStream
    from mcap.records import Footer

    f.seek(0, 2)
    size = f.tell()
    footer_len = 1 + 8 + 8 + 8 + 4
    if size < 2 * len(MAGIC) + footer_len:
        raise ValueError("no footer")
    f.seek(size - len(MAGIC) - footer_len)
    raw = f.read(footer_len)
    if raw[0] != 0x02:
        raise ValueError("no footer")
    footer = Footer.read(ReadDataStream(io.BytesIO(raw[9:])))
    if footer.summary_start == 0 or footer.summary_crc == 0:
        return
    if not len(MAGIC) <= footer.summary_start <= size - len(MAGIC) - footer_len:
        raise ValueError("summary start out of range")
    f.seek(footer.summary_start)
    summary = f.read(size - len(MAGIC) - footer_len - footer.summary_start)
    if zlib.crc32(raw[:-4], zlib.crc32(summary)) != footer.summary_crc:
        raise ValueError("summary CRC mismatch")


def _decode_metadata(values: dict[str, str]) -> dict[str, Any]:
    # Values were stored as strings, non-strings JSON-encoded; a string that is itself valid JSON
    # ("3", "[1, 2]") therefore reads back decoded.
    out: dict[str, Any] = {}
    for k, v in values.items():
        try:
            out[k] = json.loads(v)
        except (json.JSONDecodeError, TypeError):
            out[k] = v
    return out


def _resolve(path: Path, all_segments: bool) -> list[Path]:
    if path.is_dir():
        if any(layout.parse_segment_name(p) for p in path.iterdir()):
            return layout.session_segments(path)
        refs = layout.discover_sessions(path)
        if len(refs) == 1:
            return list(refs[0].segments)
        if not refs:
            singles = sorted(path.glob("*.mcap"))
            if len(singles) == 1:
                return singles
            raise IsotonicError(f"no session recording in {path}")
        raise IsotonicError(f"{path} holds {len(refs)} sessions; give one session folder (e.g. {refs[0].folder})")
    if not path.exists():
        raise IsotonicError(f"{path}: no such file or folder")
    name = layout.parse_segment_name(path)
    if all_segments and name is not None:
        segs = layout.session_segments(path.parent)
        if path.resolve() in [s.resolve() for s in segs]:
            return segs
    return [path]


_BLOCK_KINDS = ("practice", "mvc", "set", "rest")


class Session:
    """A recorded session (all its segments), decoded on demand.

    Attributes
    ----------
    path : Path
        What was given to ``read_session``.
    files : list of FileContents
        One per segment, in segment order.
    metadata : dict of str -> dict
        Metadata records by name, values JSON-decoded; a later segment's keys update an earlier
        one's.
    attachments : dict of str -> bytes
    message_counts : dict of str -> int
        Messages per topic over all segments.
    complete : bool
        A ``session_end`` event is present and every file has a valid summary and footer.
    problems : list of str
        Why a file is not complete (empty when all are).
    subject : str or None
        ``sub-NN`` from the ``session`` metadata, else from the file name.
    duration_s : float
        Last minus first message log time, s.

    Channel tables (pandas DataFrames, columns as in docs/recording.md plus ``log_time_ns``; rows
    in log-time order within each segment, segments in order): ``device``, ``envelope``,
    ``events``, ``ground_truth``, ``log`` (``t_s`` derived from the log time, ``timestamp``
    dropped). Raw EMG: ``emg_t_s`` and ``emg_V`` (shape (M,), s and V), ``emg_fs_hz``.
    """

    def __init__(self, path: Path, files: list[FileContents]) -> None:
        self.path = path
        self.files = files
        self.metadata: dict[str, dict[str, Any]] = {}
        self.attachments: dict[str, bytes] = {}
        for fc in files:
            for name, values in fc.metadata:
                self.metadata.setdefault(name, {}).update(_decode_metadata(values))
            for a in fc.attachments:
                self.attachments[a.name] = bytes(a.data)
        self.problems = [f"{fc.path.name}: {fc.problem}" for fc in files if fc.problem and not fc.superseded]
        self._epochs = []
        for fc in files:
            rec = dict(fc.metadata).get("recording", {})
            try:
                self._epochs.append(int(rec.get("epoch_ns", 0)))
            except ValueError:
                self._epochs.append(0)

    # -- summary -----------------------------------------------------------------------------
    @cached_property
    def message_counts(self) -> dict[str, int]:
        """Messages per topic that the session keeps (segments joined)."""
        counts: dict[str, int] = {}
        for k, fc in enumerate(self.files):
            for topic, msgs in fc.messages.items():
                spec = BY_TOPIC.get(topic)
                n = len(self._file_order(k, spec)[0]) if spec is not None and self._cuts[k] is not None else len(msgs)
                if n:
                    counts[topic] = counts.get(topic, 0) + n
        return counts

    @cached_property
    def duration_s(self) -> float:
        lo, hi = None, None
        for fc in self.files:
            for msgs in fc.messages.values():
                if len(msgs):
                    a, b = int(msgs.log_time_ns.min()), int(msgs.log_time_ns.max())
                    lo = a if lo is None else min(lo, a)
                    hi = b if hi is None else max(hi, b)
        return 0.0 if lo is None else (hi - lo) / 1e9

    @cached_property
    def subject(self) -> Optional[str]:
        sub = self.metadata.get("session", {}).get("subject")
        if isinstance(sub, str) and sub:
            return sub
        for fc in self.files:
            name = layout.parse_segment_name(fc.path)
            if name is not None:
                return name.subject
        return None

    @cached_property
    def complete(self) -> bool:
        if self.problems:
            return False
        ev = self.events
        return bool((ev["kind"] == "session_end").any()) if len(ev) else False

    # -- channels ------------------------------------------------------------------------------
    def _file_order(self, k: int, spec: ChannelSpec) -> tuple[TopicMessages, np.ndarray]:
        """Segment k's messages of a channel that the session keeps, in log-time order, and
        their session times (s)."""
        fc = self.files[k]
        msgs = fc.messages.get(spec.topic)
        if msgs is None or not len(msgs):
            return TopicMessages.empty(), np.zeros(0)
        enc = fc.encodings.get(spec.topic, MESSAGE_ENCODING)
        if enc != MESSAGE_ENCODING:
            raise IsotonicError(f"{fc.path}: topic {spec.topic} is encoded as {enc!r}, expected {MESSAGE_ENCODING!r}")
        # A message written late (an event) is presented in log-time order.
        msgs = msgs.take(msgs.log_time_order())
        t = (msgs.log_time_ns - self._epochs[k]) / 1e9
        cut = self._cuts[k]
        if cut is None:
            return msgs, t
        keep = t < cut
        if spec.key == LOG.key:
            keep[:] = True  # what was said stays, also about the dropped stretch
        elif spec.key == EVENT.key:
            kinds = decode_columns(EVENT, msgs, ["kind"])["kind"]
            # A block's end shares its time with the next block's start: it stays.
            ends = np.array([k.endswith("_end") for k in kinds.tolist()], dtype=bool)
            keep |= (kinds == "fault") | ((t == cut) & ends)
        return msgs.take(keep), t[keep]

    @cached_property
    def _cuts(self) -> list[Optional[float]]:
        """Per segment, the session time from which its messages are superseded by a later
        segment (None: nothing is): the start of the block it was interrupted in (a start event
        without its end), or the first message of any later segment if that is earlier."""
        n = len(self.files)
        starts: list[Optional[float]] = []
        for k, fc in enumerate(self.files):
            firsts = [int(m.log_time_ns.min()) for m in fc.messages.values() if len(m)]
            starts.append((min(firsts) - self._epochs[k]) / 1e9 if firsts else None)
        cuts: list[Optional[float]] = []
        for k in range(n):
            if k == n - 1:
                cuts.append(None)
                continue
            later = [t for t in starts[k + 1 :] if t is not None]
            cut = min(later) if later else None
            block = self._interrupted_block_start(k)
            if block is not None:
                cut = block if cut is None else min(cut, block)
            cuts.append(cut)
        return cuts

    def _interrupted_block_start(self, k: int) -> Optional[float]:
        fc = self.files[k]
        msgs = fc.messages.get(EVENT.topic)
        if msgs is None or not len(msgs):
            return None
        msgs = msgs.take(msgs.log_time_order())
        cols = decode_columns(EVENT, msgs, ["kind", "set_label"])
        t = (msgs.log_time_ns - self._epochs[k]) / 1e9
        open_at: Optional[float] = None
        open_key: Optional[tuple[str, str]] = None
        for kind, label, t_s in zip(cols["kind"].tolist(), cols["set_label"].tolist(), t.tolist()):
            name, _, edge = kind.rpartition("_")
            if name not in _BLOCK_KINDS:
                continue
            if edge == "start":
                open_at, open_key = t_s, (name, label if name == "set" else "")
            elif edge == "end" and open_key == (name, label if name == "set" else ""):
                open_at, open_key = None, None
        return open_at

    def messages(self, spec: ChannelSpec) -> tuple[TopicMessages, np.ndarray]:
        """The messages of a channel that the session keeps, per segment in log-time order,
        segments in order; and the session time (s) of each, shape (N,). Decode per segment
        (``decode_columns`` on ``self._file_order``); this joins them for inspection."""
        parts = [self._file_order(k, spec) for k in range(len(self.files))]
        parts = [(m, t) for m, t in parts if len(m)]
        if not parts:
            return TopicMessages.empty(), np.zeros(0)
        if len(parts) == 1:
            return parts[0]
        lt = np.concatenate([m.log_time_ns for m, _ in parts])
        t = np.concatenate([t for _, t in parts])
        datas = [m.data for m, _ in parts]
        base = np.cumsum([0] + [d.size for d in datas[:-1]])
        starts = np.concatenate([m.starts + b0 for (m, _), b0 in zip(parts, base)])
        sizes = np.concatenate([m.sizes for m, _ in parts])
        return TopicMessages(lt, np.concatenate(datas), starts, sizes), t

    def decode(self, key: str, columns: Optional[Sequence[str]] = None) -> pd.DataFrame:
        """A channel's table, optionally with only some of its columns (faster: the other keys are
        skipped, not decoded).

        Parameters
        ----------
        key : str
            Channel key or topic (not ``emg``: see ``emg_t_s`` / ``emg_V``).
        columns : sequence of str, optional
            Field names to decode, default all; the table keeps the channel's field order and
            adds ``log_time_ns`` (and ``t_s`` for ``log``).

        Raises
        ------
        KeyError
            Unknown channel or field.
        IsotonicError
            An undecodable payload.
        """
        spec = BY_KEY.get(key) or BY_TOPIC.get(key)
        if spec is None or spec is EMG_BLOCK:
            raise KeyError(f"no table channel {key!r}; EMG is in emg_t_s / emg_V")
        if columns is not None:
            unknown = set(columns) - set(spec.field_names)
            if unknown:
                raise KeyError(f"{spec.topic} has no field(s) {sorted(unknown)}; it has {list(spec.field_names)}")
            spec = replace(spec, fields=tuple(f for f in spec.fields if f.name in columns))
        return self._table(spec)

    def _table(self, spec: ChannelSpec) -> pd.DataFrame:
        # `spec` may be a channel narrowed to some columns: decode with the channel's full layout.
        full = BY_KEY[spec.key]
        cols: dict[str, list] = {f.name: [] for f in spec.fields}
        lts, ts = [], []
        for k in range(len(self.files)):
            msgs, t = self._file_order(k, spec)
            try:
                part = decode_columns(full, msgs, spec.field_names)
            except ValueError as exc:
                raise IsotonicError(f"{self.files[k].path}: {exc}") from None
            for name, values in part.items():
                cols[name].append(values)
            lts.append(msgs.log_time_ns)
            ts.append(t)
        lt = np.concatenate(lts) if lts else np.zeros(0, dtype=np.int64)
        t = np.concatenate(ts) if ts else np.zeros(0)
        joined = {name: np.concatenate(v) if v else np.zeros(0) for name, v in cols.items()}
        order = None
        if not spec.continuous and t.size > 1 and np.any(np.diff(t) < 0):
            order = np.argsort(t, kind="stable")  # a kept fault among a later segment's events
        df = pd.DataFrame(joined)
        if spec.key == LOG.key:
            df.insert(0, "t_s", t)
        df["log_time_ns"] = lt
        if order is not None:
            df = df.iloc[order].reset_index(drop=True)
        return df

    def channel(self, key: str) -> pd.DataFrame:
        """The table of a channel by key (``device``, ``envelope``, ``events``, ``ground_truth``,
        ``log``) or topic."""
        spec = BY_KEY.get(key) or BY_TOPIC.get(key)
        if spec is None or spec is EMG_BLOCK:
            raise KeyError(f"no table channel {key!r}; EMG is in emg_t_s / emg_V")
        return getattr(self, spec.key)

    @cached_property
    def device(self) -> pd.DataFrame:
        return self._table(BY_KEY["device"])

    @cached_property
    def envelope(self) -> pd.DataFrame:
        """The online envelope (``t_s``, ``envelope_V``, ``log_time_ns``): ``/device/state``'s
        ``emg_envelope_V`` (format 3), or the ``/emg/envelope`` channel of a format 2 segment."""
        spec = BY_KEY["envelope"]
        parts = []
        for k, fc in enumerate(self.files):
            own = fc.messages.get(spec.topic)
            try:
                if own is not None and len(own):
                    msgs, _ = self._file_order(k, spec)
                    cols = decode_columns(spec, msgs, spec.field_names)
                else:
                    msgs, _ = self._file_order(k, DEVICE_STATE)
                    dev = decode_columns(DEVICE_STATE, msgs, ["t_s", "emg_envelope_V"])
                    cols = {"t_s": dev["t_s"], "envelope_V": dev["emg_envelope_V"]}
            except ValueError as exc:
                raise IsotonicError(f"{fc.path}: {exc}") from None
            parts.append((cols, msgs.log_time_ns))
        return pd.DataFrame({
            "t_s": np.concatenate([c["t_s"] for c, _ in parts]) if parts else np.zeros(0),
            "envelope_V": np.concatenate([c["envelope_V"] for c, _ in parts]) if parts else np.zeros(0),
            "log_time_ns": np.concatenate([lt for _, lt in parts]) if parts else np.zeros(0, dtype=np.int64),
        })

    @cached_property
    def events(self) -> pd.DataFrame:
        return self._table(EVENT)

    @cached_property
    def ground_truth(self) -> pd.DataFrame:
        return self._table(BY_KEY["ground_truth"])

    @cached_property
    def adapt_profile(self) -> pd.DataFrame:
        """``/adapt/profile``: the force profile of each adaptive repetition (empty without --adapt)."""
        return self._table(BY_KEY["adapt"])

    @property
    def adapt(self) -> pd.DataFrame:
        """The same as :attr:`adapt_profile` (the channel's key, for :meth:`channel`)."""
        return self.adapt_profile

    @cached_property
    def log(self) -> pd.DataFrame:
        return self._table(LOG)

    @cached_property
    def _emg(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        parts = []
        for k in range(len(self.files)):
            msgs, _ = self._file_order(k, EMG_BLOCK)
            try:
                part = decode_emg(msgs)
            except ValueError as exc:
                raise IsotonicError(f"{self.files[k].path}: {exc}") from None
            cut = self._cuts[k]
            if cut is not None and part[0].size:
                # An EMG block that began before the cut may run past it: its samples from the cut
                # on belong to the interrupted block, which a later segment recorded again.
                t, v, fs, lengths = part
                keep = t < cut - 0.5 / fs.max()
                if not keep.all():
                    block = np.repeat(np.arange(lengths.size), lengths)
                    kept = np.bincount(block[keep], minlength=lengths.size)
                    part = (t[keep], v[keep], fs[kept > 0], kept[kept > 0])
            parts.append(part)
        if not parts:
            return decode_emg(TopicMessages.empty())
        if len(parts) == 1:
            return parts[0]  # one segment: no copy of its samples
        return tuple(np.concatenate(x) for x in zip(*parts))  # type: ignore[return-value]

    @property
    def emg_t_s(self) -> np.ndarray:
        """Time of every raw EMG sample, s, shape (M,)."""
        return self._emg[0]

    @property
    def emg_V(self) -> np.ndarray:
        """Raw EMG samples, V, shape (M,)."""
        return self._emg[1]

    @property
    def emg_block_lengths(self) -> np.ndarray:
        """Samples per ``/emg/raw`` message, shape (K,)."""
        return self._emg[3]

    @cached_property
    def emg_fs_hz(self) -> float:
        """EMG sampling rate, Hz (NaN without EMG).

        Raises
        ------
        IsotonicError
            If the blocks disagree on the rate.
        """
        fs = self._emg[2]
        if fs.size == 0:
            return float("nan")
        if not np.all(fs == fs[0]):
            raise IsotonicError(f"{self.path}: EMG blocks at several sampling rates {sorted(set(fs.tolist()))}")
        return float(fs[0])

    def info(self) -> dict[str, Any]:
        """The ``isotonic sessions info --json`` object."""
        return {
            "path": str(self.path),
            "subject": self.subject,
            "complete": self.complete,
            "duration_s": self.duration_s,
            "channels": dict(sorted(self.message_counts.items())),
            "files": [
                {"path": str(fc.path), "complete": fc.complete, "problem": fc.problem, "size_bytes": fc.path.stat().st_size}
                for fc in self.files
            ],
            "format_version": self.metadata.get("recording", {}).get("format_version"),
            "metadata": sorted(self.metadata),
            "attachments": sorted(self.attachments),
        }


def read_session(path: str | Path, *, allow_truncated: bool = False, all_segments: bool = True) -> Session:
    """Read a session: a session folder, or one ``.mcap`` file.

    Parameters
    ----------
    path : str or Path
        A session folder (``DIR/sub-NN/ses-NN``; a folder above it holding exactly one session
        also works) or an ``.mcap`` file. A file named like a segment brings in the other segments
        of its session (unless ``all_segments=False``).
    allow_truncated : bool
        Read what is readable from truncated or damaged files instead of raising.

    Returns
    -------
    Session

    Raises
    ------
    IsotonicError
        Missing path, not an MCAP file, missing segment, or (without ``allow_truncated``) a
        truncated or damaged file; the message says what to run.
    """
    path = Path(path)
    paths = _resolve(path, all_segments)
    files = []
    for k, p in enumerate(paths):
        superseded = k < len(paths) - 1
        fc = read_file(p, allow_truncated=allow_truncated or superseded)
        if superseded and fc.problem and not allow_truncated:
            if _is_truncation(fc.problem):
                # The writer died and the session was resumed in a later segment: the loss is
                # known and the later segment starts again at the interrupted block.
                fc.superseded = True
            else:
                raise IsotonicError(f"{p}: damaged ({fc.problem}); {_recover_hint(p)}")
        files.append(fc)
    return Session(path, files)


def _is_truncation(problem: str) -> bool:
    return "without a footer" in problem or "ends inside" in problem


__all__ = ["FileContents", "Session", "read_file", "read_session"]
