"""``teleop recover FILE [-o OUT]``: rewrite the readable part of a recording into a complete file.

:func:`recover_recording` reads a file (typically one left by a killed logger: no summary, a cut last
chunk) through :class:`teleop.recording.reader.RecordScanner` and writes what it could read into a
complete MCAP file with a summary section (mcap's own writer): the same schemas, channels, metadata
and messages (payloads and times unchanged), plus a ``recovery`` metadata record.  Its result is the
command's JSON (``--json``); :func:`format_recovery` is the text report: how much was lost (messages
recovered, their time span, bytes discarded).
"""

from __future__ import annotations

from pathlib import Path

from mcap.writer import CompressionType, Writer

from teleop.errors import ConfigError
from teleop.recording import is_derived_topic, open_scanner

__all__ = ["recover_recording", "format_recovery", "default_recovered_path"]


def default_recovered_path(path: str | Path) -> Path:
    """``<stem>.recovered.mcap`` next to ``path``."""
    p = Path(path)
    return p.with_name(p.stem + ".recovered.mcap")


def recover_recording(path: str | Path, out: str | Path | None = None) -> dict:
    """Rewrite the readable part of ``path`` into ``out`` (default ``<stem>.recovered.mcap``), complete.

    Returns ``{path, out, complete_input, messages, by_topic, first_ns, last_ns, span_s, bytes,
    valid_bytes, discarded_bytes, stop_reason, chunks}`` (times: the messages' log times, ns).
    """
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
                    w.start(profile=h.profile if h else "",
                            library=((h.library + "; ") if h else "") + "recovered by cbr-teleop")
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
                    cid = channel_ids[ch.id] = w.register_channel(ch.topic, ch.message_encoding, sid,
                                                                  dict(ch.metadata))
                w.add_message(cid, log_time=m.log_time, data=m.data, publish_time=m.publish_time,
                              sequence=m.sequence)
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
    for t, c in sorted(r["by_topic"].items(), key=lambda kv: (is_derived_topic(kv[0]), kv[0])):  # raw, then derived
        lines.append(f"  {t:<40}{c:>10}")
    return "\n".join(lines)
