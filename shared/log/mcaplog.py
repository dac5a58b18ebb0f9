"""The MCAP layout of a shipsync run: written by the logger and by ``shipsync sim``, read by every tool.

One file, ``DIR/run.mcap``, per run, whether the run was one process or many:

Channels
    One channel per key expression. ``topic`` is the full key, ``shipsync/{run_id}/{suffix}``;
    ``message_encoding`` is ``protobuf``; channel metadata ``{"suffix": suffix, "kind": kind}``.
    A key outside the bus contract is still recorded, on a channel without schema
    (``schema_id`` 0, ``message_encoding`` ``application/octet-stream``, ``kind`` ``""``).
    Beside them, outside ``shipsync/``, the display channels for Foxglove's 3D panel, ``/foxglove/tf``
    and ``/foxglove/scene`` (metadata ``{"kind": schema name, "display": "foxglove"}``, sequence 0, not
    audited; :mod:`shipsync.log.foxglove`), derived from the ``state/{ship}`` messages as they are
    written. They are no bus keys: readers that select by predicate (replay, the viewer) never see them.
Schemas
    One per message kind, registered once: encoding ``protobuf``, name
    :func:`shipsync.wire.contract.schema_name` (``shipsync.ShipState`` …, ``foxglove.PoseInFrame`` for
    ``pose/{ship}``), data :func:`shipsync.wire.contract.descriptor_set` (a serialized FileDescriptorSet),
    so any MCAP reader (Foxglove, ``rerun mcap convert``) decodes the messages without shipsync.
Messages
    The bus bytes, unchanged. ``sequence`` is the bus sequence number (mod 2³²): the message's
    header ``seq``, or for ``pose/*`` (the Foxglove schema has no seq) the per-key put count, both
    starting at 1 as ``shipsync.runtime.bus.Writer.publish`` assigns them; 0 means unknown. The sequence audit
    uses exactly this field, so a salvaged file gets the same audit as the live one.

    Times, in nanoseconds, the same for every writer (metadata ``time_base = sim``,
    ``time_epoch_ns = 0``), so that ``shipsync sim`` and ``shipsync up --clock lockstep`` of one scenario
    give the same log times message for message, and a real-time run lines up with both:

    * ``log_time`` = the message's sim time, ``round(stamp · 1e9)``: sim t = 0 is log time 0 ns (the
      epoch is fixed, not the wall clock). The logger reads the stamp with :func:`peek_stamp`; a message
      without a usable stamp (malformed payload, key outside the contract) gets the latest sim time the
      writer has seen.
    * ``publish_time`` = the wall-clock time (Unix epoch ns) the writer got the message: when the logger
      took the sample off its queue (microseconds after arrival unless it is saturated), or when
      ``shipsync sim`` computed it.

    Recordings written before this layout (logger metadata ``time_base = wall``, e.g.
    ``tests/data/recordings/v1-*.mcap``) have ``log_time`` = wall-clock receive time and ``publish_time``
    = sim stamp; :attr:`Recording.legacy_wall_time` tells them apart and the tools read them as before.

    The logger writes in arrival order and the sim tick by tick (a measurement carries the stamp of the
    state it sampled, a tick earlier), so file order is not quite log-time order. Readers sort: replay,
    the viewer and every tool use ``log_time`` order.
Chunks
    zstd-compressed (lz4 on request), with message indexes. A chunk is cut when it reaches
    ``chunk_bytes`` or when ``flush_interval_s`` (default 50 ms) has passed since the last cut, and
    the file is flushed to the OS at every cut: a writer killed with SIGKILL loses at most the
    messages of the last interval (see :func:`recover_file`). Schema and channel records are
    written outside chunks, the moment a channel first appears, so a salvaged file keeps them.
    Data-section and chunk CRCs are always written.
Metadata
    ``shipsync`` (first record after the header): ``run_id``, ``scenario_name``, ``scenario_path``,
    ``seed``, ``writer`` (``shipsync-sim`` / ``shipsync-logger``), ``time_base``, ``time_epoch_ns``,
    ``created_utc``,
    ``git_commit`` and ``git_dirty`` (when the source is a git checkout), ``python`` and
    ``version.<package>`` for the packages that shape a run, ``foxglove_tf_hz`` when the file has the
    display channels, plus any extras the writer passes.

    ``shipsync.audit`` (written at close): per-channel sequence audit of what the bus lost before the
    writer saw it, key = suffix, value = JSON ``{"count", "first", "last", "missing", "gaps",
    "duplicates", "late", "restarts", "undecodable"}`` (see :class:`SeqAudit`), plus ``_status``
    (``clean``, ``signal SIGTERM``, …), ``_received``, ``_undecodable``, ``_unknown_keys``,
    ``_closed_utc``. A salvaged file gets the audit recomputed from its messages and
    ``shipsync.recovered``.
Attachments
    The scenario file (name = its file name, media type ``application/toml``, data = its text).

Reading: :func:`open_recording` → :class:`Recording` (a context manager; a file that is not MCAP, is
truncated or corrupt raises :class:`McapLogError`, a ``UserError`` naming the file).
``Recording.messages(suffixes=..., start_ns=..., end_ns=...)`` yields :class:`LoggedMessage`
``(suffix, kind, data, log_time_ns, publish_time_ns)`` in log-time order, stable among equal times,
chunk CRCs checked; ``ordered()`` is the same as raw ``(channel_id, sequence, data, log_time,
publish_time)``. ``channels`` (:class:`ChannelInfo` by id, with counts), ``run`` (the ``shipsync``
metadata), ``audit()``, ``scenario_text``, ``start_ns``/``end_ns``/``message_count`` come from the
summary without reading messages. Writing: :class:`RunWriter`; salvaging: :func:`recover_file`.
"""

from __future__ import annotations

import heapq
import io
import json
import math
import platform
import secrets
import struct
import subprocess
import sys
import time
import zlib
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from types import TracebackType
from typing import IO, Any, NamedTuple

from shipsync.errors import UserError
from shipsync.log import foxglove
from shipsync.wire import contract

MAGIC = b"\x89MCAP0\r\n"
ENCODING = "protobuf"
RAW_ENCODING = "application/octet-stream"
META_RUN = "shipsync"
META_AUDIT = "shipsync.audit"
META_RECOVERED = "shipsync.recovered"
DEFAULT_FLUSH_S = 0.05
# "sim": log_time = sim stamp (epoch 0), publish_time = wall; "wall": the layout before, kept to read old files
TIME_BASES = ("sim", "wall")
DEFAULT_CHUNK_BYTES = 1 << 20
PACKAGES = (
    "shipsync", "eclipse-zenoh", "mcap", "protobuf", "foxglove-schemas-protobuf", "numpy", "scipy",
    "rerun-sdk",
)

# opcodes (MCAP spec)
OP_HEADER, OP_FOOTER, OP_SCHEMA, OP_CHANNEL, OP_MESSAGE, OP_CHUNK = 0x01, 0x02, 0x03, 0x04, 0x05, 0x06
OP_MESSAGE_INDEX, OP_CHUNK_INDEX, OP_ATTACHMENT, OP_DATA_END = 0x07, 0x08, 0x09, 0x0F

_REC = struct.Struct("<BQ")                 # opcode, record length
_MSG = struct.Struct("<BQHIQQ")             # message record header: 31 bytes
_MSG_BODY = struct.Struct("<HIQQ")
_CHUNK_HEAD = struct.Struct("<BQQQQI")      # opcode, len, start, end, uncompressed size, crc
_FOOTER_SIZE = 1 + 8 + 8 + 8 + 4


class McapLogError(UserError):
    """A recording that cannot be read as asked (not MCAP, truncated, corrupt); names the file."""


# --------------------------------------------------------------------------------------------
# sequence audit
# --------------------------------------------------------------------------------------------

class SeqAudit:
    """Sequence audit of one channel: what was lost, duplicated or late before the writer saw it.

    ``missing`` counts sequence numbers never seen (holes, net of late arrivals that filled them),
    ``gaps`` the number of holes opened, ``late`` the out-of-order arrivals that filled a hole,
    ``duplicates`` repeats. A publisher restart (seq drops back to or below the first seq of the
    current epoch after more than :attr:`RESTART_WINDOW` messages) starts a new epoch and counts in
    ``restarts``. ``undecodable`` counts payloads whose first field is malformed (:func:`peek_stamp`);
    ``shipsync info --verify`` decodes every message in full.
    """

    RESTART_WINDOW = 8
    MAX_HOLES = 4096  # older holes stay counted as missing, but can no longer be filled

    __slots__ = ("_epoch_first", "_holes", "_next", "count", "duplicates", "first", "gaps", "last",
                 "late", "missing", "restarts", "undecodable")

    def __init__(self) -> None:
        self.count = 0
        self.first: int | None = None
        self.last: int | None = None
        self.missing = self.gaps = self.duplicates = self.late = self.restarts = self.undecodable = 0
        self._next: int | None = None
        self._epoch_first = 0
        self._holes: list[list[int]] = []

    def add(self, seq: int) -> None:
        self.count += 1
        nxt = self._next
        if seq == nxt:
            self._next = seq + 1
            self.last = seq
            return
        if nxt is None:
            self.first = self.last = self._epoch_first = seq
            self._next = seq + 1
            return
        if seq > nxt:
            self.missing += seq - nxt
            self.gaps += 1
            self._holes.append([nxt, seq - 1])
            if len(self._holes) > self.MAX_HOLES:
                del self._holes[0]
            self._next = seq + 1
            self.last = seq
            return
        if seq <= self._epoch_first and nxt - self._epoch_first > self.RESTART_WINDOW:
            self.restarts += 1
            self._holes.clear()
            self._epoch_first = seq
            self._next = seq + 1
            self.last = seq
            return
        holes = self._holes
        for i in range(len(holes) - 1, -1, -1):
            lo, hi = holes[i]
            if lo <= seq <= hi:
                self.missing -= 1
                self.late += 1
                if lo == hi:
                    del holes[i]
                elif seq == lo:
                    holes[i][0] = seq + 1
                elif seq == hi:
                    holes[i][1] = seq - 1
                else:
                    holes[i:i + 1] = [[lo, seq - 1], [seq + 1, hi]]
                return
            if hi < seq:
                break
        self.duplicates += 1

    def as_dict(self) -> dict[str, Any]:
        return {
            "count": self.count, "first": self.first, "last": self.last, "missing": self.missing,
            "gaps": self.gaps, "duplicates": self.duplicates, "late": self.late,
            "restarts": self.restarts, "undecodable": self.undecodable,
        }


_HEADER_MSGS: dict[str, Any] = {}


def peek_header(kind: str, data: bytes) -> tuple[int, int | None]:
    """``(stamp_ns, seq)`` of a payload of ``kind``; ``seq`` is None for ``foxglove.PoseInFrame``.

    Raises :class:`shipsync.wire.contract.ContractError` when the payload does not decode. A stamp that is
    not a finite non-negative number gives 0 (MCAP times are unsigned).
    """
    msg = _HEADER_MSGS.get(kind)
    if msg is None:
        msg = _HEADER_MSGS[kind] = contract.proto_class(kind)()
    try:
        msg.ParseFromString(data)
    except Exception as exc:  # protobuf raises DecodeError and, on some inputs, other errors
        raise contract.ContractError(f"{kind}: {len(data)}-byte payload does not decode: {exc}") from None
    if kind == contract.POSE_KIND:
        ts = msg.timestamp
        return max(0, ts.seconds * 1_000_000_000 + ts.nanos), None
    return _ns(msg.stamp), msg.seq


_DOUBLE = struct.Struct("<d")


def _varint(data: bytes, i: int) -> tuple[int, int]:
    out = shift = 0
    while True:
        b = data[i]
        i += 1
        out |= (b & 0x7F) << shift
        if b < 0x80:
            return out, i
        shift += 7
        if shift > 63:
            raise ValueError("varint too long")


def _ns(stamp_s: float) -> int:
    return round(stamp_s * 1e9) if math.isfinite(stamp_s) and 0.0 <= stamp_s < 1.8e10 else 0


def peek_stamp(kind: str, data: bytes) -> int | None:
    """The payload's stamp in ns, read from its first field without decoding the message.

    Every contract message puts ``stamp`` (a double) first, a ``foxglove.PoseInFrame`` its Timestamp;
    protobuf writes fields in order and leaves a zero out. Returns 0 when the field is absent or not a
    finite non-negative time, None when the payload cannot be a message of that kind (its first field
    is malformed: wrong wire type, truncated). About ten times cheaper than a full parse, which is what
    lets the logger keep up with 100k messages/s.
    """
    if not data:
        return 0
    tag = data[0]
    if tag >= 0x80:  # a multi-byte tag: a field number above 15 comes first, earlier ones are defaults
        try:
            tag = _varint(data, 0)[0]
        except (IndexError, ValueError):
            return None
    field_no, wire = tag >> 3, tag & 7
    if field_no == 0 or wire > 5:
        return None
    if kind == contract.POSE_KIND:
        if tag != 0x0A:
            return None if field_no == 1 else 0
        try:
            ln, i = _varint(data, 1)
            end = i + ln
            if end > len(data):
                return None
            sec = nanos = 0
            while i < end:
                t = data[i]
                if t == 0x08:
                    sec, i = _varint(data, i + 1)
                elif t == 0x10:
                    nanos, i = _varint(data, i + 1)
                else:
                    return None
        except (IndexError, ValueError):
            return None
        if sec >= 1 << 63:  # int64 on the wire
            return 0
        return sec * 1_000_000_000 + min(nanos, 999_999_999) if i == end else None
    if tag != 0x09:
        return None if field_no == 1 else 0
    if len(data) < 9:
        return None
    return _ns(_DOUBLE.unpack_from(data, 1)[0])


# --------------------------------------------------------------------------------------------
# low-level writer
# --------------------------------------------------------------------------------------------

def _record(rec: Any) -> bytes:
    from mcap.data_stream import RecordBuilder

    rb = RecordBuilder()
    rec.write(rb)
    return rb.end()


class McapSink:
    """A chunked MCAP writer built for a hot loop (about 1 µs per message).

    Messages are appended to the open chunk as packed records; the chunk is compressed and written,
    with its message indexes, when it reaches ``chunk_bytes`` or ``flush_interval_s`` has elapsed
    (checked on every message and by :meth:`tick`). Not thread-safe: one thread writes.
    """

    def __init__(self, out: str | Path | IO[bytes], *, compression: str = "zstd",
                 chunk_bytes: int = DEFAULT_CHUNK_BYTES, flush_interval_s: float = DEFAULT_FLUSH_S,
                 library: str = "shipsync") -> None:
        if compression not in ("zstd", "lz4", ""):
            raise ValueError(f"compression {compression!r}: expected zstd, lz4 or ''")
        self._own = not hasattr(out, "write")
        self._f: IO[bytes] = open(out, "wb") if self._own else out  # type: ignore[arg-type,assignment]  # noqa: SIM115
        self._compression = compression
        if compression == "zstd":
            import zstandard

            # level -1 (zstd's first fast level): on shipsync's messages 16 % less CPU than level 1 for the
            # same bytes (the paper run: 42 against 50 ms for 22 MB, both 7.7 MB), and level 1 took 44 % less
            # than level 3 for 9 % more; this runs in the sim's loop and the logger's recorder thread
            self._compress: Callable[[bytes], bytes] = zstandard.ZstdCompressor(level=-1).compress
        elif compression == "lz4":
            import lz4.frame

            self._compress = lz4.frame.compress
        else:
            self._compress = bytes
        self._chunk_bytes = chunk_bytes
        self._flush_interval = flush_interval_s
        self._pos = 0
        self._crc = 0
        self._closed = False
        self._schemas: list[Any] = []
        self._channels: list[Any] = []
        # the summary's chunk indexes, each packed as its record at its cut: a run of many chunks (a
        # day's run cuts thousands) kept them as objects (~1.3 kB each, and fragmenting the heap between
        # the chunks' megabyte buffers: ~5 kB of resident memory a chunk), ~250 bytes each this way
        self._chunk_index_records = bytearray()
        self._chunk_count = 0
        self._attachment_indexes: list[Any] = []
        self._metadata_indexes: list[Any] = []
        self._channel_counts: dict[int, int] = {}
        self.message_count = 0
        self.start_time: int | None = None
        self.end_time = 0
        self._buf = bytearray()  # the open chunk's records
        self._index: dict[int, list[int]] = {}  # per channel: log_time, offset, log_time, offset, …
        self._adders: dict[int, Callable[[int, int, int, bytes], None]] = {}  # per channel, see appender
        self._last_cut = time.monotonic()
        from mcap.records import Header

        self._write(MAGIC)
        self._write(_record(Header(profile="", library=library)))

    # -- raw output --------------------------------------------------------------------------
    def _write(self, b: bytes) -> None:
        self._f.write(b)
        self._crc = zlib.crc32(b, self._crc)
        self._pos += len(b)

    def _reset_chunk(self) -> None:
        # cleared in place, never replaced: appenders (see :meth:`appender`) hold on to them
        self._buf.clear()
        for flat in self._index.values():
            flat.clear()

    # -- records ------------------------------------------------------------------------------
    def add_schema(self, name: str, encoding: str, data: bytes) -> int:
        from mcap.records import Schema

        sid = len(self._schemas) + 1
        rec = Schema(id=sid, name=name, encoding=encoding, data=data)
        self._schemas.append(rec)
        self._write(_record(rec))
        return sid

    def add_channel(self, topic: str, message_encoding: str, schema_id: int,
                    metadata: dict[str, str] | None = None) -> int:
        from mcap.records import Channel

        cid = len(self._channels) + 1
        if cid > 0xFFFF:
            raise ValueError(f"channel {topic!r}: more than 65535 channels in one file")
        rec = Channel(id=cid, topic=topic, message_encoding=message_encoding, schema_id=schema_id,
                      metadata=dict(metadata or {}))
        self._channels.append(rec)
        self._channel_counts[cid] = 0
        self._index[cid] = []
        self._adders[cid] = self._make_adder(cid)
        self._write(_record(rec))
        return cid

    def add_message(self, channel_id: int, log_time: int, publish_time: int, sequence: int,
                    data: bytes) -> None:
        add = self._adders.get(channel_id)
        if add is None:
            raise ValueError(f"channel {channel_id}: not added to this file")
        add(log_time, publish_time, sequence, data)
        if time.monotonic() - self._last_cut >= self._flush_interval:
            self.flush()

    def appender(self, channel_id: int) -> Callable[[int, int, int, bytes], None]:
        """A fast :meth:`add_message` for one channel, ``add(log_time, publish_time, sequence, data)``:
        it cuts the chunk on size only, so its user calls :meth:`tick` now and then (once per loop
        iteration) to keep the flush-interval promise."""
        return self._adders[channel_id]

    def open_chunk(self, channel_id: int) -> tuple[bytearray, list[int], int, Callable[[], None]]:
        """What an appender writes to: the open chunk's records, the channel's message index (log time,
        offset, … flat), the chunk size limit and :meth:`flush`. Both are cleared in place at every cut,
        never replaced, so a closure may hold on to them (:meth:`appender`,
        :meth:`RunWriter.message_writer`)."""
        return self._buf, self._index[channel_id], self._chunk_bytes, self.flush

    def _make_adder(self, channel_id: int) -> Callable[[int, int, int, bytes], None]:
        buf, idx, limit, flush = self.open_chunk(channel_id)
        pack = _MSG.pack
        extend_idx, extend = idx.extend, buf.extend

        def add(log_time: int, publish_time: int, sequence: int, data: bytes) -> None:
            extend_idx((log_time, len(buf)))
            extend(pack(OP_MESSAGE, 22 + len(data), channel_id, sequence & 0xFFFFFFFF, log_time, publish_time))
            extend(data)
            if len(buf) >= limit:
                flush()

        return add

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        from mcap.records import Metadata, MetadataIndex

        self._cut_chunk()
        b = _record(Metadata(name=name, metadata=dict(data)))
        self._metadata_indexes.append(MetadataIndex(offset=self._pos, length=len(b), name=name))
        self._write(b)
        self._f.flush()

    def add_attachment(self, name: str, media_type: str, data: bytes, *, log_time: int,
                       create_time: int = 0) -> None:
        from mcap.records import Attachment, AttachmentIndex

        self._cut_chunk()
        b = _record(Attachment(create_time=create_time, log_time=log_time, name=name,
                               media_type=media_type, data=data))
        self._attachment_indexes.append(AttachmentIndex(
            offset=self._pos, length=len(b), log_time=log_time, create_time=create_time,
            data_size=len(data), name=name, media_type=media_type))
        self._write(b)
        self._f.flush()

    # -- chunks -------------------------------------------------------------------------------
    def _cut_chunk(self) -> None:
        if not self._buf:
            return
        from mcap.records import ChunkIndex

        used = [(cid, flat) for cid, flat in sorted(self._index.items()) if flat]
        cstart = min(min(flat[0::2]) for _, flat in used)
        cend = max(max(flat[0::2]) for _, flat in used)
        raw = bytes(self._buf)
        body = self._compress(raw)
        cname = self._compression.encode()
        length = 8 + 8 + 8 + 4 + 4 + len(cname) + 8 + len(body)
        start = self._pos
        self._write(_CHUNK_HEAD.pack(OP_CHUNK, length, cstart, cend, len(raw),
                                     zlib.crc32(raw))
                    + struct.pack("<I", len(cname)) + cname + struct.pack("<Q", len(body)))
        self._write(body)
        chunk_length = self._pos - start
        index_start = self._pos
        offsets: dict[int, int] = {}
        parts: list[bytes] = []
        pos = index_start
        for cid, flat in used:
            n = len(flat)
            rec = _REC.pack(OP_MESSAGE_INDEX, 2 + 4 + 8 * n) + struct.pack("<HI", cid, 8 * n) \
                + struct.pack(f"<{n}Q", *flat)
            offsets[cid] = pos
            pos += len(rec)
            parts.append(rec)
            self._channel_counts[cid] += n // 2
            self.message_count += n // 2
        self._write(b"".join(parts))
        self._chunk_index_records += _record(ChunkIndex(
            message_start_time=cstart, message_end_time=cend, chunk_start_offset=start,
            chunk_length=chunk_length, message_index_offsets=offsets,
            message_index_length=self._pos - index_start, compression=self._compression,
            compressed_size=len(body), uncompressed_size=len(raw)))
        self._chunk_count += 1
        if self.start_time is None or cstart < self.start_time:
            self.start_time = cstart
        self.end_time = max(self.end_time, cend)
        self._reset_chunk()

    def flush(self) -> None:
        """Cut the open chunk (if any) and hand everything to the OS (no fsync)."""
        self._cut_chunk()
        self._f.flush()
        self._last_cut = time.monotonic()

    def tick(self) -> None:
        """Call when idle: cuts the open chunk once the flush interval has passed."""
        if self._buf and time.monotonic() - self._last_cut >= self._flush_interval:
            self.flush()

    @property
    def pending(self) -> int:
        """Messages in the open chunk (not yet on disk)."""
        return sum(len(v) for v in self._index.values()) // 2

    def finish(self) -> None:
        """Write the open chunk, the summary section and the footer; close the file if we opened it."""
        if self._closed:
            return
        from mcap.records import DataEnd, Footer, Statistics, SummaryOffset

        self._cut_chunk()
        self._write(_record(DataEnd(data_section_crc=self._crc)))
        summary_start = self._pos
        groups: list[tuple[int, list[Any] | bytearray]] = [
            (OP_SCHEMA, self._schemas), (OP_CHANNEL, self._channels),
            (0x0B, [Statistics(
                message_count=self.message_count, schema_count=len(self._schemas),
                channel_count=len(self._channels), attachment_count=len(self._attachment_indexes),
                metadata_count=len(self._metadata_indexes), chunk_count=self._chunk_count,
                message_start_time=self.start_time or 0, message_end_time=self.end_time,
                channel_message_counts=dict(self._channel_counts))]),
            (OP_CHUNK_INDEX, self._chunk_index_records), (0x0A, self._attachment_indexes),
            (0x0D, self._metadata_indexes),
        ]
        summary = bytearray()
        offsets: list[Any] = []
        for opcode, recs in groups:
            if not recs:
                continue
            g = bytes(recs) if isinstance(recs, bytearray) else b"".join(_record(r) for r in recs)
            offsets.append(SummaryOffset(group_opcode=opcode, group_start=summary_start + len(summary),
                                         group_length=len(g)))
            summary += g
        summary_offset_start = summary_start + len(summary)
        for o in offsets:
            summary += _record(o)
        crc = zlib.crc32(bytes(summary))
        crc = zlib.crc32(struct.pack("<BQQQ", OP_FOOTER, 8 + 8 + 4, summary_start, summary_offset_start),
                         crc)
        self._write(bytes(summary))
        self._write(_record(Footer(summary_start=summary_start, summary_offset_start=summary_offset_start,
                                   summary_crc=crc)))
        self._write(MAGIC)
        self._f.flush()
        self._closed = True
        if self._own:
            self._f.close()


# --------------------------------------------------------------------------------------------
# run writer: the shipsync layout on top of the sink
# --------------------------------------------------------------------------------------------

def _utc_now() -> str:
    return datetime.now(UTC).isoformat(timespec="milliseconds")


def _git_state() -> dict[str, str]:
    root = Path(__file__).resolve().parents[1]
    if not (root / ".git").exists():
        return {}
    try:
        head = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True,
                              text=True, timeout=5, check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=5, check=True).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return {}
    return {"git_commit": head, "git_dirty": "true" if dirty else "false"}


def environment_metadata() -> dict[str, str]:
    """Python, package versions and git commit (when known) of the process writing a recording."""
    from importlib.metadata import PackageNotFoundError, version

    out = {"python": platform.python_version(), "platform": platform.platform()}
    for pkg in PACKAGES:
        try:
            out[f"version.{pkg}"] = version(pkg)
        except PackageNotFoundError:
            continue
    out.update(_git_state())
    return out


@dataclass(slots=True)
class _Chan:
    cid: int
    kind: str
    audit: SeqAudit
    auto_seq: int = 0
    ship: str | None = None  # ``state/{ship}`` with a display: its states feed ``/foxglove/tf``


class RunWriter:
    """Writes ``run.mcap`` in the shipsync layout (see the module docstring).

    ``write`` takes messages whose header the caller knows (``shipsync sim``); ``record`` takes bus
    samples as received (the logger) and reads kind, stamp and seq from the key and the payload.
    Use as a context manager, or call :meth:`close`. Not thread-safe.
    """

    def __init__(self, path: str | Path, *, run_id: str, scenario_text: str = "", scenario_name: str = "",
                 seed: int = 0, scenario_path: str | Path | None = None, writer: str = "shipsync-sim",
                 time_base: str = "sim", compression: str = "zstd",
                 flush_interval_s: float = DEFAULT_FLUSH_S, chunk_bytes: int = DEFAULT_CHUNK_BYTES,
                 extra_metadata: dict[str, str] | None = None, display: foxglove.Display | None = None) -> None:
        self.run_id = run_id
        self.root = contract.root(run_id) + "/"
        self.path = Path(path)
        self.undecodable = 0
        self.unknown_keys = 0
        self.last_stamp_ns = 0
        self._channels: dict[str, _Chan] = {}
        self._schemas: dict[str, int] = {}
        self._last_log_time = 0
        self._sink = McapSink(self.path, compression=compression, chunk_bytes=chunk_bytes,
                              flush_interval_s=flush_interval_s, library=writer)
        meta = {
            "run_id": run_id, "scenario_name": scenario_name, "seed": str(seed),
            "scenario_path": str(scenario_path or ""), "writer": writer, "time_base": time_base,
            "created_utc": _utc_now(),
        }
        if time_base not in TIME_BASES:
            raise ValueError(f"time_base {time_base!r}: expected one of {', '.join(TIME_BASES)}")
        self._sim_log_time = time_base == "sim"
        if self._sim_log_time:
            meta["time_epoch_ns"] = "0"  # sim t = 0 is log time 0
        # the Foxglove display channels (:mod:`shipsync.log.foxglove`): at sim times only
        self._display = display if display is not None and display.enabled and self._sim_log_time else None
        self._display_puts: dict[str, Callable[[int, int, int, bytes], None]] = {}
        self._next_tf: dict[str, list[int]] = {}  # per ship, a cell: the sim time (ns) its next transform is due
        self._next_scene = [0]
        self._tf_cid = 0  # /foxglove/tf, once written to
        self._tf_period = self._scene_period = 0
        if self._display is not None:
            meta["foxglove_tf_hz"] = f"{self._display.tf_hz:g}"
            self._tf_period = round(1e9 / self._display.tf_hz)
            self._scene_period = max(self._tf_period, round(self._display.scene_period_s * 1e9))
        meta.update(environment_metadata())
        meta.update(extra_metadata or {})
        self._sink.add_metadata(META_RUN, meta)
        if scenario_text:
            name = Path(scenario_path).name if scenario_path else f"{scenario_name or 'scenario'}.toml"
            self._sink.add_attachment(name, "application/toml", scenario_text.encode(),
                                      log_time=time.time_ns())

    def __enter__(self) -> RunWriter:
        return self

    def __exit__(self, et: type[BaseException] | None, ev: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close("clean" if et is None else f"error {et.__name__}")

    def _channel(self, suffix: str, kind: str | None) -> _Chan:
        if kind is None:
            try:
                kind = contract.kind_for_suffix(suffix)
            except contract.ContractError:
                kind = ""
        if kind:
            sid = self._schemas.get(kind)
            if sid is None:
                sid = self._schemas[kind] = self._sink.add_schema(
                    contract.schema_name(kind), ENCODING, contract.descriptor_set(kind))
            cid = self._sink.add_channel(self.root + suffix, ENCODING, sid, {"suffix": suffix, "kind": kind})
        else:
            cid = self._sink.add_channel(self.root + suffix, RAW_ENCODING, 0, {"suffix": suffix, "kind": ""})
        ch = self._channels[suffix] = _Chan(cid, kind, SeqAudit())
        if self._display is not None and kind == "ShipState" and suffix.startswith("state/"):
            ch.ship = suffix[len("state/"):]
            self._next_tf.setdefault(ch.ship, [0])
        return ch

    # -- the display channels ------------------------------------------------------------------
    def _show(self, ship: str, ns: int, eta: Any) -> None:
        """A ship's true state at sim time ``ns`` whose transform is due: ``world → ship`` on
        ``/foxglove/tf``, preceded, when due, by a scene and ``enu → world``. Nothing here is on the bus
        or in the audit: the display channels have no sequence numbers (0)."""
        period = self._tf_period
        self._next_tf[ship][0] = (ns // period + 1) * period
        puts = self._display_puts
        if ns >= self._next_scene[0]:
            assert self._display is not None
            sp = self._scene_period
            self._next_scene[0] = (ns // sp + 1) * sp
            self._display_put(foxglove.SCENE_KIND)(ns, time.time_ns(), 0, foxglove.scene_update(ns, self._display))
            self._display_put(foxglove.TRANSFORM_KIND)(ns, time.time_ns(), 0, foxglove.enu_transform(ns))
        puts[foxglove.TRANSFORM_KIND](ns, time.time_ns(), 0, foxglove.ship_transform(ns, ship, eta))

    def _display_put(self, kind: str) -> Callable[[int, int, int, bytes], None]:
        """The sink's appender of a display channel (size-only cuts: every writer calls :meth:`tick`)."""
        put = self._display_puts.get(kind)
        if put is None:
            sid = self._sink.add_schema(kind, ENCODING, foxglove.descriptor_set(kind))
            cid = self._sink.add_channel(foxglove.TOPICS[kind], ENCODING, sid, {"kind": kind, "display": "foxglove"})
            put = self._display_puts[kind] = self._sink.appender(cid)
            if kind == foxglove.TRANSFORM_KIND:
                self._tf_cid = cid
        return put

    def write(self, suffix: str, kind: str, data: bytes, *, log_time_ns: int, publish_time_ns: int,
              sequence: int | None) -> None:
        """Append one message whose times and bus sequence number the caller knows (``shipsync sim``).

        ``sequence`` None: the message has no seq of its own (``pose/*``); like the bus, the writer
        numbers such a channel's messages 1, 2, … ``sequence`` 0: unknown, not audited."""
        ch = self._channels.get(suffix) or self._channel(suffix, kind)
        if sequence is None:
            ch.auto_seq += 1
            sequence = ch.auto_seq
        if sequence:
            ch.audit.add(sequence)
        else:
            ch.audit.count += 1
        self._sink.add_message(ch.cid, log_time_ns, publish_time_ns, sequence, data)

    def message_writer(self, suffix: str, kind: str, encode: Callable[[Any], bytes], *,
                       numbered: bool) -> Callable[[Any, int], None]:
        """:meth:`write` for one channel as a closure ``put(msg, publish_ns)``: ``encode(msg)`` recorded with
        log time = ``msg.stamp``, publish time ``publish_ns`` (the wall clock: the caller reads it once for all
        the messages of a tick) and sequence ``msg.seq`` (``shipsync sim``'s hot loop).
        ``numbered=False``: the messages have no seq of their own and are numbered 1, 2, …
        Call :meth:`tick` once per loop iteration: the closure cuts chunks on size only."""
        ch = self._channels.get(suffix) or self._channel(suffix, kind)
        a = ch.audit
        audit, cid = a.add, ch.cid
        # McapSink's appender in line (one call a message fewer): the same record, index entry and cut
        buf, idx, limit, flush = self._sink.open_chunk(cid)
        pack, extend_idx, extend = _MSG.pack, idx.extend, buf.extend

        if numbered:
            def put(msg: Any, publish_ns: int) -> None:
                ns, seq = round(msg.stamp * 1e9), msg.seq
                if seq == a._next:  # SeqAudit.add's in-order case, without the call
                    a.count += 1
                    a._next = seq + 1
                    a.last = seq
                else:
                    audit(seq)
                data = encode(msg)
                extend_idx((ns, len(buf)))
                extend(pack(OP_MESSAGE, 22 + len(data), cid, seq & 0xFFFFFFFF, ns, publish_ns))
                extend(data)
                if len(buf) >= limit:
                    flush()
        else:
            def put(msg: Any, publish_ns: int) -> None:
                ns = round(msg.stamp * 1e9)
                ch.auto_seq = seq = ch.auto_seq + 1
                if seq == a._next:  # always, unless the channel was also written to another way
                    a.count += 1
                    a._next = seq + 1
                    a.last = seq
                else:
                    audit(seq)
                data = encode(msg)
                extend_idx((ns, len(buf)))
                extend(pack(OP_MESSAGE, 22 + len(data), cid, seq & 0xFFFFFFFF, ns, publish_ns))
                extend(data)
                if len(buf) >= limit:
                    flush()
        ship = ch.ship
        if ship is None or not numbered:
            return put
        # the state's transform in line too (foxglove.ship_transform's bytes; the scene and the first one
        # go through _show): a call or two per tick fewer on the hot loop
        due, scene_due, show, period = self._next_tf[ship], self._next_scene, self._show, self._tf_period
        stamp, head, tail = foxglove._timestamp, foxglove._frames(foxglove.WORLD, ship), foxglove._tr_pack
        sin, cos = math.sin, math.cos
        tf: list[Any] = []  # /foxglove/tf's message index, once the channel exists

        def put_state(msg: Any, publish_ns: int) -> None:  # the numbered put, plus the state's transform when due
            ns, seq = round(msg.stamp * 1e9), msg.seq
            if seq == a._next:
                a.count += 1
                a._next = seq + 1
                a.last = seq
            else:
                audit(seq)
            data = encode(msg)
            t = publish_ns
            extend_idx((ns, len(buf)))
            extend(pack(OP_MESSAGE, 22 + len(data), cid, seq & 0xFFFFFFFF, ns, t))
            extend(data)
            if ns >= due[0]:
                if ns >= scene_due[0] or not tf:
                    show(ship, ns, msg.eta)
                    if not tf:
                        tf.extend((self._tf_cid, self._sink.open_chunk(self._tf_cid)[1].extend))
                else:
                    due[0] = (ns // period + 1) * period
                    x, y, psi = msg.eta
                    half = 0.5 * psi
                    d = stamp(ns) + head + tail(0x22, 27, 0x09, x, 0x11, y, 0x19, 0.0, 0x2A, 36, 0x09, 0.0,
                                                0x11, 0.0, 0x19, sin(half), 0x21, cos(half))
                    tf[1]((ns, len(buf)))
                    extend(pack(OP_MESSAGE, 22 + len(d), tf[0], 0, ns, t))
                    extend(d)
            if len(buf) >= limit:
                flush()
        return put_state

    @property
    def received(self) -> int:
        """Messages written so far (every one is counted once by its channel's audit)."""
        return sum(c.audit.count for c in self._channels.values())

    def record(self, suffix: str, data: bytes, received_ns: int, seq: int | None = None) -> None:
        """Append a bus sample as received (the logger): kind from the key, stamp from the payload.

        ``received_ns``: the wall-clock time the sample was taken (Unix epoch ns). Time base ``sim``: it
        becomes the publish time and the stamp the log time; ``wall`` (the old layout): it is the log
        time, clamped so it never decreases, and the stamp the publish time. ``seq`` is the bus header's
        sequence number; without one the payload's header ``seq`` is used. Undecodable payloads and keys
        outside the contract are recorded too (and counted), never dropped.
        """
        ch = self._channels.get(suffix) or self._channel(suffix, None)
        stamp_ns: int | None = None
        kind = ch.kind
        if kind:
            if seq is None:  # no bus header: the seq has to come from the payload
                try:
                    stamp_ns, seq = peek_header(kind, data)
                except contract.ContractError:
                    stamp_ns = None
            else:
                stamp_ns = peek_stamp(kind, data)
            if stamp_ns is None:
                self.undecodable += 1
                ch.audit.undecodable += 1
            elif stamp_ns > self.last_stamp_ns:
                self.last_stamp_ns = stamp_ns
        else:
            self.unknown_keys += 1
        if seq is not None and seq > 0:
            ch.audit.add(seq)
        else:
            ch.audit.count += 1
            seq = 0
        if self._sim_log_time:
            # no stamp of its own: placed at the latest sim time seen
            self._sink.add_message(ch.cid, self.last_stamp_ns if stamp_ns is None else stamp_ns, received_ns,
                                   seq, data)
            ship = ch.ship
            if ship is not None and stamp_ns is not None and stamp_ns >= self._next_tf[ship][0]:
                try:
                    st = contract.decode("ShipState", data)
                except contract.ContractError:
                    return  # its stamp read, the rest not: no pose to show
                if contract.finite(st):
                    self._show(ship, stamp_ns, st.eta)
            return
        if received_ns < self._last_log_time:
            received_ns = self._last_log_time
        self._last_log_time = received_ns
        self._sink.add_message(ch.cid, received_ns, stamp_ns or 0, seq, data)

    def tick(self) -> None:
        """Call when idle so the open chunk reaches the disk within the flush interval."""
        self._sink.tick()

    def flush(self) -> None:
        self._sink.flush()

    def missing_total(self) -> int:
        return sum(c.audit.missing for c in self._channels.values())

    def audit(self) -> dict[str, dict[str, Any]]:
        return {s: c.audit.as_dict() for s, c in sorted(self._channels.items())}

    def close(self, status: str = "clean") -> None:
        """Write the audit summary, the MCAP summary and the footer. Idempotent."""
        if self._sink._closed:
            return
        self._sink.add_metadata(META_AUDIT, audit_metadata(
            self.audit(), status=status, received=self.received, undecodable=self.undecodable,
            unknown_keys=self.unknown_keys))
        self._sink.finish()


def audit_metadata(audit: dict[str, dict[str, Any]], *, status: str, received: int, undecodable: int,
                   unknown_keys: int) -> dict[str, str]:
    out = {s: json.dumps(a, separators=(",", ":")) for s, a in audit.items()}
    out.update({"_status": status, "_received": str(received), "_undecodable": str(undecodable),
                "_unknown_keys": str(unknown_keys), "_closed_utc": _utc_now()})
    return out


# --------------------------------------------------------------------------------------------
# reading
# --------------------------------------------------------------------------------------------

class LoggedMessage(NamedTuple):
    suffix: str
    kind: str
    data: bytes
    log_time_ns: int
    publish_time_ns: int


@dataclass(slots=True)
class ChannelInfo:
    id: int
    topic: str
    suffix: str
    kind: str
    schema_name: str
    message_encoding: str
    count: int
    bus: bool = True  # a bus key (``shipsync/…``); False: a display channel such as ``/foxglove/tf``


def _suffix_of_topic(topic: str) -> str:
    parts = topic.split("/", 2)
    return parts[2] if len(parts) == 3 and parts[0] == contract.PREFIX else topic


def _check_mcap(path: Path) -> int:
    try:
        size = path.stat().st_size
        with path.open("rb") as f:
            head = f.read(len(MAGIC))
            if head != MAGIC:
                raise McapLogError(f"{path}: not an MCAP file (bad magic)")
            if size < 2 * len(MAGIC) + _FOOTER_SIZE:
                raise McapLogError(f"{path}: truncated MCAP (no footer); salvage it with `shipsync recover`")
            f.seek(-(len(MAGIC) + _FOOTER_SIZE), io.SEEK_END)
            tail = f.read(len(MAGIC) + _FOOTER_SIZE)
    except FileNotFoundError:
        raise McapLogError(f"{path}: no such file") from None
    except IsADirectoryError:
        raise McapLogError(f"{path}: is a directory, expected an MCAP file") from None
    except PermissionError:
        raise McapLogError(f"{path}: permission denied") from None
    if tail[-len(MAGIC):] != MAGIC or tail[0] != OP_FOOTER:
        raise McapLogError(f"{path}: truncated MCAP (no footer); salvage it with `shipsync recover`")
    return size


class Recording:
    """A finished MCAP recording opened for reading. Use :func:`open_recording`."""

    def __init__(self, path: str | Path) -> None:
        from mcap.exceptions import McapError
        from mcap.reader import SeekingReader

        self.path = Path(path)
        self.size = _check_mcap(self.path)
        self._f = self.path.open("rb")
        try:
            self._reader = SeekingReader(self._f, validate_crcs=True, record_size_limit=self.size)
            self.header = self._reader.get_header()
            summary = self._reader.get_summary()
            self.metadata: dict[str, dict[str, str]] = {}
            for m in self._reader.iter_metadata():
                self.metadata.setdefault(m.name, {}).update(m.metadata)
        except (McapError, struct.error, ValueError, KeyError, EOFError) as exc:
            self._f.close()
            raise McapLogError(f"{self.path}: corrupt MCAP ({type(exc).__name__}: {exc})") from None
        if summary is None:
            self._f.close()
            raise McapLogError(f"{self.path}: MCAP without a summary section; rewrite it with "
                               "`shipsync recover`")
        self.summary = summary
        counts = self.summary.statistics.channel_message_counts if self.summary.statistics else {}
        self.channels: dict[int, ChannelInfo] = {}
        for cid, ch in sorted(self.summary.channels.items()):
            schema = self.summary.schemas.get(ch.schema_id)
            suffix = ch.metadata.get("suffix") or _suffix_of_topic(ch.topic)
            kind = ch.metadata.get("kind")
            if kind is None:
                kind = _kind_of_schema(schema.name if schema else "")
            self.channels[cid] = ChannelInfo(cid, ch.topic, suffix, kind, schema.name if schema else "",
                                             ch.message_encoding, counts.get(cid, 0),
                                             ch.topic.startswith(contract.PREFIX + "/"))

    def close(self) -> None:
        self._f.close()

    def __enter__(self) -> Recording:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()

    # -- summary views --------------------------------------------------------------------------
    @property
    def run(self) -> dict[str, str]:
        return self.metadata.get(META_RUN, {})

    @property
    def run_id(self) -> str:
        return self.run.get("run_id", "")

    @property
    def legacy_wall_time(self) -> bool:
        """A recording of the old layout: log time = wall-clock receive time, publish time = sim stamp."""
        return self.run.get("time_base") == "wall"

    @property
    def start_ns(self) -> int:
        st = self.summary.statistics if self.summary else None
        return st.message_start_time if st else 0

    @property
    def end_ns(self) -> int:
        st = self.summary.statistics if self.summary else None
        return st.message_end_time if st else 0

    @property
    def message_count(self) -> int:
        st = self.summary.statistics if self.summary else None
        return st.message_count if st else 0

    def audit(self) -> dict[str, dict[str, Any]] | None:
        """Per-suffix sequence audit written at close, or None when the file has none."""
        raw = self.metadata.get(META_AUDIT)
        if raw is None:
            return None
        return {k: json.loads(v) for k, v in raw.items() if not k.startswith("_")}

    def audit_status(self) -> dict[str, str]:
        raw = self.metadata.get(META_AUDIT, {})
        return {k[1:]: v for k, v in raw.items() if k.startswith("_")}

    def attachments(self) -> list[tuple[str, str, bytes]]:
        """``(name, media_type, data)`` of every attachment."""
        return [(a.name, a.media_type, a.data) for a in self._reader.iter_attachments()]

    @property
    def scenario_text(self) -> str:
        for name, media, data in self.attachments():
            if media == "application/toml" or name.endswith(".toml"):
                return data.decode("utf-8", errors="replace")
        return ""

    # -- messages -------------------------------------------------------------------------------
    def messages(self, *, suffixes: Iterable[str] | Callable[[str], bool] | None = None,
                 start_ns: int | None = None, end_ns: int | None = None) -> Iterator[LoggedMessage]:
        """Messages in log-time order (file order among equal times), with CRCs checked.

        ``suffixes``: a collection of suffixes or a predicate on the suffix (see :meth:`channel_ids`: the
        display channels only when named); ``start_ns``/``end_ns``: absolute log times, both inclusive.
        """
        chans = {cid: (c.suffix, c.kind) for cid, c in self.channels.items()}
        for cid, _seq, data, lt, pt in self.ordered(suffixes=suffixes, start_ns=start_ns, end_ns=end_ns):
            s, k = chans[cid]
            yield LoggedMessage(s, k, data, lt, pt)

    def channel_ids(self, suffixes: Iterable[str] | Callable[[str], bool] | None) -> set[int]:
        """The channels of ``suffixes``: None or a predicate select among the bus channels only (what
        replay and the viewer read); a display channel (``/foxglove/tf`` …) is read when named."""
        if suffixes is None:
            return {cid for cid, c in self.channels.items() if c.bus}
        if callable(suffixes):
            return {cid for cid, c in self.channels.items() if c.bus and suffixes(c.suffix)}
        names = set(suffixes)
        return {cid for cid, c in self.channels.items() if c.suffix in names}

    def ordered(self, *, suffixes: Iterable[str] | Callable[[str], bool] | None = None,
                start_ns: int | None = None,
                end_ns: int | None = None) -> Iterator[tuple[int, int, bytes, int, int]]:
        """Like :meth:`messages`, as raw ``(channel_id, sequence, data, log_time, publish_time)``."""
        wanted = self.channel_ids(suffixes)
        lo = 0 if start_ns is None else start_ns
        hi = (1 << 64) if end_ns is None else end_ns
        chans = {cid: (c.suffix, c.kind) for cid, c in self.channels.items()}
        if not self.summary.chunk_indexes:
            if self.message_count:  # an unchunked file from another writer
                yield from self._messages_slow(wanted, lo, hi)
            return

        def relevant(c: Any) -> bool:
            ids = c.message_index_offsets
            return (c.message_end_time >= lo and c.message_start_time <= hi
                    and (not ids or any(i in wanted for i in ids)))

        chunks = sorted(filter(relevant, self.summary.chunk_indexes),
                        key=lambda c: (c.message_start_time, c.chunk_start_offset))
        # Chunks whose time ranges overlap are merged; the usual case (a writer with monotonic
        # log times) is one chunk per group and a straight read.
        group: list[Any] = []
        group_end = -1
        for ci in [*chunks, None]:
            if ci is not None and (not group or ci.message_start_time < group_end):
                group.append(ci)
                group_end = max(group_end, ci.message_end_time)
                continue
            sel = None if len(wanted) == len(chans) else wanted
            batches = [self._chunk_messages(g, chans, sel, lo, hi)
                       for g in sorted(group, key=lambda c: c.chunk_start_offset)]
            if len(batches) == 1:
                yield from batches[0]
            elif batches:
                yield from heapq.merge(*batches, key=lambda m: m[3])
            if ci is not None:
                group, group_end = [ci], ci.message_end_time

    def iter_raw(self) -> Iterator[tuple[int, int, bytes, int, int]]:
        """Every message record in file order as ``(channel_id, sequence, data, log_time, publish_time)``,
        CRCs checked: what ``info --verify`` reads."""
        chans = {cid: (c.suffix, c.kind) for cid, c in self.channels.items()}
        for ci in sorted(self.summary.chunk_indexes, key=lambda c: c.chunk_start_offset):
            yield from self._chunk_messages(ci, chans, sort=False)

    def _chunk_messages(self, ci: Any, chans: dict[int, tuple[str, str]], wanted: set[int] | None = None,
                        lo: int = 0, hi: int = 1 << 64, *,
                        sort: bool = True) -> list[tuple[int, int, bytes, int, int]]:
        """The chunk's messages on ``wanted`` channels within ``[lo, hi]``, CRC checked; sorted by log
        time (stably) unless ``sort`` is false."""
        self._f.seek(ci.chunk_start_offset)
        rec = self._f.read(ci.chunk_length)
        try:
            op, _ln, _start, _end, usize, crc = _CHUNK_HEAD.unpack_from(rec, 0)
            (clen,) = struct.unpack_from("<I", rec, _CHUNK_HEAD.size)
            off = _CHUNK_HEAD.size + 4
            comp = rec[off:off + clen].decode()
            off += clen
            (blen,) = struct.unpack_from("<Q", rec, off)
            body = rec[off + 8:off + 8 + blen]
            if op != OP_CHUNK or len(body) != blen:
                raise ValueError("chunk index points at something that is not a whole chunk")
            raw = _decompress(comp, body, usize)
        except (struct.error, ValueError, UnicodeDecodeError) as exc:
            raise McapLogError(f"{self.path}: corrupt chunk at byte {ci.chunk_start_offset}: {exc}") from None
        if crc and zlib.crc32(raw) != crc:
            raise McapLogError(f"{self.path}: chunk at byte {ci.chunk_start_offset} fails its CRC")
        out: list[tuple[int, int, bytes, int, int]] = []
        append = out.append
        n = len(raw)
        off = 0
        last = -1
        ordered = True
        every = wanted is None and lo <= ci.message_start_time and ci.message_end_time <= hi
        unpack_rec, unpack_msg = _REC.unpack_from, _MSG_BODY.unpack_from
        try:
            while off < n:
                op, ln = unpack_rec(raw, off)
                if op == OP_MESSAGE:
                    cid, seq, lt, pt = unpack_msg(raw, off + 9)
                    if cid not in chans:
                        raise ValueError(f"message on unknown channel {cid}")
                    if every or ((wanted is None or cid in wanted) and lo <= lt <= hi):
                        append((cid, seq, raw[off + 31:off + 9 + ln], lt, pt))
                        if lt < last:
                            ordered = False
                        last = lt
                off += 9 + ln
        except (struct.error, ValueError) as exc:
            raise McapLogError(f"{self.path}: corrupt chunk at byte {ci.chunk_start_offset}: {exc}") from None
        if sort and not ordered:
            out.sort(key=lambda m: m[3])  # stable: file order among equal times
        return out

    def _messages_slow(self, wanted: set[int], lo: int, hi: int) -> Iterator[tuple[int, int, bytes, int, int]]:
        from mcap.exceptions import McapError
        from mcap.stream_reader import CRCValidationError

        try:
            for _schema, ch, m in self._reader.iter_messages(log_time_order=True):
                if ch.id in wanted and lo <= m.log_time <= hi:
                    yield ch.id, m.sequence, m.data, m.log_time, m.publish_time
        except (McapError, CRCValidationError, struct.error, ValueError) as exc:
            raise McapLogError(f"{self.path}: corrupt MCAP: {exc}") from None


def _decompress(compression: str, body: bytes, size: int) -> bytes:
    if compression == "zstd":
        import zstandard

        try:
            return zstandard.ZstdDecompressor().decompress(body, max_output_size=size)
        except zstandard.ZstdError as exc:
            raise ValueError(f"zstd: {exc}") from None
    if compression == "lz4":
        import lz4.frame

        try:
            return lz4.frame.decompress(body)
        except RuntimeError as exc:
            raise ValueError(f"lz4: {exc}") from None
    if compression == "":
        return body
    raise ValueError(f"unsupported chunk compression {compression!r}")


def _kind_of_schema(name: str) -> str:
    if name == contract.POSE_KIND:
        return name
    prefix = contract.PROTO_PACKAGE + "."
    if name.startswith(prefix) and name[len(prefix):] in contract.MESSAGES:
        return name[len(prefix):]
    return ""


def open_recording(path: str | Path) -> Recording:
    """Open a finished recording; :class:`McapLogError` (a ``UserError``) names what is wrong."""
    return Recording(path)


def read_messages(path: str | Path, **kwargs: Any) -> Iterator[LoggedMessage]:
    """Shortcut: every message of a recording in log-time order (see :meth:`Recording.messages`)."""
    with open_recording(path) as rec:
        yield from rec.messages(**kwargs)


# --------------------------------------------------------------------------------------------
# recovery
# --------------------------------------------------------------------------------------------

@dataclass
class RecoverReport:
    source: str
    output: str
    messages: int = 0
    channels: int = 0
    chunks: int = 0
    bad_chunks: int = 0
    orphaned: int = 0
    stopped_at: int = 0
    source_size: int = 0
    reason: str = "end of file"
    first_ns: int = 0
    last_ns: int = 0
    per_channel: dict[str, int] = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


def _scan_records(f: IO[bytes], size: int) -> Iterator[tuple[int, int, bytes]]:
    """``(offset, opcode, body)`` of each complete top-level record after the magic; stops before
    the first record that runs past the end of the file (what a killed writer leaves)."""
    pos = len(MAGIC)
    f.seek(pos)
    while pos + 9 <= size:
        head = f.read(9)
        if len(head) < 9:
            return
        op, ln = _REC.unpack(head)
        if pos + 9 + ln > size:
            return
        body = f.read(ln)
        if len(body) < ln:
            return
        yield pos, op, body
        pos += 9 + ln


def recover_file(src: str | Path, dst: str | Path) -> RecoverReport:
    """Salvage every complete message of an MCAP file whose writer died, into a finished file.

    A single non-seeking pass (the summary, if any, is ignored): schemas, channels, metadata and
    attachments are copied; each chunk is checked against its CRC (a bad one is skipped and counted);
    the pass stops at the first incomplete record. The sequence audit is recomputed from the salvaged
    messages and ``shipsync.recovered`` records what was done.
    """
    from mcap.data_stream import ReadDataStream
    from mcap.exceptions import McapError
    from mcap.records import Attachment, Channel, Chunk, Header, Message, Metadata, Schema

    src, dst = Path(src), Path(dst)
    try:
        if dst.exists() and src.resolve() == dst.resolve():
            raise McapLogError(f"{dst}: output must differ from the input")
        size = src.stat().st_size
        f = src.open("rb")
    except FileNotFoundError:
        raise McapLogError(f"{src}: no such file") from None
    except IsADirectoryError:
        raise McapLogError(f"{src}: is a directory, expected an MCAP file") from None
    except PermissionError:
        raise McapLogError(f"{src}: permission denied") from None
    rep = RecoverReport(source=str(src), output=str(dst), source_size=size)
    schemas: dict[int, Any] = {}
    channels: dict[int, Any] = {}
    msgs: list[tuple[int, Any]] = []        # (channel id, Message) in file order
    metadata: list[Any] = []
    attachments: list[Any] = []
    library = "shipsync"
    readers: dict[int, Callable[[ReadDataStream, int], Any]] = {
        OP_HEADER: lambda s, _n: Header.read(s), OP_SCHEMA: lambda s, _n: Schema.read(s),
        OP_CHANNEL: lambda s, _n: Channel.read(s), OP_MESSAGE: Message.read,
        OP_CHUNK: lambda s, _n: Chunk.read(s), 0x0C: lambda s, _n: Metadata.read(s),
        OP_ATTACHMENT: lambda s, _n: Attachment.read(s),
    }

    def take(rec: Any) -> None:
        if isinstance(rec, Schema):
            schemas[rec.id] = rec
        elif isinstance(rec, Channel):
            channels[rec.id] = rec
        elif isinstance(rec, Message):
            if rec.channel_id in channels:
                msgs.append((rec.channel_id, rec))
            else:
                rep.orphaned += 1

    with f:
        if f.read(len(MAGIC)) != MAGIC:
            raise McapLogError(f"{src}: not an MCAP file (bad magic)")
        end = len(MAGIC)
        for pos, op, body in _scan_records(f, size):
            end = pos + 9 + len(body)
            if op in (OP_DATA_END, OP_FOOTER):
                rep.reason = "complete file"
                break
            parse = readers.get(op)
            if parse is None:
                continue  # indexes are rebuilt; unknown records are skipped
            try:
                rec = parse(ReadDataStream(io.BytesIO(body)), len(body))
            except (McapError, struct.error, ValueError, UnicodeDecodeError) as exc:
                rep.reason = f"unreadable record (opcode {op:#04x}) at byte {pos}: {exc}"
                break
            if isinstance(rec, Chunk):
                rep.chunks += 1
                try:
                    raw = _decompress(rec.compression, rec.data, rec.uncompressed_size)
                    if rec.uncompressed_crc and zlib.crc32(raw) != rec.uncompressed_crc:
                        raise ValueError("CRC mismatch")
                    for _p, iop, ibody in _scan_records_bytes(raw):
                        iparse = readers.get(iop)
                        if iparse is not None and iop in (OP_SCHEMA, OP_CHANNEL, OP_MESSAGE):
                            take(iparse(ReadDataStream(io.BytesIO(ibody)), len(ibody)))
                except (McapError, struct.error, ValueError, UnicodeDecodeError):
                    rep.bad_chunks += 1
            elif isinstance(rec, Metadata):
                if rec.name not in (META_AUDIT, META_RECOVERED):
                    metadata.append(rec)
            elif isinstance(rec, Attachment):
                attachments.append(rec)
            elif isinstance(rec, Header):
                library = rec.library or library
            else:
                take(rec)
        else:
            rep.reason = "end of data" if end == size else f"incomplete record at byte {end}"
        rep.stopped_at = end
    if not schemas and not channels and not msgs and not metadata:
        raise McapLogError(f"{src}: nothing to salvage ({rep.reason})")

    sink = McapSink(dst, library=library)
    for m in metadata:
        sink.add_metadata(m.name, m.metadata)
    for a in attachments:
        sink.add_attachment(a.name, a.media_type, a.data, log_time=a.log_time, create_time=a.create_time)
    sid_map: dict[int, int] = {}
    cid_map: dict[int, tuple[int, str, str, SeqAudit]] = {}
    undecodable = unknown = shown = 0
    for cid, m in msgs:
        out = cid_map.get(cid)
        if out is None:
            ch = channels[cid]
            schema = schemas.get(ch.schema_id)
            new_sid = 0
            if schema is not None:
                if schema.id not in sid_map:
                    sid_map[schema.id] = sink.add_schema(schema.name, schema.encoding, schema.data)
                new_sid = sid_map[schema.id]
            suffix = ch.metadata.get("suffix") or _suffix_of_topic(ch.topic)
            kind = ch.metadata.get("kind", _kind_of_schema(schema.name if schema else ""))
            out = cid_map[cid] = (sink.add_channel(ch.topic, ch.message_encoding, new_sid, ch.metadata),
                                  suffix, kind, SeqAudit())
        new_cid, suffix, kind, audit = out
        if kind in foxglove.KINDS:  # a display channel: not a bus key, not audited
            sink.add_message(new_cid, m.log_time, m.publish_time, m.sequence, m.data)
            rep.per_channel[suffix] = rep.per_channel.get(suffix, 0) + 1
            shown += 1
            continue
        if kind:
            if peek_stamp(kind, m.data) is None:
                undecodable += 1
                audit.undecodable += 1
        else:
            unknown += 1
        if m.sequence:
            audit.add(m.sequence)
        else:
            audit.count += 1
        sink.add_message(new_cid, m.log_time, m.publish_time, m.sequence, m.data)
        rep.per_channel[suffix] = rep.per_channel.get(suffix, 0) + 1
    rep.messages = len(msgs)
    rep.channels = len(cid_map)
    if msgs:
        rep.first_ns = min(m.log_time for _, m in msgs)
        rep.last_ns = max(m.log_time for _, m in msgs)
    audit_map = {s: a.as_dict() for _, s, k, a in sorted(cid_map.values(), key=lambda t: t[1])
                 if k not in foxglove.KINDS}
    sink.add_metadata(META_AUDIT, audit_metadata(audit_map, status="recovered", received=len(msgs) - shown,
                                                 undecodable=undecodable, unknown_keys=unknown))
    sink.add_metadata(META_RECOVERED, {
        "source": str(src), "source_size": str(size), "stopped_at": str(rep.stopped_at),
        "reason": rep.reason, "messages": str(rep.messages), "chunks": str(rep.chunks),
        "bad_chunks": str(rep.bad_chunks), "orphaned": str(rep.orphaned), "recovered_utc": _utc_now(),
    })
    sink.finish()
    return rep


def _scan_records_bytes(raw: bytes) -> Iterator[tuple[int, int, bytes]]:
    pos, n = 0, len(raw)
    while pos + 9 <= n:
        op, ln = _REC.unpack_from(raw, pos)
        if pos + 9 + ln > n:
            raise ValueError(f"record at chunk offset {pos} runs past the chunk")
        yield pos, op, raw[pos + 9:pos + 9 + ln]
        pos += 9 + ln


def fresh_run_id(prefix: str = "run") -> str:
    """A fresh run id: ``{prefix}-{UTC time}-{random}``, sortable and unique."""
    return f"{prefix}-{datetime.now(UTC).strftime('%Y%m%dT%H%M%S')}-{secrets.token_hex(3)}"


if __name__ == "__main__":  # pragma: no cover - debugging aid
    with open_recording(sys.argv[1]) as _r:
        for _m in _r.messages():
            print(_m.suffix, _m.log_time_ns, len(_m.data))


# --------------------------------------------------------------------------------------------
# segments: a logger restarted mid-run goes on in a new file
# --------------------------------------------------------------------------------------------

def segment_path(out_dir: str | Path, n: int) -> Path:
    """Segment ``n`` of a run's recording: ``run.mcap``, then ``run-1.mcap``, ``run-2.mcap`` … (a logger
    restarted mid-run writes the next one; its ``shipsync`` metadata says ``segment`` and ``continues``)."""
    return Path(out_dir) / ("run.mcap" if n == 0 else f"run-{n}.mcap")


def segments(out_dir: str | Path) -> list[Path]:
    """The segments of a run folder, in order (``run.mcap`` first; stops at the first one missing)."""
    out: list[Path] = []
    while (p := segment_path(out_dir, len(out))).is_file():
        out.append(p)
    return out


def finish_segment(path: str | Path) -> RecoverReport | None:
    """Finish, in place, a segment whose writer was killed (no footer): its complete messages are kept
    (:func:`recover_file`); None when it was finished already."""
    path = Path(path)
    try:
        with open_recording(path):
            return None
    except McapLogError:
        pass
    tmp = path.with_name(path.name + ".recovering")
    rep = recover_file(path, tmp)
    tmp.replace(path)
    return rep

