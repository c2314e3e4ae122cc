"""``teleop inspect FILE``: topics, message counts, rates, duration, schemas and metadata of a recording.

Like ``mcap info``: a complete file is described from its summary section (statistics, channels,
schemas, metadata indexes) and the chunks' message indexes (per-topic first and last times) without
decompressing a chunk; a file without a usable summary (a killed logger, a damaged summary) is read
record by record (:class:`teleop.recording.reader.RecordScanner`) as far as it can be, and says so.  A file
that is not MCAP at all, or has no readable channel, is one :class:`ConfigError`.
"""

from __future__ import annotations

from pathlib import Path

from teleop.errors import ConfigError
from teleop.recording import is_derived_topic, open_scanner, read_summary
from teleop.recording.reader import channel_spans, read_metadata

__all__ = ["inspect_recording", "format_inspection"]


def inspect_recording(path: str | Path) -> dict:
    """Return ``{path, bytes, summary, damaged, start_ns, end_ns, duration_s, messages, topics, metadata}``.

    ``topics`` maps each channel's topic to ``{count, rate_hz, message_encoding, schema, schema_encoding,
    derived}`` (rate over the topic's own first-to-last samples); times are the recording's log times
    (ns); ``summary`` is False when the file had no summary section (truncated), ``damaged`` is None or
    where and why the readable part ends.
    """
    p = Path(path)
    fh, sc = open_scanner(p)
    try:
        fast = _from_summary(p, fh, sc.size)
    except OSError as exc:
        fh.close()
        raise ConfigError(f"{str(p)!r}: {exc.strerror}") from None
    if fast is not None:
        fh.close()
        return fast
    span: dict[str, list[int]] = {}
    start = end = None
    try:
        for ch, m in sc.messages():
            t = m.log_time
            s = span.get(ch.topic)
            if s is None:
                span[ch.topic] = [t, t, 1]
            else:
                if t < s[0]:
                    s[0] = t
                if t > s[1]:
                    s[1] = t
                s[2] += 1
            if start is None or t < start:
                start = t
            if end is None or t > end:
                end = t
    except OSError as exc:
        raise ConfigError(f"{str(p)!r}: {exc.strerror}") from None
    finally:
        fh.close()
    if not sc.channels:
        raise ConfigError(f"{str(p)!r}: not a readable MCAP recording (no channel found; {sc.stop_reason})")
    return _result(p, sc.size, sc.complete, sc.stop_reason, sc.channels, sc.schemas, span, start, end,
                   sc.metadata)


def _from_summary(p: Path, fh, size: int) -> dict | None:
    """The description from the summary section and the message indexes, or None (no usable summary)."""
    s = read_summary(fh, size)
    if s is None:
        return None
    spans = channel_spans(fh, size, s)
    md = read_metadata(fh, size, s)
    counts = s.statistics.channel_message_counts
    if spans is None or md is None or any(counts.get(c, 0) and c not in spans for c in s.channels):
        return None
    span = {s.channels[c].topic: [a, b, int(counts.get(c, 0))] for c, (a, b) in spans.items() if c in s.channels}
    st = s.statistics
    start, end = (st.message_start_time, st.message_end_time) if st.message_count else (None, None)
    return _result(p, size, True, None, s.channels, s.schemas, span, start, end, md)


def _result(p: Path, size: int, complete: bool, damaged, channels, schemas, span, start, end, metadata) -> dict:
    topics: dict[str, dict] = {}
    for ch in channels.values():
        schema = schemas.get(ch.schema_id)
        first, last, count = span.get(ch.topic, (0, 0, 0))
        dt = (last - first) * 1e-9
        topics[ch.topic] = {"count": count, "rate_hz": (count - 1) / dt if dt > 0 and count > 1 else 0.0,
                            "message_encoding": ch.message_encoding, "schema": schema.name if schema else "",
                            "schema_encoding": schema.encoding if schema else "",
                            "derived": is_derived_topic(ch.topic)}
    raw = {k: v for k, v in topics.items() if not v["derived"]}
    return {
        "path": str(p),
        "bytes": size,
        "summary": complete,
        "damaged": damaged,
        "start_ns": start,
        "end_ns": end,
        "duration_s": (end - start) * 1e-9 if start is not None else 0.0,
        "messages": sum(t["count"] for t in raw.values()),
        "derived_messages": sum(t["count"] for k, t in topics.items() if k not in raw),
        "topics": dict(sorted(raw.items())),
        "derived_topics": dict(sorted((k, v) for k, v in topics.items() if k not in raw)),
        "metadata": {m.name: dict(m.metadata) for m in metadata},
    }


def format_inspection(info: dict) -> str:
    lines = [
        f"file      {info['path']} ({info['bytes'] / 1e6:.2f} MB)"
        + ("" if info["summary"] else f"  [no summary section: {info['damaged']}; shown: what could be read; "
                                      f"`teleop recover` rewrites it]"),
        f"duration  {info['duration_s']:.3f} s, {info['messages']} messages (+ {info['derived_messages']} derived)",
        f"{'topic':<40}{'messages':>10}{'rate Hz':>10}  encoding / schema",
    ]
    for name, t in list(info["topics"].items()) + list(info["derived_topics"].items()):
        lines.append(f"{name:<40}{t['count']:>10}{t['rate_hz']:>10.1f}  {t['message_encoding']} / "
                     f"{t['schema'] or '-'} ({t['schema_encoding'] or 'none'})")
    for name, md in info["metadata"].items():
        shown = (f"{k}={v}" if "\n" not in v and len(v) <= 80 else f"{k}=<{len(v.splitlines())} lines>"
                 for k, v in md.items())
        lines.append(f"metadata  {name}: " + ", ".join(shown))
    return "\n".join(lines)
