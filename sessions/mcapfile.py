"""The MCAP container at the speed a session needs: write whole chunks of records at once, walk
chunks back with numpy, and scan a possibly damaged file record by record.

``mcap.writer.Writer`` adds one message per Python call (~5 us each; ``bench/cohort.py`` measures it
against this module). Here a chunk is bytes the caller already packed (``sessions.codec`` builds a
channel's records as one numpy array) and its MessageIndex records are packed the same way. Every
other record (and the summary section, laid out as ``Writer.finish`` lays it out) goes through the
``mcap`` package's own record classes, and tests read the files back with ``mcap``'s reader, so the
format is ``mcap``'s, not a re-implementation of its spec from memory.

The layout written is: magic, Header, then per chunk ``[Schema/Channel records of channels first
used in it] Chunk MessageIndex...``, interleaved with Metadata and Attachment records, then DataEnd
(with the data-section CRC), the summary and the Footer. Schemas and channels sit outside chunks so
that a stream reader meets them before the first message that needs them, also in a file that was
cut off.
"""

from __future__ import annotations

import io
import struct
import threading
import zlib
from dataclasses import dataclass, field
from typing import IO, Iterator, Optional

import numpy as np
from mcap.data_stream import ReadDataStream, RecordBuilder
from mcap.exceptions import EndOfFile
from mcap.opcode import Opcode
from mcap.records import (
    Attachment,
    AttachmentIndex,
    Channel,
    Chunk,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    McapRecord,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)
from mcap.stream_reader import StreamReader
from mcap.writer import MCAP0_MAGIC

try:
    import zstandard
except ImportError:  # pragma: no cover - zstandard is a dependency
    zstandard = None
try:
    import lz4.frame as lz4_frame
except ImportError:  # pragma: no cover
    lz4_frame = None

MAGIC = MCAP0_MAGIC

from sessions.codec import HEADER_SIZE as _MSG_HEADER_SIZE, MESSAGE_HEADER  # noqa: E402

_INDEX_ENTRY = np.dtype([("log_time", "<u8"), ("offset", "<u8")])
_CHUNK_HEAD = struct.Struct("<BQQQQII")  # opcode, length, start, end, uncompressed size, CRC, compression length
_INDEX_HEAD = struct.Struct("<BQHI")  # opcode, length, channel id, entries length
_U64 = struct.Struct("<Q")
_MESSAGE_FIXED = 2 + 4 + 8 + 8  # channel id, sequence, log time, publish time
_HEADER_SIZE = 1 + 8
#: A chunk claiming to hold more than this, uncompressed, is treated as corrupt (ours hold ~0.1 MB).
MAX_CHUNK_BYTES = 1 << 30
COMPRESSIONS = ("zstd", "lz4", "none")


def _record_bytes(record: McapRecord) -> bytes:
    rb = RecordBuilder()
    record.write(rb)
    return rb.end()


def _compress(data: bytes, compression: str, compressor) -> tuple[str, bytes]:
    if compression == "zstd":
        return "zstd", compressor.compress(data)
    if compression == "lz4":
        return "lz4", lz4_frame.compress(data)
    return "", data


_DECOMPRESSORS = threading.local()


def _zstd_decompressor():
    # One decompressor per thread: creating one per chunk costs as much as decompressing it, and
    # a ZstdDecompressor must not be used by two threads at once (python-zstandard's docs; sharing
    # one crashed the interpreter when sessions were read from a thread pool).
    d = getattr(_DECOMPRESSORS, "zstd", None)
    if d is None:
        d = _DECOMPRESSORS.zstd = zstandard.ZstdDecompressor()
    return d


def decompress_chunk(chunk: Chunk, *, validate_crc: bool = True) -> bytes:
    """The uncompressed records of a chunk.

    Raises
    ------
    ValueError
        Unknown compression, a size above ``MAX_CHUNK_BYTES``, undecodable data, a size or CRC that
        does not match the chunk header (a chunk cut off by a crash lands here).
    """
    if chunk.uncompressed_size > MAX_CHUNK_BYTES:
        raise ValueError(f"chunk claims {chunk.uncompressed_size} bytes uncompressed")
    out = bytearray(chunk.uncompressed_size)
    decompress_chunk_into(chunk, memoryview(out), validate_crc=validate_crc)
    return bytes(out)


def decompress_chunk_into(chunk: Chunk, out: memoryview, *, validate_crc: bool = True) -> None:
    """Decompress a chunk into ``out``, a writable buffer of exactly ``chunk.uncompressed_size``
    bytes (readers decompress every chunk of a file into one buffer this way, with no copy).

    Raises
    ------
    ValueError
        As :func:`decompress_chunk`.
    """
    size = chunk.uncompressed_size
    if size > MAX_CHUNK_BYTES:
        raise ValueError(f"chunk claims {size} bytes uncompressed")
    if len(out) != size:
        raise ValueError(f"buffer of {len(out)} bytes for a chunk of {size}")
    try:
        if chunk.compression == "zstd":
            if zstandard is None:
                raise ValueError("zstd-compressed chunk but the zstandard package is not installed")
            reader = _zstd_decompressor().stream_reader(chunk.data)
            got = 0
            while got < size:
                n = reader.readinto(out[got:])
                if n == 0:
                    break
                got += n
            if got == size and reader.read(1):
                got = size + 1  # more data than the header says
        else:
            if chunk.compression == "lz4":
                if lz4_frame is None:
                    raise ValueError("lz4-compressed chunk but the lz4 package is not installed")
                data = lz4_frame.decompress(chunk.data)
            elif chunk.compression == "":
                data = chunk.data
            else:
                raise ValueError(f"unknown chunk compression {chunk.compression!r}")
            got = len(data)
            if got == size:
                out[:] = data
    except ValueError:
        raise
    except Exception as exc:  # zstandard.ZstdError, lz4 RuntimeError: a damaged chunk
        raise ValueError(f"chunk does not decompress ({exc})") from None
    if got < size:
        raise ValueError(f"chunk holds {got} bytes, header says {size}")
    if got > size:
        raise ValueError(f"chunk holds more than the {size} bytes its header says")
    if validate_crc and chunk.uncompressed_crc != 0 and zlib.crc32(out) != chunk.uncompressed_crc:
        raise ValueError("chunk CRC mismatch")


@dataclass
class ChunkRecords:
    """The records of one or more decompressed chunks, found by :func:`walk_chunk`.

    Message records come as *runs*: consecutive records of one channel and one size (in our files
    a channel's messages in a chunk are one run). Arrays of shape (R,) over the runs.
    """

    run_starts: list = field(default_factory=list)  # byte offset of the run's first record
    run_sizes: list = field(default_factory=list)  # bytes per record (header included)
    run_counts: list = field(default_factory=list)
    run_channels: list = field(default_factory=list)
    schemas: list = field(default_factory=list)  # Schema records inside chunks
    channels: list = field(default_factory=list)  # Channel records inside chunks

    def messages(self, data: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Every message record: (record start, record size, channel id, log time), each (N,),
        in file order."""
        counts = np.asarray(self.run_counts, dtype=np.int64)
        if counts.size == 0:
            z = np.zeros(0, dtype=np.int64)
            return z, z, z, z
        sizes = np.asarray(self.run_sizes, dtype=np.int64)
        first = np.concatenate(([0], np.cumsum(counts)[:-1]))
        within = np.arange(int(counts.sum())) - np.repeat(first, counts)
        rec_sizes = np.repeat(sizes, counts)
        starts = np.repeat(np.asarray(self.run_starts, dtype=np.int64), counts) + within * rec_sizes
        cids = np.repeat(np.asarray(self.run_channels, dtype=np.int64), counts)
        # Log times: one strided view per run (opcode 1, length 8, channel 2, sequence 4 bytes in).
        runs = zip(self.run_starts, self.run_sizes, self.run_counts)
        log_times = np.concatenate([np.ndarray((c,), "<u8", buffer=data, offset=s + 15, strides=(z,)) for s, z, c in runs]).astype(np.int64)
        return starts, rec_sizes, cids, log_times


def walk_chunk(data: np.ndarray, start: int, stop: int, out: ChunkRecords) -> str:
    """Find the records of ``data[start:stop]`` (one decompressed chunk) and append them to ``out``.

    A run of same-size records of one channel is checked as one strided numpy view, so the walk
    costs a few numpy calls per channel and chunk, not a Python step per message.

    Returns
    -------
    str
        Why the chunk is damaged ("" if it is not); records before the damage are kept in ``out``
        only when the chunk is intact.
    """
    pos = start
    runs: list[tuple[int, int, int, int]] = []
    others: list[tuple[int, int, int]] = []
    buf = data
    while pos < stop:
        if pos + _HEADER_SIZE > stop:
            return "chunk ends inside a record header"
        opcode = int(buf[pos])
        length = int(buf[pos + 1 : pos + 9].view("<u8")[0])
        end = pos + _HEADER_SIZE + length
        if end > stop:
            return "chunk record runs past the end of the chunk"
        if opcode != _OP_MESSAGE:
            others.append((opcode, pos + _HEADER_SIZE, end))
            pos = end
            continue
        if length < _MESSAGE_FIXED:
            return "message record shorter than its header"
        size = _HEADER_SIZE + length
        cid = int(buf[pos + 9 : pos + 11].view("<u2")[0])
        # The rest of the chunk as records of this size, checked at once; the run ends at the
        # first that is not one (in our files: where the next channel starts).
        avail = (stop - pos) // size
        count = 1
        if avail > 1:
            view = np.ndarray((avail - 1,), dtype=_RUN_HEAD, buffer=buf, offset=pos + size, strides=(size,))
            ok = (view["opcode"] == _OP_MESSAGE) & (view["length"] == length) & (view["channel_id"] == cid)
            count += int(ok.size if ok.all() else np.argmin(ok))
        runs.append((pos, size, count, cid))
        pos += count * size
    for opcode, a, b in others:
        body = buf[a:b].tobytes()
        try:
            if opcode == Opcode.SCHEMA:
                out.schemas.append(Schema.read(ReadDataStream(io.BytesIO(body))))
            elif opcode == Opcode.CHANNEL:
                out.channels.append(Channel.read(ReadDataStream(io.BytesIO(body))))
        except Exception as exc:
            return f"unreadable record in a chunk ({exc})"
    for r in runs:
        out.run_starts.append(r[0])
        out.run_sizes.append(r[1])
        out.run_counts.append(r[2])
        out.run_channels.append(r[3])
    return ""


_RUN_HEAD = np.dtype([("opcode", "u1"), ("length", "<u8"), ("channel_id", "<u2")])
_OP_MESSAGE = int(Opcode.MESSAGE)


def _zstd_compressor(preset: str | int):
    if isinstance(preset, int):
        return zstandard.ZstdCompressor(level=preset)
    S = zstandard
    if preset == "small":
        params = S.ZstdCompressionParameters(
            strategy=S.STRATEGY_BTOPT, min_match=3, window_log=17, hash_log=16, chain_log=16, search_log=1, target_length=16
        )
    elif preset == "fast":
        params = S.ZstdCompressionParameters(strategy=S.STRATEGY_DFAST, min_match=3, window_log=17, hash_log=17, chain_log=16)
    else:
        raise ValueError(f"zstd preset must be 'small', 'fast' or a level, not {preset!r}")
    return S.ZstdCompressor(compression_params=params)


class McapFileWriter:
    """Writes an indexed, chunked MCAP file to a binary stream.

    Parameters
    ----------
    stream : binary file object
        Written sequentially; ``flush`` flushes it (and optionally fsyncs its descriptor).
    compression : {"zstd", "lz4", "none"}
        Chunk compression.
    zstd : {"small", "fast"} or int
        ``"small"``: zstd's optimal parser with 3-byte matches (the keys and exponent bytes that
        repeat in fixed-layout records), ~8.7 MB of chunk data per default session at ~0.6 s;
        ``"fast"``: a fast match finder with 3-byte matches, ~10.2 MB at ~0.1 s; an int: that
        zstd level (1: ~10.8 MB). Measured on a default session's chunks; decompression costs the
        same for all.
    """

    def __init__(self, stream: IO[bytes], *, compression: str = "zstd", zstd: str | int = "fast") -> None:
        if compression not in COMPRESSIONS:
            raise ValueError(f"compression must be one of {COMPRESSIONS}, not {compression!r}")
        if compression == "zstd" and zstandard is None:
            raise ValueError("zstd compression needs the zstandard package")
        if compression == "lz4" and lz4_frame is None:
            raise ValueError("lz4 compression needs the lz4 package")
        self._f = stream
        self._compression = compression
        self._compressor = _zstd_compressor(zstd) if compression == "zstd" else None
        self._pos = 0
        self._crc = 0
        self._schemas: dict[int, Schema] = {}
        self._channels: dict[int, Channel] = {}
        self._chunk_indexes: list[ChunkIndex] = []
        self._attachment_indexes: list[AttachmentIndex] = []
        self._metadata_indexes: list[MetadataIndex] = []
        self._counts: dict[int, int] = {}
        self._message_count = 0
        self._t_min: Optional[int] = None
        self._t_max: Optional[int] = None
        self._finished = False

    # -- low level ---------------------------------------------------------------------------
    def _write(self, data: bytes | memoryview) -> None:
        self._f.write(data)
        self._crc = zlib.crc32(data, self._crc)
        self._pos += len(data)

    def _write_record(self, record: McapRecord) -> tuple[int, int]:
        data = _record_bytes(record)
        offset = self._pos
        self._write(data)
        return offset, len(data)

    @property
    def position(self) -> int:
        """Bytes written so far."""
        return self._pos

    @property
    def channels(self) -> dict[int, Channel]:
        return self._channels

    @property
    def message_counts(self) -> dict[int, int]:
        """Messages written per channel id."""
        return dict(self._counts)

    def start(self, profile: str = "", library: str = "isotonic") -> None:
        self._write(MAGIC)
        self._write_record(Header(profile=profile, library=library))

    def add_schema(self, schema: Schema) -> None:
        if schema.id in self._schemas:
            return
        self._schemas[schema.id] = schema
        self._write_record(schema)

    def add_channel(self, channel: Channel) -> None:
        if channel.id in self._channels:
            return
        if channel.schema_id != 0 and channel.schema_id not in self._schemas:
            raise ValueError(f"channel {channel.topic}: schema {channel.schema_id} not added")
        self._channels[channel.id] = channel
        self._write_record(channel)

    def add_metadata(self, name: str, values: dict[str, str]) -> None:
        offset, length = self._write_record(Metadata(name=name, metadata=values))
        self._metadata_indexes.append(MetadataIndex(offset=offset, length=length, name=name))

    def add_attachment(self, name: str, media_type: str, data: bytes, *, log_time: int = 0, create_time: int = 0) -> None:
        record = Attachment(create_time=create_time, log_time=log_time, name=name, media_type=media_type, data=data)
        offset, length = self._write_record(record)
        self._attachment_indexes.append(
            AttachmentIndex(
                offset=offset,
                length=length,
                log_time=log_time,
                create_time=create_time,
                data_size=len(data),
                name=name,
                media_type=media_type,
            )
        )

    # -- chunks ------------------------------------------------------------------------------
    def write_chunk(self, data: bytes, channel_ids: np.ndarray, log_times: np.ndarray, record_offsets: np.ndarray) -> None:
        """Write one chunk: ``data`` is its N Message records back to back (built by
        ``sessions.codec``), ``channel_ids``, ``log_times`` (ns) and ``record_offsets`` (of each
        record in ``data``) are arrays of shape (N,) that index them."""
        if len(channel_ids) == 0:
            return
        self._write_chunk_data(
            data, np.asarray(channel_ids, dtype=np.uint16), np.asarray(log_times, dtype=np.uint64),
            np.asarray(record_offsets, dtype=np.uint64), None,
        )

    def copy_chunk(self, chunk: Chunk, channel_ids: np.ndarray, log_times: np.ndarray, record_offsets: np.ndarray) -> None:
        """Write a chunk read from another file unchanged (same compressed bytes), re-indexed
        from the arrays of its message records; its channels must be registered."""
        self._write_chunk_data(
            None, np.asarray(channel_ids, dtype=np.uint16), np.asarray(log_times, dtype=np.uint64),
            np.asarray(record_offsets, dtype=np.uint64), chunk,
        )

    def write_chunk_runs(self, data: bytes, runs: list[tuple[int, np.ndarray, np.ndarray]]) -> None:
        """Write one chunk whose records come as runs of one channel each, in ascending channel id
        order (what ``sessions.writer`` builds): ``data`` is the records back to back, each run
        ``(channel id, log times (ns), offsets of its records in data)``, arrays of shape (n,), in
        the order the records lie and in log-time order (n >= 1). The same bytes as
        :meth:`write_chunk` of those records, at a few struct packs per chunk (no per-chunk Python
        objects but its ChunkIndex)."""
        if not runs:
            return
        for cid, _, _ in runs:
            if cid not in self._channels:
                raise ValueError(f"messages on unregistered channel ids [{cid}]")
        compression, compressed = _compress(data, self._compression, self._compressor)
        t_start = min(int(lt[0]) for _, lt, _ in runs)  # each run in log-time order
        t_end = max(int(lt[-1]) for _, lt, _ in runs)
        comp = compression.encode()
        head = _CHUNK_HEAD.pack(
            int(Opcode.CHUNK), 8 + 8 + 8 + 4 + 4 + len(comp) + 8 + len(compressed),
            t_start, t_end, len(data), zlib.crc32(data), len(comp),
        )
        chunk_start = self._pos
        self._write(head + comp + _U64.pack(len(compressed)))
        self._write(compressed)
        chunk_length = self._pos - chunk_start

        index_start = self._pos
        index_offsets: dict[int, int] = {}
        parts: list[bytes] = []
        written = 0
        count = 0
        for cid, lt, offs in runs:
            n = len(lt)
            entries = np.empty((n, 2), dtype="<u8")
            entries[:, 0] = lt
            entries[:, 1] = offs
            body = entries.tobytes()
            rec = _INDEX_HEAD.pack(int(Opcode.MESSAGE_INDEX), 2 + 4 + len(body), cid, len(body)) + body
            index_offsets[cid] = index_start + written
            written += len(rec)
            parts.append(rec)
            self._counts[cid] = self._counts.get(cid, 0) + n
            count += n
        self._write(b"".join(parts))
        self._chunk_indexes.append(
            ChunkIndex(
                message_start_time=t_start,
                message_end_time=t_end,
                chunk_start_offset=chunk_start,
                chunk_length=chunk_length,
                message_index_offsets=index_offsets,
                message_index_length=written,
                compression=compression,
                compressed_size=len(compressed),
                uncompressed_size=len(data),
            )
        )
        self._message_count += count
        self._t_min = t_start if self._t_min is None else min(self._t_min, t_start)
        self._t_max = t_end if self._t_max is None else max(self._t_max, t_end)

    def _write_chunk_data(self, data: Optional[bytes], channel_ids, log_times, rel_offsets, chunk: Optional[Chunk]) -> None:
        n = len(channel_ids)
        known = np.zeros(1 << 16, dtype=bool)
        known[list(self._channels)] = True
        if n and not known[channel_ids].all():
            unknown = sorted(set(channel_ids[~known[channel_ids]].tolist()))
            raise ValueError(f"messages on unregistered channel ids {unknown}")
        if chunk is None:
            compression, compressed = _compress(data, self._compression, self._compressor)
            t_start = int(log_times.min()) if n else 0
            t_end = int(log_times.max()) if n else 0
            chunk = Chunk(
                compression=compression,
                data=compressed,
                message_start_time=t_start,
                message_end_time=t_end,
                uncompressed_crc=zlib.crc32(data),
                uncompressed_size=len(data),
            )
        chunk_start, chunk_length = self._write_record(chunk)

        # MessageIndex records, one per channel in ascending id order: packed like the headers.
        index_start = self._pos
        index_offsets: dict[int, int] = {}
        parts: list[bytes] = []
        written = 0
        if n > 1 and bool(np.all(channel_ids[1:] >= channel_ids[:-1])):
            order = np.arange(n)  # our chunks: each channel's records in a row already
            ids_sorted = channel_ids
        else:
            order = np.argsort(channel_ids, kind="stable")
            ids_sorted = channel_ids[order]
        first = np.concatenate(([0], np.flatnonzero(ids_sorted[1:] != ids_sorted[:-1]) + 1))
        uniq = ids_sorted[first]
        bounds = first.tolist() + [n]
        for k, cid in enumerate(uniq.tolist()):
            sel = order[bounds[k] : bounds[k + 1]]
            entries = np.empty(sel.size, dtype=_INDEX_ENTRY)
            entries["log_time"] = log_times[sel]
            entries["offset"] = rel_offsets[sel]
            body = entries.tobytes()
            rec = struct.pack("<BQHI", int(Opcode.MESSAGE_INDEX), 2 + 4 + len(body), cid, len(body)) + body
            index_offsets[cid] = index_start + written
            written += len(rec)
            parts.append(rec)
            self._counts[cid] = self._counts.get(cid, 0) + int(sel.size)
        self._write(b"".join(parts))

        self._chunk_indexes.append(
            ChunkIndex(
                message_start_time=chunk.message_start_time,
                message_end_time=chunk.message_end_time,
                chunk_start_offset=chunk_start,
                chunk_length=chunk_length,
                message_index_offsets=index_offsets,
                message_index_length=written,
                compression=chunk.compression,
                compressed_size=len(chunk.data),
                uncompressed_size=chunk.uncompressed_size,
            )
        )
        if n:
            self._message_count += n
            lo, hi = int(log_times.min()), int(log_times.max())
            self._t_min = lo if self._t_min is None else min(self._t_min, lo)
            self._t_max = hi if self._t_max is None else max(self._t_max, hi)

    # -- end ---------------------------------------------------------------------------------
    def finish(self) -> None:
        """Write DataEnd, the summary section (as ``mcap.writer.Writer.finish``) and the footer."""
        if self._finished:
            return
        self._finished = True
        self._write_record(DataEnd(data_section_crc=self._crc))
        summary_start = self._pos
        builder = RecordBuilder()
        offsets: list[SummaryOffset] = []

        def group(opcode: Opcode, records: list) -> None:
            if not records:
                return
            start = builder.count
            for r in records:
                r.write(builder)
            offsets.append(SummaryOffset(group_opcode=opcode, group_start=summary_start + start, group_length=builder.count - start))

        group(Opcode.SCHEMA, list(self._schemas.values()))
        group(Opcode.CHANNEL, list(self._channels.values()))
        stats = Statistics(
            message_count=self._message_count,
            schema_count=len(self._schemas),
            channel_count=len(self._channels),
            attachment_count=len(self._attachment_indexes),
            metadata_count=len(self._metadata_indexes),
            chunk_count=len(self._chunk_indexes),
            message_start_time=self._t_min or 0,
            message_end_time=self._t_max or 0,
            channel_message_counts={cid: self._counts.get(cid, 0) for cid in self._channels},
        )
        group(Opcode.STATISTICS, [stats])
        group(Opcode.CHUNK_INDEX, self._chunk_indexes)
        group(Opcode.ATTACHMENT_INDEX, self._attachment_indexes)
        group(Opcode.METADATA_INDEX, self._metadata_indexes)
        summary_offset_start = summary_start + builder.count
        for o in offsets:
            o.write(builder)
        summary = builder.end()
        summary_crc = zlib.crc32(summary)
        summary_crc = zlib.crc32(struct.pack("<BQQQ", int(Opcode.FOOTER), 8 + 8 + 4, summary_start, summary_offset_start), summary_crc)
        self._write(summary)
        self._write_record(Footer(summary_start=summary_start, summary_offset_start=summary_offset_start, summary_crc=summary_crc))
        self._write(MAGIC)


class _DataSectionReader(StreamReader):
    """``StreamReader`` that skips MessageIndex records unparsed.

    They repeat what the chunks hold (and are rebuilt on recovery); parsing them in Python costs
    twice as much as reading the messages themselves.
    """

    def _read_record(self, opcode: int, length: int):
        if opcode == Opcode.MESSAGE_INDEX:
            self._stream.read(length)
            return None
        return super()._read_record(opcode, length)


@dataclass
class ScanResult:
    """How a sequential scan of a file ended."""

    complete: bool = False  # reached DataEnd + Footer + closing magic
    stopped_at: int = 0  # byte offset of the first record not used
    reason: str = ""  # why the scan stopped early ("" when complete)


def scan_records(stream: IO[bytes], size: int, result: ScanResult) -> Iterator[McapRecord]:
    """Yield the top-level records of an MCAP stream until the end or the first bad record.

    Uses ``mcap.stream_reader.StreamReader`` record by record (chunks are yielded whole, not
    opened; MessageIndex records are skipped). A record is bad when it cannot be read to its end (the writer was killed while writing
    it) or claims to be longer than the file; the caller validates contents further (chunk CRCs,
    channel ids) and stops there too. Never reads more than ``size`` bytes per record, so a damaged
    length field cannot exhaust memory.

    Parameters
    ----------
    stream : binary file object, positioned at 0
    size : int
        File size, bytes.
    result : ScanResult
        Filled in when the generator ends.

    Raises
    ------
    ValueError
        If the stream does not start with the MCAP magic.
    """
    head = stream.read(len(MAGIC))
    if head != MAGIC:
        raise ValueError("not an MCAP file (bad magic)")
    stream.seek(0)
    reader = _DataSectionReader(stream, emit_chunks=True, record_size_limit=max(size, 1))
    records = reader.records
    last_good = len(MAGIC)
    while True:
        try:
            record = next(records)
        except StopIteration:
            result.complete = True
            result.stopped_at = stream.tell()
            return
        except Exception as exc:
            result.stopped_at = last_good
            if last_good >= size or stream.tell() >= size:
                result.reason = f"file ends inside a record or without a footer at byte {last_good} of {size}"
            else:
                result.reason = f"unreadable record at byte {last_good}: {exc}"
            if isinstance(exc, (MemoryError,)):  # pragma: no cover
                raise
            return
        yield record
        last_good = stream.tell()
        if isinstance(record, DataEnd):
            # The data section is over; the summary is rebuilt by whoever needs one.
            result.complete = _has_footer(stream, size)
            result.stopped_at = last_good
            if not result.complete:
                result.reason = "data section complete but the summary/footer is damaged"
            return


def _has_footer(stream: IO[bytes], size: int) -> bool:
    footer_len = len(_record_bytes(Footer(0, 0, 0)))
    if size < len(MAGIC) * 2 + footer_len:
        return False
    stream.seek(size - len(MAGIC) - footer_len)
    tail = stream.read(footer_len + len(MAGIC))
    return tail[-len(MAGIC):] == MAGIC and tail[0] == Opcode.FOOTER
