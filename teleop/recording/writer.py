"""Writing recordings: :class:`RecordingWriter`, every message of ``cbr/<robot>/**`` into an MCAP stream.

What a recording holds (docs/messages.md, "Recording"; the channels: :mod:`teleop.recording.channels`):

* **Raw channels**, one per key expression (``cbr/<robot>/<topic>``), registered when the key's first
  message arrives: the payloads **unchanged** (byte-identical to what was published, which is what
  ``teleop replay`` republishes), binary topics with their byte layout as schema, the slave's status as
  ``json``.  ``log_time`` is the logger's receive time, ``publish_time`` the sender's ``t_send_ns`` (both
  CLOCK_MONOTONIC, ns), ``sequence`` the message's seq (low 32 bits).
* **Derived channels** (topics starting with ``/``), JSON with JSON Schemas, so that generic MCAP
  readers and Foxglove show the data: ``/decoded/<topic>`` and Foxglove's ``foxglove.PoseInFrame`` and
  ``foxglove.FrameTransforms``.  They are **decimated** to at most ``DERIVED_MAX_HZ`` per source key (the
  1 kHz topics would otherwise triple the file and the logger's CPU); the raw channels keep every message.

Chunks are zstd-compressed, closed when they reach ``CHUNK_BYTES`` or ``FLUSH_INTERVAL_S`` after the
last flush, whichever comes first, and handed to the OS at once: a writer killed with SIGKILL leaves
every message written more than ``FLUSH_INTERVAL_S`` before the kill readable (``teleop recover``
rewrites such a file into a complete one).  :meth:`RecordingWriter.finish` writes the summary section.
The records are those of :mod:`teleop.recording.format`.
"""

from __future__ import annotations

import math
import struct
import time
from typing import BinaryIO

import zstandard

import cbr
import teleop.messages as msg
from teleop.errors import ConfigError, DecodeError
from teleop.recording.channels import (
    BINARY_ENCODING,
    DECODED_SCHEMAS,
    DECODERS,
    DERIVED_META_KEY,
    FOXGLOVE_FRAME_TRANSFORMS,
    FOXGLOVE_POSE_IN_FRAME,
    FOXGLOVE_POSES,
    JSON_SCHEMA_DIALECT,
    LAYOUT_KINDS,
    LAYOUT_SCHEMA_ENCODING,
    STATUS_SCHEMA,
    TF_TOPIC,
    compact_json,
    decoded_message,
    frame_transforms_json,
    layout_schema,
    pose_in_frame_json,
)
from teleop.recording.format import (
    CHANNEL_U64,
    CHUNK_INDEX_HEAD,
    MAGIC,
    MESSAGE_HEAD,
    MESSAGE_INDEX_HEAD,
    MESSAGE_RECORD_HEAD,
    METADATA_INDEX_HEAD,
    OP_CHANNEL,
    OP_CHUNK_INDEX,
    OP_DATA_END,
    OP_HEADER,
    OP_MESSAGE,
    OP_MESSAGE_INDEX,
    OP_METADATA,
    OP_METADATA_INDEX,
    OP_SCHEMA,
    OP_STATISTICS,
    OP_SUMMARY_OFFSET,
    STATISTICS_HEAD,
    SUMMARY_OFFSET,
    U16,
    U32,
    U64,
    encode_chunk,
    encode_footer,
    encode_map,
    encode_record,
    encode_string,
)
from teleop.transport import TOPIC_BASE_CMD, TOPIC_MASTER, TOPIC_Q_CMD, TOPIC_STATE, TOPIC_STATUS, TOPIC_TRACKER

__all__ = ["CHUNK_BYTES", "FLUSH_INTERVAL_S", "DERIVED_MAX_HZ", "RecordingWriter"]

#: A chunk is closed when its uncompressed records exceed this many bytes ...
CHUNK_BYTES = 64 * 1024
#: ... or this long (s) after the last flush, whichever comes first (a SIGKILL loses at most this much).
FLUSH_INTERVAL_S = 0.05
#: Derived (decoded / Foxglove) messages per source key, at most this rate (Hz); 0 turns them off.
DERIVED_MAX_HZ = 100.0

#: The binary topics of the pipeline and their kinds (other topics: by the payload's header).
_KNOWN_BINARY = {TOPIC_MASTER: msg.MessageKind.MASTER, TOPIC_Q_CMD: msg.MessageKind.COMMAND,
                 TOPIC_BASE_CMD: msg.MessageKind.COMMAND, TOPIC_STATE: msg.MessageKind.STATE,
                 TOPIC_TRACKER: msg.MessageKind.TRACKER}


# ------------------------------------------------------------------ MCAP records (a lean chunked writer)

class _ChunkedMcapWriter:
    """MCAP (spec v0) with zstd chunks, message indexes and a full summary section, in few Python calls
    per message: a message is one ``struct.pack`` appended to the open chunk (mcap's own ``Writer``
    builds each record field by field: 3.5 us a message, which with the derived channels would not
    reach 100 k raw messages/s).  The output is read by ``mcap.reader`` (tests check it with CRCs on)."""

    def __init__(self, fh: BinaryIO, library: str, chunk_bytes: int):
        self._fh = fh
        self._zstd = zstandard.ZstdCompressor(level=3)
        self._chunk_bytes = chunk_bytes
        self._pos = 0
        self._schemas: list[bytes] = []
        self._channels: list[bytes] = []
        self._meta_index: list[bytes] = []
        self._chunk_index: list[bytes] = []
        self._counts: dict[int, int] = {}
        self._n = self._n_meta = self._n_chunks = 0
        self._t_min = self._t_max = None
        self._buf = bytearray()
        self._index: dict[int, list[int]] = {}
        self._c_min = self._c_max = 0
        self._c_msgs = 0
        self._out(MAGIC + encode_record(OP_HEADER, encode_string("") + encode_string(library)))

    def _out(self, b: bytes) -> None:
        self._fh.write(b)
        self._pos += len(b)

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        rec = encode_record(OP_METADATA, encode_string(name) + encode_map(data))
        self._meta_index.append(encode_record(OP_METADATA_INDEX, METADATA_INDEX_HEAD.pack(self._pos, len(rec))
                                              + encode_string(name)))
        self._n_meta += 1
        self._out(rec)

    def register_schema(self, name: str, encoding: str, data: bytes) -> int:
        sid = len(self._schemas) + 1
        rec = encode_record(OP_SCHEMA, U16.pack(sid) + encode_string(name) + encode_string(encoding)
                            + U32.pack(len(data)) + data)
        self._schemas.append(rec)
        self._buf += rec  # in the chunk, before the messages that use it
        return sid

    def register_channel(self, topic: str, message_encoding: str, schema_id: int, metadata: dict[str, str]) -> int:
        cid = len(self._channels) + 1
        rec = encode_record(OP_CHANNEL, U16.pack(cid) + U16.pack(schema_id) + encode_string(topic)
                            + encode_string(message_encoding) + encode_map(metadata))
        self._channels.append(rec)
        self._counts[cid] = 0
        self._buf += rec
        return cid

    def add_message(self, cid: int, log_time: int, data: bytes, publish_time: int, sequence: int) -> None:
        buf = self._buf
        idx = self._index.get(cid)
        if idx is None:
            idx = self._index[cid] = []
        idx.append(log_time)
        idx.append(len(buf))
        buf += MESSAGE_RECORD_HEAD.pack(OP_MESSAGE, MESSAGE_HEAD.size + len(data), cid, sequence, log_time,
                                        publish_time)
        buf += data
        self._counts[cid] += 1
        if self._c_msgs == 0:
            self._c_min = self._c_max = log_time
        elif log_time < self._c_min:
            self._c_min = log_time
        elif log_time > self._c_max:
            self._c_max = log_time
        self._c_msgs += 1
        if len(buf) > self._chunk_bytes:
            self.end_chunk()

    def end_chunk(self) -> None:
        """Write the open chunk (if it holds a message) and its message indexes."""
        if self._c_msgs == 0:
            return
        raw = bytes(self._buf)
        comp = self._zstd.compress(raw)
        start = self._pos
        self._out(encode_chunk(raw, comp, "zstd", self._c_min, self._c_max))
        chunk_len = self._pos - start
        offsets, parts, off = [], [], self._pos
        for cid, idx in self._index.items():
            rec = encode_record(OP_MESSAGE_INDEX, MESSAGE_INDEX_HEAD.pack(cid, 8 * len(idx))
                                + struct.pack(f"<{len(idx)}Q", *idx))
            offsets.append(CHANNEL_U64.pack(cid, off))
            off += len(rec)
            parts.append(rec)
        mi = b"".join(parts)
        self._out(mi)
        index = CHUNK_INDEX_HEAD.pack(self._c_min, self._c_max, start, chunk_len, CHANNEL_U64.size * len(offsets))
        index += b"".join(offsets) + U64.pack(len(mi)) + encode_string("zstd")
        index += U64.pack(len(comp)) + U64.pack(len(raw))
        self._chunk_index.append(encode_record(OP_CHUNK_INDEX, index))
        self._n += self._c_msgs
        self._t_min = self._c_min if self._t_min is None else min(self._t_min, self._c_min)
        self._t_max = self._c_max if self._t_max is None else max(self._t_max, self._c_max)
        self._n_chunks += 1
        self._buf = bytearray()
        self._index = {}
        self._c_msgs = 0

    def flush(self) -> None:
        """End the open chunk and hand everything written to the OS (no fsync: a killed process keeps it)."""
        self.end_chunk()
        self._fh.flush()

    def finish(self) -> None:
        """Data end, the summary section (schemas, channels, statistics, chunk and metadata indexes, offsets),
        the footer."""
        self.end_chunk()
        self._out(encode_record(OP_DATA_END, U32.pack(0)))  # data section CRC: not computed
        summary_start = self._pos
        groups = []
        stats = (STATISTICS_HEAD.pack(self._n, len(self._schemas), len(self._channels), 0, self._n_meta,
                                      self._n_chunks, self._t_min or 0, self._t_max or 0,
                                      CHANNEL_U64.size * len(self._counts))
                 + b"".join(CHANNEL_U64.pack(c, n) for c, n in self._counts.items()))
        off = summary_start
        for op, recs in ((OP_SCHEMA, self._schemas), (OP_CHANNEL, self._channels),
                         (OP_STATISTICS, [encode_record(OP_STATISTICS, stats)]), (OP_CHUNK_INDEX, self._chunk_index),
                         (OP_METADATA_INDEX, self._meta_index)):
            if recs:
                b = b"".join(recs)
                groups.append((op, off, b))
                off += len(b)
        summary = b"".join(g[2] for g in groups)
        offsets = b"".join(encode_record(OP_SUMMARY_OFFSET, SUMMARY_OFFSET.pack(op, start, len(b)))
                           for op, start, b in groups)
        offset_start = summary_start + len(summary)
        summary += offsets
        self._out(summary + encode_footer(summary_start, offset_start, summary))
        self._fh.flush()


# ------------------------------------------------------------------ the writer

class RecordingWriter:
    """Raw and derived channels into an MCAP stream (see the module docstring); not thread-safe.

    ``write(key, payload, log_time_ns)`` records one message; ``maybe_flush(now_ns)`` closes the chunk
    when ``flush_interval_s`` has passed since the last flush; ``finish()`` writes the summary section.
    ``counts`` holds the raw messages written per topic (the key without the prefix).
    """

    def __init__(self, fh: BinaryIO, prefix: str, metadata: dict[str, dict[str, str]] | None = None,
                 derived_max_hz: float = DERIVED_MAX_HZ, flush_interval_s: float = FLUSH_INTERVAL_S,
                 chunk_bytes: int = CHUNK_BYTES):
        if not (derived_max_hz >= 0 and math.isfinite(derived_max_hz)):
            raise ConfigError(f"derived_max_hz = {derived_max_hz!r}: expected a finite rate >= 0 Hz")
        self.prefix = prefix
        self._w = _ChunkedMcapWriter(fh, f"cbr-teleop {cbr.__version__}", chunk_bytes)
        for name, record in (metadata or {}).items():
            self._w.add_metadata(name, record)
        self._w.flush()  # header and metadata on disk before the first message
        self._schemas: dict[tuple, int] = {}
        self._channels: dict[str, tuple] = {}
        self._derived: dict[str, int] = {}
        self._last_derived: dict[str, int] = {}
        self._period_ns = int(1e9 / derived_max_hz) if derived_max_hz > 0 else 0
        self._flush_ns = int(flush_interval_s * 1e9)
        self._last_flush = time.monotonic_ns()
        self._dirty = False
        self.counts: dict[str, int] = {}
        self.derived_counts: dict[str, int] = {}
        self.undecodable: dict[str, int] = {}
        self.flushes = 0

    def _schema(self, name: str, encoding: str, data: bytes) -> int:
        k = (name, encoding)
        sid = self._schemas.get(k)
        if sid is None:
            sid = self._schemas[k] = self._w.register_schema(name, encoding, data)
        return sid

    def _register(self, key: str, payload: bytes) -> tuple:
        topic = key[len(self.prefix) + 1:] if key.startswith(self.prefix + "/") else key
        kind = _KNOWN_BINARY.get(topic)
        if kind is None and topic != TOPIC_STATUS and payload[:1] != b"{" and len(payload) >= msg.HEADER.size:
            kind = payload[1] if payload[1] in LAYOUT_KINDS else None
        if topic == TOPIC_STATUS or (kind is None and payload[:1] == b"{"):
            status = topic == TOPIC_STATUS
            sid = self._schema(STATUS_SCHEMA["title"] if status else "json", "jsonschema",
                               compact_json(STATUS_SCHEMA if status else {"$schema": JSON_SCHEMA_DIALECT}))
            cid = self._w.register_channel(key, "json", sid, {"cbr.topic": topic})
            ch = (cid, None, topic, False)
        else:
            name, data = layout_schema(kind if kind is not None else (payload[1] if len(payload) > 1 else 0))
            sid = self._schema(name, LAYOUT_SCHEMA_ENCODING, data)
            cid = self._w.register_channel(key, BINARY_ENCODING, sid,
                                           {"cbr.topic": topic, "cbr.docs": "docs/messages.md"})
            ch = (cid, kind, topic, True)
        self._channels[key] = ch
        self.counts.setdefault(topic, 0)
        return ch

    def _derived_channel(self, topic: str, schema: dict, source: str) -> int:
        cid = self._derived.get(topic)
        if cid is None:
            sid = self._schema(schema["title"], "jsonschema", compact_json(schema))
            cid = self._derived[topic] = self._w.register_channel(
                topic, "json", sid, {DERIVED_META_KEY: source, "cbr.max_rate_hz": f"{1e9 / self._period_ns:g}"})
            self.derived_counts[topic] = 0
        return cid

    def _derive(self, key: str, kind: int, topic: str, payload: bytes, t: int) -> None:
        try:
            m = DECODERS[kind](payload)
        except DecodeError:
            self.undecodable[topic] = self.undecodable.get(topic, 0) + 1
            return
        d, pose, stamp = decoded_message(kind, m)
        add = self._w.add_message
        dtopic = "/decoded/" + topic
        add(self._derived_channel(dtopic, DECODED_SCHEMAS[kind], key), t, compact_json(d), t, 0)
        self.derived_counts[dtopic] += 1
        fg = FOXGLOVE_POSES.get(topic)
        if fg is None:
            return
        ptopic, frame, child = fg
        position, quaternion = pose  # finite: the decoders reject anything else
        add(self._derived_channel(ptopic, FOXGLOVE_POSE_IN_FRAME, key), t,
            pose_in_frame_json(stamp, frame, position, quaternion), t, 0)
        self.derived_counts[ptopic] += 1
        if child is not None:
            add(self._derived_channel(TF_TOPIC, FOXGLOVE_FRAME_TRANSFORMS, key), t,
                frame_transforms_json(stamp, frame, child, position, quaternion), t, 0)
            self.derived_counts[TF_TOPIC] += 1

    def write(self, key: str, payload: bytes, log_time_ns: int) -> None:
        """Record one message received at ``log_time_ns`` (CLOCK_MONOTONIC ns) on ``key``, payload unchanged."""
        ch = self._channels.get(key)
        if ch is None:
            ch = self._register(key, payload)
        cid, kind, topic, binary = ch
        seq, t_send = 0, log_time_ns
        if binary:  # any binary message (a kind this version does not know too) has the common header
            if len(payload) >= msg.HEADER.size:
                _, _, _, seq, t_send = msg.HEADER.unpack_from(payload, 0)
        elif topic == TOPIC_STATUS:
            try:
                st = msg.decode_status(payload)
                seq, t_send = st.seq, st.t_send_ns
            except DecodeError:
                self.undecodable[topic] = self.undecodable.get(topic, 0) + 1
        self._w.add_message(cid, log_time_ns, payload, t_send, seq & 0xFFFFFFFF)
        self.counts[topic] += 1
        self._dirty = True
        if kind is not None and self._period_ns and kind in DECODERS:
            last = self._last_derived.get(key)
            if last is None or log_time_ns - last >= self._period_ns:
                self._last_derived[key] = log_time_ns
                self._derive(key, kind, topic, payload, log_time_ns)

    def maybe_flush(self, now_ns: int | None = None) -> bool:
        """Close the open chunk and hand it to the OS if ``flush_interval_s`` has passed; True if it did."""
        now = time.monotonic_ns() if now_ns is None else now_ns
        if not self._dirty or now - self._last_flush < self._flush_ns:
            return False
        self.flush(now)
        return True

    def flush(self, now_ns: int | None = None) -> None:
        self._w.flush()
        self._last_flush = time.monotonic_ns() if now_ns is None else now_ns
        self._dirty = False
        self.flushes += 1

    def finish(self) -> None:
        """Close the last chunk and write the summary section (statistics, indexes) and the footer."""
        self._w.finish()


