"""Reading MCAP recordings defensively: record by record, or a complete file's summary section.

:class:`RecordScanner` reads a file record by record, in file order, checking every length against
the bytes that are actually there before reading (a corrupt length never makes it allocate or wait),
decompressing chunks itself (:class:`teleop.recording.format.ChunkDecompressor`: zstd, lz4 or none,
``MAX_CHUNK_BYTES`` at most, CRC checked when present) and stopping at the first record it cannot
parse: ``stop_reason`` says why and ``valid_bytes`` where.  ``teleop inspect``, ``teleop replay``,
``teleop recover`` and the calibration samples (:mod:`teleop.recording.samples`) read through it, so a
truncated or corrupt file gives them one clear error (:class:`~teleop.errors.ConfigError`) or a report
of what could be read, never a traceback or a hang.

:func:`read_summary` (with :func:`channel_spans` and :func:`read_metadata`) describes a complete file
from its summary section and the chunks' message indexes, without decompressing a chunk.
"""

from __future__ import annotations

import io
import struct
from dataclasses import dataclass, field
from pathlib import Path
from typing import BinaryIO, Callable, Iterator

from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.records import Channel, ChunkIndex, Header, Message, Metadata, MetadataIndex, Schema, Statistics

from teleop.errors import ConfigError
from teleop.recording.format import (
    FOOTER_BYTES,
    MAGIC,
    MAX_CHUNK_BYTES,
    MESSAGE_HEAD,
    MESSAGE_INDEX_HEAD,
    OP_CHANNEL,
    OP_CHUNK,
    OP_CHUNK_INDEX,
    OP_DATA_END,
    OP_FOOTER,
    OP_HEADER,
    OP_MESSAGE,
    OP_MESSAGE_INDEX,
    OP_METADATA,
    OP_METADATA_INDEX,
    OP_SCHEMA,
    OP_STATISTICS,
    OPCODES,
    RECORD_HEAD,
    ChunkDecompressor,
    decode_footer,
)

__all__ = ["MAX_CHUNK_BYTES", "RecordScanner", "Footer", "Summary", "read_footer", "read_summary", "channel_spans",
           "read_metadata", "open_scanner"]

_PARSE_ERRORS = (McapError, struct.error, ValueError, EOFError, KeyError, IndexError)
#: Top-level records the scanner parses (the others, e.g. message indexes, are skipped unparsed).
_PARSED_OUTSIDE_CHUNKS = frozenset((OP_HEADER, OP_SCHEMA, OP_CHANNEL, OP_MESSAGE, OP_METADATA))
_NOT_SEEN = object()  # a message's channel id that no channel record declared (yet)
_NO_TIME = 1 << 64  # above any log time (u64)
_WINDOW_BYTES = 1 << 20


def _stream(body: bytes) -> ReadDataStream:
    return ReadDataStream(io.BytesIO(body))


@dataclass
class Footer:
    """The footer of a complete file: where its summary section starts (0: none)."""

    summary_start: int
    summary_offset_start: int
    summary_crc: int


def read_footer(fh: BinaryIO, size: int) -> Footer | None:
    """The footer if the file ends with a well-formed one (footer record + magic), else None."""
    if size < len(MAGIC) + FOOTER_BYTES:
        return None
    fh.seek(size - FOOTER_BYTES)
    fields = decode_footer(fh.read(FOOTER_BYTES))
    if fields is None or fields[0] > size or fields[1] > size:
        return None
    return Footer(*fields)


@dataclass
class Summary:
    """What the summary section of a complete file holds (the records as mcap.records parses them)."""

    statistics: Statistics
    channels: dict[int, Channel]
    schemas: dict[int, Schema]
    chunk_indexes: list[ChunkIndex] = field(default_factory=list)
    metadata_indexes: list[MetadataIndex] = field(default_factory=list)


def _record_at(fh: BinaryIO, size: int, offset: int, op: int) -> bytes | None:
    """The body of the record of opcode ``op`` at ``offset``, or None (wrong opcode, out of the file)."""
    if not (len(MAGIC) <= offset <= size - RECORD_HEAD.size):
        return None
    fh.seek(offset)
    hdr = fh.read(RECORD_HEAD.size)
    if len(hdr) != RECORD_HEAD.size or hdr[0] != op:
        return None
    length = RECORD_HEAD.unpack(hdr)[1]
    if length > size - offset - RECORD_HEAD.size:
        return None
    return fh.read(length)


def channel_spans(fh: BinaryIO, size: int, summary: Summary) -> dict[int, tuple[int, int]] | None:
    """First and last log time (ns) of every channel, from the chunks' message indexes (no chunk is
    decompressed), or None when an index is missing or does not parse."""
    spans: dict[int, list[int]] = {}
    try:
        for ci in summary.chunk_indexes:
            for cid, off in ci.message_index_offsets.items():
                body = _record_at(fh, size, off, OP_MESSAGE_INDEX)
                if body is None or len(body) < MESSAGE_INDEX_HEAD.size:
                    return None
                n = MESSAGE_INDEX_HEAD.unpack_from(body, 0)[1]
                if n % 16 or n > len(body) - MESSAGE_INDEX_HEAD.size:
                    return None
                times = struct.unpack_from(f"<{n // 8}Q", body, MESSAGE_INDEX_HEAD.size)[0::2]
                if times:
                    sp = spans.setdefault(cid, [min(times), max(times)])
                    sp[0], sp[1] = min(sp[0], min(times)), max(sp[1], max(times))
    except _PARSE_ERRORS:
        return None
    return {cid: (a, b) for cid, (a, b) in spans.items()}


def read_metadata(fh: BinaryIO, size: int, summary: Summary) -> list[Metadata] | None:
    """The metadata records the summary's metadata indexes point to, or None when one does not parse."""
    out = []
    try:
        for mi in summary.metadata_indexes:
            body = _record_at(fh, size, mi.offset, OP_METADATA)
            if body is None:
                return None
            out.append(Metadata.read(_stream(body)))
    except _PARSE_ERRORS:
        return None
    return out


def read_summary(fh: BinaryIO, size: int) -> Summary | None:
    """The summary section of a complete file (:class:`Summary`), or None.

    None when the file has no well-formed footer, no summary section, no statistics record, or a
    summary that does not parse (every record's length is checked against the section first).
    """
    footer = read_footer(fh, size)
    end = size - FOOTER_BYTES
    if footer is None or footer.summary_start == 0 or not (len(MAGIC) <= footer.summary_start <= end):
        return None
    fh.seek(footer.summary_start)
    data = fh.read(end - footer.summary_start)
    stats, channels, schemas, chunks, metas = None, {}, {}, [], []
    pos = 0
    try:
        while pos < len(data):
            if len(data) - pos < RECORD_HEAD.size:
                return None
            op, length = RECORD_HEAD.unpack_from(data, pos)
            if length > len(data) - pos - RECORD_HEAD.size:
                return None
            body = data[pos + RECORD_HEAD.size:pos + RECORD_HEAD.size + length]
            pos += RECORD_HEAD.size + length
            if op == OP_STATISTICS:
                stats = Statistics.read(_stream(body))
            elif op == OP_CHANNEL:
                c = Channel.read(_stream(body))
                channels[c.id] = c
            elif op == OP_SCHEMA:
                sc = Schema.read(_stream(body))
                schemas[sc.id] = sc
            elif op == OP_CHUNK_INDEX:
                chunks.append(ChunkIndex.read(_stream(body)))
            elif op == OP_METADATA_INDEX:
                metas.append(MetadataIndex.read(_stream(body)))
    except _PARSE_ERRORS:
        return None
    return Summary(stats, channels, schemas, chunks, metas) if stats is not None else None


class RecordScanner:
    """Records of an MCAP file in file order, each length checked against the file's size first.

    Iterate :meth:`messages` for ``(channel, message)`` pairs, or :meth:`collect` the raw fields of
    the messages of chosen channels only (no per-message objects: several times faster on a file
    where most messages are not wanted).  Schemas, channels, metadata and the header are
    collected on the way into ``schemas``, ``channels``, ``metadata``, ``header``; ``start_ns`` and
    ``end_ns`` are the first and last log time of the messages read (any channel; None before one).
    When the iteration ends, ``complete`` says whether the data section ended with a DataEnd record and
    the file with a footer and the magic; ``stop_reason`` is None or why the scan stopped early;
    ``valid_bytes`` is the offset up to which every record was whole and readable (for a complete
    file: the end of the data section).  ``progress(fraction)``, if given, is called as the file is
    read (at most about every 1 % of it) and with 1.0 when a scan ends.
    """

    def __init__(self, fh: BinaryIO, size: int, name: str = "recording",
                 progress: Callable[[float], None] | None = None):
        self.fh, self.size, self.name = fh, size, name
        self.progress = progress
        self.header: Header | None = None
        self.schemas: dict[int, Schema] = {}
        self.channels: dict[int, Channel] = {}
        self.metadata: list[Metadata] = []
        self.complete = False
        self.data_end = False
        self.stop_reason: str | None = None
        self.valid_bytes = 0
        self.chunks = 0
        self.bad_channel_refs = 0
        self.start_ns: int | None = None
        self.end_ns: int | None = None
        self._select: Callable[[Channel], list | None] | None = None  # while collecting: a channel's list
        self._lists: dict[int, list | None] = {}

    def _fail(self, at: int, why: str) -> None:
        self.stop_reason = f"{why} at byte {at}"

    def _other(self, op: int, body: bytes, top_level: bool) -> None:
        """A record that is not a message: schemas and channels (anywhere), metadata and the header
        (outside chunks) are kept; the others are skipped."""
        if op == OP_SCHEMA:
            s = Schema.read(_stream(body))
            self.schemas[s.id] = s
        elif op == OP_CHANNEL:
            c = Channel.read(_stream(body))
            self.channels[c.id] = c
            if self._select is not None:
                self._lists[c.id] = self._select(c)
        elif top_level and op == OP_METADATA:
            self.metadata.append(Metadata.read(_stream(body)))
        elif top_level and op == OP_HEADER:
            self.header = Header.read(_stream(body))

    def _times(self, lo: int, hi: int) -> None:
        if hi >= 0:  # a message was read
            if self.start_ns is None or lo < self.start_ns:
                self.start_ns = lo
            if self.end_ns is None or hi > self.end_ns:
                self.end_ns = hi

    # The two parsers below walk the records of a decompressed chunk (or of one top-level record) and
    # raise on a malformed one (struct.error when a record header is cut short, ValueError otherwise).
    # They are the readers' inner loop (a 60 s session has ~240 k messages): one struct unpack per
    # record header and per message header, one comparison for both bounds of a message.

    def _messages_in(self, data: bytes, top_level: bool) -> list[tuple[Channel, Message]]:
        """``(channel, message)`` of the records in ``data``."""
        out = []
        pos, n = 0, len(data)
        lo, hi = _NO_TIME, -1
        channels = self.channels
        unpack_rec, unpack_msg = RECORD_HEAD.unpack_from, MESSAGE_HEAD.unpack_from
        rh, mh = RECORD_HEAD.size, MESSAGE_HEAD.size
        while pos < n:
            op, length = unpack_rec(data, pos)
            start = pos + rh
            pos = start + length
            if op == OP_MESSAGE:
                if pos > n or length < mh:
                    raise ValueError(f"a message record of {length} bytes overruns its chunk or is shorter than "
                                     f"its {mh}-byte header")
                cid, seq, t_log, t_pub = unpack_msg(data, start)
                if t_log < lo:
                    lo = t_log
                if t_log > hi:
                    hi = t_log
                ch = channels.get(cid)
                if ch is None:
                    self.bad_channel_refs += 1
                    continue
                out.append((ch, Message(channel_id=cid, log_time=t_log, data=data[start + mh:pos],
                                        publish_time=t_pub, sequence=seq)))
            elif pos > n:
                raise ValueError(f"a record of {length} bytes overruns its chunk")
            else:
                self._other(op, data[start:pos], top_level)
        self._times(lo, hi)
        return out

    def _collect_in(self, data: bytes, top_level: bool) -> None:
        """Append ``(sequence, log_time, publish_time, data)`` of the chosen channels' messages in ``data``
        to their tags' lists."""
        pos, n = 0, len(data)
        lo, hi = _NO_TIME, -1
        lists = self._lists
        unpack_rec, unpack_msg = RECORD_HEAD.unpack_from, MESSAGE_HEAD.unpack_from
        rh, mh = RECORD_HEAD.size, MESSAGE_HEAD.size
        while pos < n:
            op, length = unpack_rec(data, pos)
            start = pos + rh
            pos = start + length
            if op == OP_MESSAGE:
                if pos > n or length < mh:
                    raise ValueError(f"a message record of {length} bytes overruns its chunk or is shorter than "
                                     f"its {mh}-byte header")
                cid, seq, t_log, t_pub = unpack_msg(data, start)
                if t_log < lo:
                    lo = t_log
                if t_log > hi:
                    hi = t_log
                out = lists.get(cid, _NOT_SEEN)
                if out is None:
                    continue
                if out is _NOT_SEEN:
                    self.bad_channel_refs += 1
                    continue
                out.append((seq, t_log, t_pub, data[start + mh:pos]))
            elif pos > n:
                raise ValueError(f"a record of {length} bytes overruns its chunk")
            else:
                self._other(op, data[start:pos], top_level)
        self._times(lo, hi)

    def messages(self) -> Iterator[tuple[Channel, Message]]:
        """Every message of a declared channel as ``(channel, message)``, in file order."""
        for items in self._scan(self._messages_in):
            yield from items

    def collect(self, select: Callable[[Channel], object]) -> dict[object, list[tuple[int, int, int, bytes]]]:
        """The messages of the channels that ``select(channel)`` tags (anything but None; called once per
        channel, when its record is read), by tag: ``[(sequence, log_time, publish_time, data)]`` in file
        order.  One pass, as :meth:`messages`, without a per-message object (several times faster when
        most messages are not wanted)."""
        by_tag: dict[object, list] = {}

        def add(channel: Channel) -> list | None:
            tag = select(channel)
            return None if tag is None else by_tag.setdefault(tag, [])

        self._select = add
        self._lists = {cid: add(c) for cid, c in self.channels.items()}
        try:
            for _ in self._scan(self._collect_in):
                pass
        finally:
            self._select = None
        return by_tag

    def _scan(self, parse: Callable[[bytes, bool], list | None]) -> Iterator[list]:
        """The items ``parse(records, top_level)`` returns for each chunk's records and each top-level
        record of the data section (empty ones left out); sets ``complete``, ``stop_reason`` and
        ``valid_bytes`` (class docstring)."""
        fh, size = self.fh, self.size
        rh = RECORD_HEAD.size
        fh.seek(0)
        if fh.read(len(MAGIC)) != MAGIC:
            self._fail(0, "no MCAP magic")
            return
        pos = self.valid_bytes = len(MAGIC)
        progress = self.progress
        step = max(1, size // 100)
        next_progress = step
        decompress = ChunkDecompressor()
        # the file is read in windows of _WINDOW_BYTES (a larger record: whole) and the records sliced out
        win, win_at = b"", pos  # win holds the file's bytes from offset win_at
        while True:
            if size - pos == 0:
                self._fail(pos, "file ends without a footer (truncated)")
                break
            if size - pos < rh:
                self._fail(pos, "a record header cut short (truncated)")
                break
            o = pos - win_at
            if o + rh > len(win):
                fh.seek(pos)
                win, win_at, o = fh.read(min(_WINDOW_BYTES, size - pos)), pos, 0
                if len(win) < rh:
                    self._fail(pos, "short read")
                    break
            op, length = RECORD_HEAD.unpack_from(win, o)
            if op not in OPCODES:
                self._fail(pos, f"unknown record opcode {op:#04x} (corrupt)")
                break
            if length > size - pos - rh:
                self._fail(pos, f"a record of {length} bytes past the end of the file (truncated)")
                break
            end = o + rh + length
            if end > len(win):
                fh.seek(pos)
                win, win_at, o = fh.read(max(_WINDOW_BYTES, rh + length)), pos, 0
                end = rh + length
                if len(win) < end:
                    self._fail(pos, "short read")
                    break
            rec_start, pos = pos, pos + rh + length
            try:
                if op == OP_FOOTER:
                    fh.seek(pos)
                    if fh.read(len(MAGIC)) != MAGIC:
                        self._fail(pos, "footer not followed by the MCAP magic")
                        break
                    self.complete = self.data_end
                    if not self.complete:
                        self._fail(rec_start, "footer without a data end record")
                    break
                if self.data_end:
                    continue  # the summary section: repeats what the data section held
                if op == OP_DATA_END:
                    self.data_end = True
                    self.valid_bytes = pos
                    continue
                if op == OP_CHUNK:
                    items = parse(decompress(memoryview(win)[o + rh:end]), False)
                    self.chunks += 1
                elif op in _PARSED_OUTSIDE_CHUNKS:
                    items = parse(win[o:end], True)
                else:
                    items = None
            except _PARSE_ERRORS as exc:
                self._fail(rec_start, f"unreadable record ({exc}) (corrupt)")
                break
            self.valid_bytes = pos
            if progress is not None and pos >= next_progress:
                progress(pos / size)
                next_progress = pos + step
            if items:
                yield items
        if progress is not None:
            progress(1.0)


def open_scanner(path: str | Path,
                 progress: Callable[[float], None] | None = None) -> tuple[BinaryIO, RecordScanner]:
    """Open ``path`` for scanning; one :class:`ConfigError` when it cannot be read or is not MCAP at all."""
    p = Path(path)
    try:
        fh = p.open("rb")
        size = p.stat().st_size
    except OSError as exc:
        raise ConfigError(f"{str(p)!r}: {exc.strerror}") from None
    if size < len(MAGIC) or fh.read(len(MAGIC)) != MAGIC:
        fh.close()
        raise ConfigError(f"{str(p)!r}: not an MCAP file (no MCAP magic at the start)")
    return fh, RecordScanner(fh, size, str(p), progress)
