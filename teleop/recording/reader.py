"""Reading MCAP recordings defensively, and ``teleop recover FILE [-o OUT]``.

:class:`RecordScanner` reads a file record by record, in file order, checking every length against
the bytes that are actually there before reading (a corrupt length never makes it allocate or wait),
decompressing chunks itself (zstd, lz4 or none, ``MAX_CHUNK_BYTES`` at most, CRC checked when
present) and stopping at the first record it cannot parse: ``stop_reason`` says why and
``valid_bytes`` where.  ``teleop inspect``, ``teleop replay`` and ``teleop recover`` read through it,
so a truncated or corrupt file gives them one clear error (:class:`~teleop.errors.ConfigError`) or a
report of what could be read, never a traceback or a hang.

:func:`recover_recording` rewrites the readable part of a file (typically one left by a killed
logger: no summary, a cut last chunk) into a complete MCAP file with a summary section, the same
schemas, channels, metadata and messages (payloads and times unchanged), plus a ``recovery``
metadata record, and reports how much was lost: messages recovered, their time span, bytes discarded.
"""

from __future__ import annotations

import io
import struct
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import BinaryIO, Iterator

from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.records import Channel, ChunkIndex, Header, Message, Metadata, MetadataIndex, Schema, Statistics

from teleop.errors import ConfigError

__all__ = ["MAX_CHUNK_BYTES", "RecordScanner", "Footer", "Summary", "read_footer", "read_summary", "channel_spans",
           "read_metadata", "open_scanner", "recover_recording",
           "format_recovery", "default_recovered_path"]

MAGIC = b"\x89MCAP0\r\n"
#: A chunk claiming more uncompressed bytes than this is treated as corrupt.
MAX_CHUNK_BYTES = 256 * 1024 * 1024
_OP_HEADER, _OP_FOOTER, _OP_SCHEMA, _OP_CHANNEL, _OP_MESSAGE, _OP_CHUNK = 0x01, 0x02, 0x03, 0x04, 0x05, 0x06
_OP_MESSAGE_INDEX, _OP_CHUNK_INDEX, _OP_STATISTICS, _OP_METADATA = 0x07, 0x08, 0x0B, 0x0C
_OP_METADATA_INDEX, _OP_DATA_END = 0x0D, 0x0F
_KNOWN_OPS = set(range(0x01, 0x10))
_MSG = struct.Struct("<HIQQ")
_PARSE_ERRORS = (McapError, struct.error, ValueError, EOFError, KeyError, IndexError)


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
    n = 9 + 20 + len(MAGIC)
    if size < len(MAGIC) + n:
        return None
    fh.seek(size - n)
    tail = fh.read(n)
    if len(tail) != n or tail[-8:] != MAGIC or tail[0] != _OP_FOOTER or struct.unpack_from("<Q", tail, 1)[0] != 20:
        return None
    start, offsets, crc = struct.unpack_from("<QQI", tail, 9)
    if start > size or offsets > size:
        return None
    return Footer(start, offsets, crc)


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
    if not (8 <= offset <= size - 9):
        return None
    fh.seek(offset)
    hdr = fh.read(9)
    if len(hdr) != 9 or hdr[0] != op:
        return None
    length = struct.unpack_from("<Q", hdr, 1)[0]
    if length > size - offset - 9:
        return None
    return fh.read(length)


def channel_spans(fh: BinaryIO, size: int, summary: Summary) -> dict[int, tuple[int, int]] | None:
    """First and last log time (ns) of every channel, from the chunks' message indexes (no chunk is
    decompressed), or None when an index is missing or does not parse."""
    spans: dict[int, list[int]] = {}
    try:
        for ci in summary.chunk_indexes:
            for cid, off in ci.message_index_offsets.items():
                body = _record_at(fh, size, off, _OP_MESSAGE_INDEX)
                if body is None or len(body) < 6:
                    return None
                n = struct.unpack_from("<I", body, 2)[0]
                if n % 16 or n > len(body) - 6:
                    return None
                times = struct.unpack_from(f"<{n // 8}Q", body, 6)[0::2]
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
            body = _record_at(fh, size, mi.offset, _OP_METADATA)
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
    end = size - (9 + 20 + len(MAGIC))
    if footer is None or footer.summary_start == 0 or not (8 <= footer.summary_start <= end):
        return None
    fh.seek(footer.summary_start)
    data = fh.read(end - footer.summary_start)
    stats, channels, schemas, chunks, metas = None, {}, {}, [], []
    pos = 0
    try:
        while pos < len(data):
            if len(data) - pos < 9:
                return None
            op = data[pos]
            length = struct.unpack_from("<Q", data, pos + 1)[0]
            if length > len(data) - pos - 9:
                return None
            body = data[pos + 9:pos + 9 + length]
            pos += 9 + length
            if op == _OP_STATISTICS:
                stats = Statistics.read(_stream(body))
            elif op == _OP_CHANNEL:
                c = Channel.read(_stream(body))
                channels[c.id] = c
            elif op == _OP_SCHEMA:
                sc = Schema.read(_stream(body))
                schemas[sc.id] = sc
            elif op == _OP_CHUNK_INDEX:
                chunks.append(ChunkIndex.read(_stream(body)))
            elif op == _OP_METADATA_INDEX:
                metas.append(MetadataIndex.read(_stream(body)))
    except _PARSE_ERRORS:
        return None
    return Summary(stats, channels, schemas, chunks, metas) if stats is not None else None


class RecordScanner:
    """Records of an MCAP file in file order, each length checked against the file's size first.

    Iterate :meth:`messages` for ``(channel, message)`` pairs (schemas, channels, metadata and the
    header are collected on the way into ``schemas``, ``channels``, ``metadata``, ``header``).  When
    the iteration ends, ``complete`` says whether the data section ended with a DataEnd record and
    the file with a footer and the magic; ``stop_reason`` is None or why the scan stopped early;
    ``valid_bytes`` is the offset up to which every record was whole and readable (for a complete
    file: the end of the data section).
    """

    def __init__(self, fh: BinaryIO, size: int, name: str = "recording"):
        self.fh, self.size, self.name = fh, size, name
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

    def _fail(self, at: int, why: str) -> None:
        self.stop_reason = f"{why} at byte {at}"

    def _inner(self, data: bytes, at: int) -> Iterator[tuple[Channel, Message]]:
        """Records inside a decompressed chunk; raises ValueError on a malformed one."""
        pos, n = 0, len(data)
        out = []
        while pos < n:
            if n - pos < 9:
                raise ValueError("a record header cut short inside a chunk")
            op = data[pos]
            length = struct.unpack_from("<Q", data, pos + 1)[0]
            if length > n - pos - 9:
                raise ValueError(f"a record of {length} bytes overruns its chunk")
            body = data[pos + 9:pos + 9 + length]
            pos += 9 + length
            rec = self._parse(op, body, inner=True)
            if isinstance(rec, tuple):
                out.append(rec)
        return iter(out)

    def _parse(self, op: int, body: bytes, inner: bool = False):
        if op == _OP_MESSAGE:
            if len(body) < 22:
                raise ValueError("a message record shorter than its 22-byte header")
            cid, seq, t_log, t_pub = _MSG.unpack_from(body, 0)
            m = Message(channel_id=cid, log_time=t_log, data=body[22:], publish_time=t_pub, sequence=seq)
            ch = self.channels.get(m.channel_id)
            if ch is None:
                self.bad_channel_refs += 1
                return None
            return ch, m
        if op == _OP_SCHEMA:
            s = Schema.read(_stream(body))
            self.schemas[s.id] = s
        elif op == _OP_CHANNEL:
            c = Channel.read(_stream(body))
            self.channels[c.id] = c
        elif not inner and op == _OP_METADATA:
            self.metadata.append(Metadata.read(_stream(body)))
        elif not inner and op == _OP_HEADER:
            self.header = Header.read(_stream(body))
        return None

    def _decompress(self, body: bytes) -> bytes:
        st = _stream(body)
        st.read8()
        st.read8()
        usize = st.read8()
        crc = st.read4()
        comp = st.read_prefixed_string()
        dlen = st.read8()
        head = st.count
        if dlen != len(body) - head:
            raise ValueError(f"chunk data of {dlen} bytes in a record of {len(body) - head}")
        if usize > MAX_CHUNK_BYTES:
            raise ValueError(f"chunk claims {usize} uncompressed bytes (at most {MAX_CHUNK_BYTES})")
        data = body[head:]
        if comp == "zstd":
            import zstandard

            try:
                raw = zstandard.ZstdDecompressor().decompress(data, max_output_size=max(usize, 1))
            except zstandard.ZstdError as exc:
                raise ValueError(f"zstd: {exc}") from None
        elif comp == "lz4":
            import lz4.frame

            try:
                raw = lz4.frame.decompress(data)
            except RuntimeError as exc:
                raise ValueError(f"lz4: {exc}") from None
        elif comp == "":
            raw = data
        else:
            raise ValueError(f"unknown chunk compression {comp!r}")
        if len(raw) != usize:
            raise ValueError(f"chunk decompressed to {len(raw)} bytes, its record says {usize}")
        if crc and zlib.crc32(raw) != crc:
            raise ValueError("chunk CRC mismatch")
        return raw

    def messages(self) -> Iterator[tuple[Channel, Message]]:
        fh, size = self.fh, self.size
        fh.seek(0)
        if fh.read(8) != MAGIC:
            self._fail(0, "no MCAP magic")
            return
        pos = self.valid_bytes = 8
        while True:
            if size - pos == 0:
                self._fail(pos, "file ends without a footer (truncated)")
                return
            if size - pos < 9:
                self._fail(pos, "a record header cut short (truncated)")
                return
            hdr = fh.read(9)
            op = hdr[0]
            length = struct.unpack_from("<Q", hdr, 1)[0]
            if op not in _KNOWN_OPS:
                self._fail(pos, f"unknown record opcode {op:#04x} (corrupt)")
                return
            if length > size - pos - 9:
                self._fail(pos, f"a record of {length} bytes past the end of the file (truncated)")
                return
            body = fh.read(length)
            if len(body) != length:
                self._fail(pos, "short read")
                return
            rec_start, pos = pos, pos + 9 + length
            try:
                if op == _OP_FOOTER:
                    if fh.read(8) != MAGIC:
                        self._fail(pos, "footer not followed by the MCAP magic")
                        return
                    self.complete = self.data_end
                    if not self.complete:
                        self._fail(rec_start, "footer without a data end record")
                    return
                if self.data_end:
                    continue  # the summary section: repeats what the data section held
                if op == _OP_DATA_END:
                    self.data_end = True
                    self.valid_bytes = pos
                    continue
                if op == _OP_CHUNK:
                    items = self._inner(self._decompress(body), rec_start)
                    self.chunks += 1
                else:
                    r = self._parse(op, body)
                    items = iter((r,)) if isinstance(r, tuple) else iter(())
            except _PARSE_ERRORS as exc:
                self._fail(rec_start, f"unreadable record ({exc}) (corrupt)")
                return
            self.valid_bytes = pos
            yield from items


def open_scanner(path: str | Path) -> tuple[BinaryIO, RecordScanner]:
    """Open ``path`` for scanning; one :class:`ConfigError` when it cannot be read or is not MCAP at all."""
    p = Path(path)
    try:
        fh = p.open("rb")
        size = p.stat().st_size
    except OSError as exc:
        raise ConfigError(f"{str(p)!r}: {exc.strerror}") from None
    if size < 8 or fh.read(8) != MAGIC:
        fh.close()
        raise ConfigError(f"{str(p)!r}: not an MCAP file (no MCAP magic at the start)")
    return fh, RecordScanner(fh, size, str(p))


def default_recovered_path(path: str | Path) -> Path:
    p = Path(path)
    return p.with_name(p.stem + ".recovered.mcap")


def recover_recording(path: str | Path, out: str | Path | None = None) -> dict:
    """Rewrite the readable part of ``path`` into ``out`` (default ``<stem>.recovered.mcap``), complete.

    Returns ``{path, out, complete_input, messages, by_topic, first_ns, last_ns, span_s, bytes,
    valid_bytes, discarded_bytes, stop_reason, chunks}`` (times: the messages' log times, ns).
    """
    from mcap.writer import CompressionType, Writer

    src = Path(path)
    dst = Path(out) if out is not None else default_recovered_path(src)
    try:
        same = dst.exists() and dst.resolve() == src.resolve()
    except OSError:
        same = False
    if same:
        raise ConfigError(f"-o {str(dst)!r}: the output must not be the input file")
    fh, sc = open_scanner(src)
    by_topic: dict[str, int] = {}
    first = last = None
    n = 0
    try:
        try:
            outfh = dst.open("wb")
        except OSError as exc:
            raise ConfigError(f"cannot write {str(dst)!r}: {exc.strerror}") from None
        with outfh:
            w = Writer(outfh, chunk_size=1024 * 1024, compression=CompressionType.ZSTD)
            schema_ids: dict[int, int] = {}
            channel_ids: dict[int, int] = {}
            started = False
            n_meta = 0
            for ch, m in sc.messages():
                if not started:
                    h = sc.header
                    w.start(profile=h.profile if h else "", library=((h.library + "; ") if h else "") + "recovered by cbr-teleop")
                    started = True
                    for md in sc.metadata:  # those before the first message stay before it
                        w.add_metadata(md.name, dict(md.metadata))
                    n_meta = len(sc.metadata)
                cid = channel_ids.get(ch.id)
                if cid is None:
                    sid = 0
                    if ch.schema_id:
                        s = sc.schemas.get(ch.schema_id)
                        if s is not None:
                            sid = schema_ids.get(s.id) or w.register_schema(s.name, s.encoding, s.data)
                            schema_ids[s.id] = sid
                    cid = channel_ids[ch.id] = w.register_channel(ch.topic, ch.message_encoding, sid, dict(ch.metadata))
                w.add_message(cid, log_time=m.log_time, data=m.data, publish_time=m.publish_time, sequence=m.sequence)
                by_topic[ch.topic] = by_topic.get(ch.topic, 0) + 1
                first = m.log_time if first is None else min(first, m.log_time)
                last = m.log_time if last is None else max(last, m.log_time)
                n += 1
            if not started:
                h = sc.header
                w.start(profile=h.profile if h else "", library="recovered by cbr-teleop")
            discarded = sc.size - sc.valid_bytes if not sc.complete else 0
            for md in sc.metadata[n_meta:]:
                w.add_metadata(md.name, dict(md.metadata))
            w.add_metadata("recovery", {"source": str(src), "messages": str(n), "bytes": str(sc.size),
                                        "valid_bytes": str(sc.valid_bytes), "discarded_bytes": str(discarded),
                                        "stop_reason": sc.stop_reason or "", "complete_input": str(sc.complete)})
            w.finish()
    finally:
        fh.close()
    if n == 0 and not sc.channels:
        dst.unlink(missing_ok=True)
        raise ConfigError(f"{str(src)!r}: nothing to recover ({sc.stop_reason or 'no channel'})")
    return {"path": str(src), "out": str(dst), "complete_input": sc.complete, "messages": n,
            "by_topic": dict(sorted(by_topic.items())), "first_ns": first, "last_ns": last,
            "span_s": (last - first) * 1e-9 if n else 0.0, "bytes": sc.size, "valid_bytes": sc.valid_bytes,
            "discarded_bytes": 0 if sc.complete else sc.size - sc.valid_bytes, "stop_reason": sc.stop_reason,
            "chunks": sc.chunks}


def format_recovery(r: dict) -> str:
    """One paragraph: what was recovered and what was lost."""
    if r["complete_input"]:
        head = f"{r['path']}: complete file (nothing lost); rewritten to {r['out']}"
    elif r["discarded_bytes"]:
        head = (f"{r['path']}: {r['stop_reason']}; recovered into {r['out']}; lost: the {r['discarded_bytes']} "
                f"bytes after byte {r['valid_bytes']} of {r['bytes']} (an unfinished record)")
    else:
        head = (f"{r['path']}: {r['stop_reason']}; recovered into {r['out']}; lost: no bytes (the file ends "
                f"with a whole record; what the writer had not flushed yet was never written)")
    lines = [head, f"recovered {r['messages']} messages in {r['chunks']} chunks, spanning {r['span_s']:.3f} s"]
    for t, c in sorted(r["by_topic"].items(), key=lambda kv: (kv[0].startswith("/"), kv[0])):  # raw, then derived
        lines.append(f"  {t:<40}{c:>10}")
    return "\n".join(lines)
