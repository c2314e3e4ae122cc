"""Recordings: the MCAP files of ``teleop record`` / ``teleop session --record`` (docs/messages.md).

This package owns the record format; the logger process (:mod:`teleop.nodes.recorder`) and the
commands over recordings (:mod:`teleop.tools`: inspect, replay, recover) use it:

* :mod:`teleop.recording.format`: the MCAP container at the byte level (magic, opcodes, record layouts,
  chunks, CRCs), defined once;
* :mod:`teleop.recording.channels`: what the channels hold (encodings, byte-layout and JSON schemas,
  the derived ``/decoded`` and Foxglove topics);
* :mod:`teleop.recording.writer`: :class:`RecordingWriter`, messages into an MCAP stream;
* :mod:`teleop.recording.reader`: :class:`RecordScanner` (record by record, defensively) and
  :func:`read_summary` (a complete file's summary section);
* :mod:`teleop.recording.samples`: calibration samples from recorded trials (``cbr calibrate``'s
  reader, registered as an entry point; not imported here: numpy and the fit's module, ~25 ms, are of
  no use to the logger or the tools).
"""

from teleop.recording.channels import BINARY_ENCODING, DERIVED_META_KEY, LAYOUT_SCHEMA_ENCODING, is_derived_topic
from teleop.recording.reader import RecordScanner, Summary, open_scanner, read_summary
from teleop.recording.writer import RecordingWriter

__all__ = ["RecordingWriter", "RecordScanner", "open_scanner", "read_summary", "Summary", "is_derived_topic",
           "BINARY_ENCODING", "LAYOUT_SCHEMA_ENCODING", "DERIVED_META_KEY"]
