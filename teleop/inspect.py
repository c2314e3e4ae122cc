"""``teleop inspect FILE``: topics, message counts, rates, duration, schemas and metadata of a recording.

Like ``mcap info``.  The file is read record by record (:class:`teleop.recover.RecordScanner`), so
a truncated file (a killed logger: no summary section) is reported as far as it can be read, and
says so; a file that is not MCAP at all, or has no readable channel, is one :class:`ConfigError`.
"""

from __future__ import annotations

from pathlib import Path

from .errors import ConfigError
from .recorder import is_derived_topic
from .recover import open_scanner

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
    topics: dict[str, dict] = {}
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
    for ch in sc.channels.values():
        schema = sc.schemas.get(ch.schema_id)
        first, last, count = span.get(ch.topic, (0, 0, 0))
        dt = (last - first) * 1e-9
        topics[ch.topic] = {"count": count, "rate_hz": (count - 1) / dt if dt > 0 and count > 1 else 0.0,
                            "message_encoding": ch.message_encoding,
                            "schema": schema.name if schema else "", "schema_encoding": schema.encoding if schema else "",
                            "derived": is_derived_topic(ch.topic)}
    raw = {k: v for k, v in topics.items() if not v["derived"]}
    return {
        "path": str(p),
        "bytes": sc.size,
        "summary": sc.complete,
        "damaged": sc.stop_reason,
        "start_ns": start,
        "end_ns": end,
        "duration_s": (end - start) * 1e-9 if start is not None else 0.0,
        "messages": sum(t["count"] for t in raw.values()),
        "derived_messages": sum(t["count"] for k, t in topics.items() if k not in raw),
        "topics": dict(sorted(raw.items())),
        "derived_topics": dict(sorted((k, v) for k, v in topics.items() if k not in raw)),
        "metadata": {m.name: dict(m.metadata) for m in sc.metadata},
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
