"""The MCAP container (specification v0) at the byte level: magic, opcodes, record layouts, chunks, CRCs.

The one definition of the format that :mod:`teleop.recording.writer` writes and
:mod:`teleop.recording.reader` (and through it :mod:`teleop.recording.samples`) reads.  A file is
:data:`MAGIC`, records, :data:`MAGIC`; a record is ``opcode u8, body length u64, body``
(:data:`RECORD_HEAD`); integers are little-endian, a string is ``u32 byte length, UTF-8``, a map is
``u32 byte length, key/value strings``.  The fixed parts of the record bodies are the :class:`struct.Struct`
layouts below (``..._HEAD``: what follows them is said next to each).  A chunk holds records compressed
as one block (zstd, lz4 or none) with the CRC-32 of the uncompressed records (0: not computed); the
footer's CRC covers the summary section and the footer's own fields before it.
"""

from __future__ import annotations

import struct
import zlib

import lz4.frame
import zstandard

__all__ = [
    "MAGIC", "OPCODES", "OP_HEADER", "OP_FOOTER", "OP_SCHEMA", "OP_CHANNEL", "OP_MESSAGE", "OP_CHUNK",
    "OP_MESSAGE_INDEX", "OP_CHUNK_INDEX", "OP_ATTACHMENT", "OP_ATTACHMENT_INDEX", "OP_STATISTICS", "OP_METADATA",
    "OP_METADATA_INDEX", "OP_SUMMARY_OFFSET", "OP_DATA_END",
    "RECORD_HEAD", "MESSAGE_HEAD", "MESSAGE_RECORD_HEAD", "CHANNEL_HEAD", "CHUNK_HEAD", "FOOTER", "FOOTER_BYTES",
    "STATISTICS_HEAD", "CHUNK_INDEX_HEAD", "METADATA_INDEX_HEAD", "MESSAGE_INDEX_HEAD", "SUMMARY_OFFSET",
    "CHANNEL_U64", "U16", "U32", "U64", "MAX_CHUNK_BYTES",
    "encode_string", "encode_map", "encode_record", "encode_chunk", "encode_footer",
    "read_string", "decode_footer", "ChunkDecompressor",
]

MAGIC = b"\x89MCAP0\r\n"

OP_HEADER = 0x01
OP_FOOTER = 0x02
OP_SCHEMA = 0x03
OP_CHANNEL = 0x04
OP_MESSAGE = 0x05
OP_CHUNK = 0x06
OP_MESSAGE_INDEX = 0x07
OP_CHUNK_INDEX = 0x08
OP_ATTACHMENT = 0x09
OP_ATTACHMENT_INDEX = 0x0A
OP_STATISTICS = 0x0B
OP_METADATA = 0x0C
OP_METADATA_INDEX = 0x0D
OP_SUMMARY_OFFSET = 0x0E
OP_DATA_END = 0x0F
#: The opcodes of specification v0 (a reader treats any other as corruption: these files have no extensions).
OPCODES = frozenset(range(OP_HEADER, OP_DATA_END + 1))

#: Every record: opcode, body length (then the body).
RECORD_HEAD = struct.Struct("<BQ")
#: Message body: channel id, sequence, log time (ns), publish time (ns) (then the data, to the record's end).
MESSAGE_HEAD = struct.Struct("<HIQQ")
#: A whole message record up to its data: :data:`RECORD_HEAD` then :data:`MESSAGE_HEAD` (the writer's one pack).
MESSAGE_RECORD_HEAD = struct.Struct("<BQHIQQ")
#: Channel body: id, schema id, topic byte length (then the topic, the message encoding string, the metadata map).
CHANNEL_HEAD = struct.Struct("<HHI")
#: Chunk body: message start time, message end time, uncompressed size, uncompressed CRC-32 (then the
#: compression string, the records' byte length u64, the records).
CHUNK_HEAD = struct.Struct("<QQQI")
#: Footer body: summary start, summary offset start (0: none), summary CRC-32.
FOOTER = struct.Struct("<QQI")
#: A complete file's last bytes: the footer record and the closing magic.
FOOTER_BYTES = RECORD_HEAD.size + FOOTER.size + len(MAGIC)
#: Statistics body: message, schema, channel, attachment, metadata and chunk counts, message start and end
#: times, byte length of the channel message counts (then those, :data:`CHANNEL_U64` each).
STATISTICS_HEAD = struct.Struct("<QHIIIIQQI")
#: Chunk index body: message start and end times, chunk start offset, chunk length, byte length of the
#: message index offsets (then those, :data:`CHANNEL_U64` each, the message index length u64, the
#: compression string, compressed size u64, uncompressed size u64).
CHUNK_INDEX_HEAD = struct.Struct("<QQQQI")
#: Metadata index body: offset, length of the metadata record (then its name).
METADATA_INDEX_HEAD = struct.Struct("<QQ")
#: Message index body: channel id, byte length of the entries (then ``log time u64, offset u64`` pairs).
MESSAGE_INDEX_HEAD = struct.Struct("<HI")
#: Summary offset body: opcode of the group, its start, its length.
SUMMARY_OFFSET = struct.Struct("<BQQ")
#: One entry of a channel id -> u64 map (message index offsets, channel message counts).
CHANNEL_U64 = struct.Struct("<HQ")
U16 = struct.Struct("<H")
U32 = struct.Struct("<I")
U64 = struct.Struct("<Q")

#: A chunk claiming more uncompressed bytes than this is treated as corrupt.
MAX_CHUNK_BYTES = 256 * 1024 * 1024


def encode_string(s: str) -> bytes:
    b = s.encode()
    return U32.pack(len(b)) + b


def encode_map(d: dict[str, str]) -> bytes:
    body = b"".join(encode_string(k) + encode_string(v) for k, v in d.items())
    return U32.pack(len(body)) + body


def encode_record(op: int, body: bytes) -> bytes:
    return RECORD_HEAD.pack(op, len(body)) + body


def encode_chunk(records: bytes, compressed: bytes, compression: str, start_ns: int, end_ns: int) -> bytes:
    """The chunk record of ``records`` (uncompressed, their CRC-32 taken here) stored as ``compressed``."""
    body = (CHUNK_HEAD.pack(start_ns, end_ns, len(records), zlib.crc32(records)) + encode_string(compression)
            + U64.pack(len(compressed)))
    return RECORD_HEAD.pack(OP_CHUNK, len(body) + len(compressed)) + body + compressed


def encode_footer(summary_start: int, summary_offset_start: int, summary: bytes) -> bytes:
    """The footer record after the summary section ``summary`` (CRC over it and the footer's fields), then the magic."""
    head = RECORD_HEAD.pack(OP_FOOTER, FOOTER.size) + U64.pack(summary_start) + U64.pack(summary_offset_start)
    return head + U32.pack(zlib.crc32(head, zlib.crc32(summary))) + MAGIC


def read_string(buf, off: int) -> tuple[str, int]:
    """The string at ``off`` of ``buf`` (invalid UTF-8 replaced) and the offset after it; ValueError past the end."""
    (n,) = U32.unpack_from(buf, off)
    if off + 4 + n > len(buf):
        raise ValueError(f"a string of {n} bytes past the end of its record at {off}")
    return bytes(buf[off + 4:off + 4 + n]).decode("utf-8", "replace"), off + 4 + n


def decode_footer(tail: bytes) -> tuple[int, int, int] | None:
    """``(summary start, summary offset start, summary CRC)`` if ``tail`` (the file's last :data:`FOOTER_BYTES`)
    is a footer record and the magic, else None."""
    if (len(tail) != FOOTER_BYTES or tail[-len(MAGIC):] != MAGIC
            or RECORD_HEAD.unpack_from(tail, 0) != (OP_FOOTER, FOOTER.size)):
        return None
    return FOOTER.unpack_from(tail, RECORD_HEAD.size)


class ChunkDecompressor:
    """``decompress(body)``: the records of a chunk record's body, decompressed, their size and CRC checked.

    Raises ValueError (with what is wrong) on a chunk that does not parse, claims more than ``max_bytes``
    uncompressed, uses an unknown compression, does not decompress to its size, or fails its CRC.  One
    instance per reader (its zstd context is reused: not thread-safe).
    """

    def __init__(self, max_bytes: int = MAX_CHUNK_BYTES):
        self.max_bytes = max_bytes
        self._zstd = zstandard.ZstdDecompressor()

    def __call__(self, body) -> bytes:
        if len(body) < CHUNK_HEAD.size + 4:
            raise ValueError(f"a chunk record of {len(body)} bytes, shorter than its header")
        _, _, usize, crc = CHUNK_HEAD.unpack_from(body, 0)
        comp, off = read_string(body, CHUNK_HEAD.size)
        if off + 8 > len(body):
            raise ValueError("a chunk header cut short")
        (dlen,) = U64.unpack_from(body, off)
        off += 8
        if dlen != len(body) - off:
            raise ValueError(f"chunk data of {dlen} bytes in a record of {len(body) - off}")
        if usize > self.max_bytes:
            raise ValueError(f"chunk claims {usize} uncompressed bytes (at most {self.max_bytes})")
        data = body[off:]
        if comp == "zstd":
            try:
                raw = self._zstd.decompress(data, max_output_size=max(usize, 1))
            except zstandard.ZstdError as exc:
                raise ValueError(f"zstd: {exc}") from None
        elif comp == "lz4":
            try:
                raw = lz4.frame.decompress(data)
            except RuntimeError as exc:
                raise ValueError(f"lz4: {exc}") from None
        elif comp == "":
            raw = bytes(data)
        else:
            raise ValueError(f"unknown chunk compression {comp!r}")
        if len(raw) != usize:
            raise ValueError(f"chunk decompressed to {len(raw)} bytes, its record says {usize}")
        if crc and zlib.crc32(raw) != crc:
            raise ValueError("chunk CRC mismatch")
        return raw
