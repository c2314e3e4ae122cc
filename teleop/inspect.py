"""``teleop inspect FILE``: topics, message counts, rates, duration and metadata of a recording.

Like ``mcap info``: it reads the summary section when the file has one and
otherwise (a truncated file, e.g. a killed logger) scans the messages it can
read, saying so.  Corrupt or unreadable files give one :class:`ConfigError`.
"""

from __future__ import annotations

import struct
from pathlib import Path

from .errors import ConfigError

__all__ = ["inspect_recording", "format_inspection"]


def inspect_recording(path: str | Path) -> dict:
    """Return ``{path, bytes, summary, start_ns, end_ns, duration_s, messages, topics, metadata}``.

    ``topics`` maps each channel's topic to ``{count, rate_hz, message_encoding}`` (rate over the
    topic's own first-to-last samples); times are the
    recording's log times (ns); ``summary`` is False when the file had no summary section.
    """
    from mcap.exceptions import McapError
    from mcap.reader import make_reader

    p = Path(path)
    try:
        size = p.stat().st_size
        with p.open("rb") as fh:
            try:
                reader = make_reader(fh)
                summary = reader.get_summary()
            except (McapError, struct.error, ValueError, EOFError, KeyError):
                summary = None  # no footer/summary: a truncated file; scan below
            topics: dict[str, dict] = {}
            metadata: dict[str, dict] = {}
            if summary is not None and summary.statistics is not None:
                st = summary.statistics
                for cid, ch in summary.channels.items():
                    topics[ch.topic] = {"count": int(st.channel_message_counts.get(cid, 0)),
                                        "message_encoding": ch.message_encoding}
                start, end = st.message_start_time, st.message_end_time
                for _, ch, m in reader.iter_messages(log_time_order=False):
                    t = topics[ch.topic]
                    t["first_ns"] = min(t.get("first_ns", m.log_time), m.log_time)
                    t["last_ns"] = max(t.get("last_ns", m.log_time), m.log_time)
                try:
                    for m in reader.iter_metadata():
                        metadata[m.name] = dict(m.metadata)
                except (McapError, ValueError, EOFError):
                    pass
            else:
                fh.seek(0)
                from mcap.stream_reader import StreamReader
                from mcap.records import Channel, Message, Metadata

                channels: dict[int, Channel] = {}
                start = end = None
                try:
                    for rec in StreamReader(fh, skip_magic=False).records:
                        if isinstance(rec, Channel):
                            channels[rec.id] = rec
                            topics.setdefault(rec.topic, {"count": 0, "message_encoding": rec.message_encoding})
                        elif isinstance(rec, Message):
                            ch = channels.get(rec.channel_id)
                            if ch is not None:
                                t = topics[ch.topic]
                                t["count"] += 1
                                t["first_ns"] = min(t.get("first_ns", rec.log_time), rec.log_time)
                                t["last_ns"] = max(t.get("last_ns", rec.log_time), rec.log_time)
                            start = rec.log_time if start is None else min(start, rec.log_time)
                            end = rec.log_time if end is None else max(end, rec.log_time)
                        elif isinstance(rec, Metadata):
                            metadata[rec.name] = dict(rec.metadata)
                except (McapError, struct.error, ValueError, EOFError, KeyError):
                    pass  # a truncated tail: report what could be read
                if not channels:
                    raise ConfigError(f"{str(p)!r}: not a readable MCAP file (no channel found)")
    except OSError as exc:
        raise ConfigError(f"{str(p)!r}: {exc.strerror}") from None
    except (McapError, struct.error, ValueError, EOFError) as exc:
        raise ConfigError(f"{str(p)!r}: not a readable MCAP file ({type(exc).__name__}: {exc})") from None
    duration = (end - start) * 1e-9 if start is not None and end is not None else 0.0
    for t in topics.values():
        # each topic's rate over its own first-to-last samples (a node may start later or stop earlier)
        span = (t.pop("last_ns", 0) - t.pop("first_ns", 0)) * 1e-9
        t["rate_hz"] = (t["count"] - 1) / span if span > 0 and t["count"] > 1 else 0.0
    return {
        "path": str(p),
        "bytes": size,
        "summary": summary is not None,
        "start_ns": start,
        "end_ns": end,
        "duration_s": duration,
        "messages": sum(t["count"] for t in topics.values()),
        "topics": dict(sorted(topics.items())),
        "metadata": metadata,
    }


def format_inspection(info: dict) -> str:
    lines = [
        f"file      {info['path']} ({info['bytes'] / 1e6:.2f} MB)"
        + ("" if info["summary"] else "  [no summary section: truncated? read what was there]"),
        f"duration  {info['duration_s']:.3f} s, {info['messages']} messages",
        f"{'topic':<40}{'messages':>10}{'rate Hz':>10}  encoding",
    ]
    for name, t in info["topics"].items():
        lines.append(f"{name:<40}{t['count']:>10}{t['rate_hz']:>10.1f}  {t['message_encoding']}")
    for name, md in info["metadata"].items():
        shown = (f"{k}={v}" if "\n" not in v and len(v) <= 80 else f"{k}=<{len(v.splitlines())} lines>"
                 for k, v in md.items())
        lines.append(f"metadata  {name}: " + ", ".join(shown))
    return "\n".join(lines)
