"""Session -> MCAP file -> inspect -> replay on real zenoh (loopback, multicast scouting off, explicit
127.0.0.1 endpoints on free ports): every published message recorded, replayed byte-identical and in
order; the recording's schemas describe its payloads; replay options; what-if replay; bad input."""

import json
import math
import os
import signal
import struct
import subprocess
import sys
import time

import pytest
from mcap.reader import make_reader
from replay_helpers import PREFIX, ROBOT, Subscriber, cli, one_line_error, raw_messages, replay_args, write_synthetic

import teleop.messages as msg
from teleop.recording import BINARY_ENCODING, LAYOUT_SCHEMA_ENCODING, is_derived_topic
from teleop.tools.inspect import inspect_recording

SAMPLE = os.path.join(os.path.dirname(__file__), "..", "recordings", "sample_circle_xu_simaan.mcap")
TOPICS = ("master/pose", "slave/q_cmd", "slave/base_cmd", "slave/status", "plant/state", "plant/tracker")


@pytest.fixture(scope="module")
def session_file(tmp_path_factory):
    d = tmp_path_factory.mktemp("session")
    path, summary = d / "rec.mcap", d / "summary.json"
    r = cli("session", "--seconds", "3", "--robot", ROBOT, "--record", path, "--summary-json", summary, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    return path, json.loads(summary.read_text())


def _seq(topic, payload):
    return msg.decode_status(payload).seq if topic.endswith("slave/status") else msg.peek_header(payload).seq


def test_every_published_message_is_in_the_file(session_file):
    path, s = session_file
    info = inspect_recording(path)
    assert info["summary"] is True and info["damaged"] is None
    counts = {k[len(PREFIX) + 1:]: v["count"] for k, v in info["topics"].items()}
    assert set(counts) == set(TOPICS)
    seqs = {}
    for key, payload, _ in raw_messages(path):
        seqs.setdefault(key[len(PREFIX) + 1:], []).append(_seq(key, payload))
    for topic, v in seqs.items():  # from the first message each node published to its last, none missing
        assert sorted(v) == list(range(len(v))), topic
        assert counts[topic] == len(v)
    pub = s["messages"]["published_by_node"]
    assert counts["master/pose"] == pub["master"] > 100
    assert counts["plant/state"] + counts["plant/tracker"] == pub["plant"]
    # the slave's own count is taken just before its final status, which the file holds too
    slave = counts["slave/q_cmd"] + counts["slave/base_cmd"] + counts["slave/status"]
    assert slave - pub["slave"] in (0, 1), (counts, pub)
    assert s["record"]["messages"] == counts  # the logger's own count
    assert s["stop_s"]["logger"] < 2.0


def test_replay_is_byte_identical_and_in_order(session_file):
    path, _ = session_file
    recorded = [(k, p) for k, p, _ in raw_messages(path)]
    sub = Subscriber()
    try:
        r = cli("replay", path, *replay_args(sub), timeout=120)
    finally:
        sub.close()
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stdout.startswith(f"replayed {len(recorded)} messages")
    got = [(k, p) for k, p, _ in sub.got]
    assert len(got) == len(recorded)
    assert got == recorded


def test_schemas_describe_the_payloads(session_file):
    """Raw channels: the layout schema alone decodes each payload as teleop.messages does; derived channels:
    JSON messages valid against their JSON Schemas (a subset validator: type, properties, required, items,
    min/max), Foxglove poses equal to the decoded poses."""
    path, _ = session_file
    types = {"uint8": "B", "uint16": "H", "uint32": "I", "uint64": "Q", "int64": "q", "float64": "d"}
    decoders = {1: msg.decode_master, 2: msg.decode_command, 3: msg.decode_state, 4: msg.decode_tracker}
    seen_raw, seen_derived = set(), set()
    with open(path, "rb") as fh:
        reader = make_reader(fh, validate_crcs=True)
        for schema, channel, m in reader.iter_messages(log_time_order=False):
            if channel.message_encoding == BINARY_ENCODING:
                assert schema.encoding == LAYOUT_SCHEMA_ENCODING
                layout = json.loads(schema.data)
                assert struct.calcsize(layout["struct"]) == layout["fixed_size"]
                fields = {f["name"]: struct.unpack_from("<" + str(f["count"]) + types[f["type"]], m.data, f["offset"])
                          for f in layout["fields"]}
                tr = layout["trailing"]
                n = fields["count"][0]
                assert len(m.data) == layout["fixed_size"] + (8 * n if tr else 0)
                d = decoders[layout["kind"]](m.data)
                assert fields["seq"][0] == d.seq and fields["t_send_ns"][0] == d.t_send_ns
                for name in ("position_m", "quaternion", "target_position_m", "tip_position_m", "tip_quaternion"):
                    if name in fields:
                        assert fields[name] == tuple(getattr(d, name)), name
                if tr:
                    vals = struct.unpack_from(f"<{n}d", m.data, tr["offset"])
                    assert vals == (tuple(d.values) if layout["kind"] == 2 else tuple(d.q_m) + tuple(d.bending_rad)
                                    + tuple(d.base_q))
                seen_raw.add(layout["name"])
            else:
                assert channel.message_encoding == "json" and schema.encoding == "jsonschema"
                doc = json.loads(m.data)
                _validate(doc, json.loads(schema.data), channel.topic)
                if schema.name == "foxglove.PoseInFrame":
                    p = doc["pose"]["position"]
                    assert all(math.isfinite(p[a]) for a in "xyz") and doc["frame_id"] in ("world", "device")
                if is_derived_topic(channel.topic):
                    assert channel.metadata["cbr.derived_from"].startswith(PREFIX + "/")
                    seen_derived.add(schema.name)
    assert seen_raw == {"cbr.teleop.MasterSample", "cbr.teleop.JointCommand", "cbr.teleop.PlantState",
                        "cbr.teleop.TrackerMeasurement"}
    assert {"foxglove.PoseInFrame", "foxglove.FrameTransforms", "cbr.teleop.PlantState.json"} <= seen_derived


def _validate(doc, schema, where):
    t = schema.get("type")
    if "const" in schema:
        assert doc == schema["const"], where
    if t == "object":
        assert isinstance(doc, dict), where
        for k in schema.get("required", []):
            assert k in doc, (where, k)
        for k, sub in schema.get("properties", {}).items():
            if k in doc:
                _validate(doc[k], sub, f"{where}.{k}")
    elif t == "array":
        assert isinstance(doc, list), where
        assert schema.get("minItems", 0) <= len(doc) <= schema.get("maxItems", 1 << 30), where
        for v in doc:
            _validate(v, schema.get("items", {}), where + "[]")
    elif t == "number":
        assert isinstance(doc, (int, float)) and not isinstance(doc, bool) and math.isfinite(doc), where
    elif t == "integer":
        assert isinstance(doc, int) and not isinstance(doc, bool), where
    elif t == "string":
        assert isinstance(doc, str), where
    elif t == "boolean":
        assert isinstance(doc, bool), where
    if "minimum" in schema:
        assert doc >= schema["minimum"], where
    if "maximum" in schema:
        assert doc <= schema["maximum"], where


def test_replay_window_topic_filter_and_rate(tmp_path):
    path = tmp_path / "syn.mcap"
    stream = write_synthetic(path, 2.0, seed=6)
    t0 = stream[0][2]
    want = [(k, p, t) for k, p, t in stream if k.startswith(PREFIX + "/plant/") and t0 + 0.5e9 <= t <= t0 + 1.5e9]
    sub = Subscriber()
    try:
        r = cli("replay", path, *replay_args(sub, "--topics", "plant/*", "--start", "0.5", "--end", "1.5",
                                             "--rate", "2"), timeout=120)
    finally:
        sub.close()
    assert r.returncode == 0, r.stderr[-2000:]
    assert [(k, p) for k, p, _ in sub.got] == [(k, p) for k, p, _ in want]
    # at twice the recorded speed: the window's 1 s in about 0.5 s (receive times drained every ms)
    span = (sub.got[-1][2] - sub.got[0][2]) * 1e-9
    assert 0.4 < span < 0.75, span


def test_replay_loops_until_sigint(tmp_path):
    path = tmp_path / "syn.mcap"
    stream = write_synthetic(path, 0.5, seed=7)
    once = [(k, p) for k, p, _ in stream if k.endswith("/plant/tracker")]
    sub = Subscriber()
    try:
        p = subprocess.Popen([sys.executable, "-m", "teleop.cli", "replay", str(path),
                              *replay_args(sub, "--topics", "plant/tracker", "--loop", "--rate", "5")],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        t_end = time.monotonic() + 60
        while sub.count() < 3 * len(once) and time.monotonic() < t_end and p.poll() is None:
            time.sleep(0.02)
        t_int = time.monotonic()
        p.send_signal(signal.SIGINT)
        out, err = p.communicate(timeout=10)
        dt = time.monotonic() - t_int
    finally:
        sub.close()
    assert p.returncode == 0 and dt < 2.0, (p.returncode, dt, err[-1000:])
    got = [(k, pl) for k, pl, _ in sub.got]
    assert len(got) >= 3 * len(once)
    assert got == (once * (len(got) // len(once) + 1))[:len(got)]  # the recording again and again, in order


def test_resimulate_uncalibrated_reports_both_runs(tmp_path):
    out = tmp_path / "resim.json"
    r = cli("replay", SAMPLE, "--resimulate", "--uncalibrated", "--json", out, timeout=180)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "recorded" in r.stdout and "resimulated" in r.stdout and "tracking RMS" in r.stdout
    res = json.loads(out.read_text())
    sample = json.load(open(SAMPLE.replace(".mcap", ".json")))
    rec, new = res["recorded"]["tracking_rms"], res["new"]["tracking_rms"]
    # the recorded error, recomputed from the file, is the one the live session's monitor reported
    assert rec["position_m"] == pytest.approx(sample["tracking_rms"]["position_m"], rel=0.1)
    assert rec["samples"] == pytest.approx(sample["tracking_rms"]["samples"], rel=0.02)
    # the master streams the recording once, then stops (the slave holds: not counted as tracking)
    published = res["new"]["messages"]["published_by_node"]["master"]
    assert published <= 1.02 * sample["record"]["messages"]["master/pose"] + 5
    assert new["samples"] > 0.5 * rec["samples"] and "following" in res["new"]["slave"]["states"]
    # the uncalibrated controller under-bends (about 2x the error on a quiet machine; a loaded one adds
    # plant-lost holds to both)
    assert new["position_m"] > 1.3 * rec["position_m"]


@pytest.mark.parametrize("extra, words", [
    (["--rate", "0"], "--rate 0.0: expected 0 < rate <= 1000"),
    (["--rate", "nan"], "--rate nan"),
    (["--start", "999"], "--start 999.0: expected 0 <= start <"),
    (["--start", "-1"], "--start -1.0"),
    (["--start", "2", "--end", "1"], "--end 1.0: expected a time after --start 2.0 s"),
    (["--topics", "nothing/*"], "--topics nothing/*: matches none of the recorded topics"),
    (["--wait-subscriber", "-3"], "--wait-subscriber -3.0"),
])
def test_bad_replay_options_are_one_line_and_exit_2(extra, words):
    line = one_line_error(cli("replay", SAMPLE, "--wait-subscriber", "0", "--no-progress", *extra, timeout=60),
                          "replay")
    assert words in line, line


@pytest.mark.parametrize("case", ["missing", "junk", "truncated", "header only"])
def test_bad_replay_files_are_one_line_and_exit_2(tmp_path, case):
    path = tmp_path / "bad.mcap"
    data = open(SAMPLE, "rb").read()
    content = {"missing": None, "junk": b"not an mcap file", "truncated": data[: len(data) // 3],
               "header only": data[:200]}[case]
    if content is not None:
        path.write_bytes(content)
    line = one_line_error(cli("replay", path, "--wait-subscriber", "0", "--no-progress", timeout=60), "replay")
    assert str(path) in line
    if case == "truncated":
        assert "teleop recover" in line


def test_space_pauses_and_resumes_with_a_progress_bar(tmp_path):
    """stdin and stderr a terminal (a pty): the bar is drawn; space pauses (nothing is published), space
    resumes where it stopped, q quits (exit 0)."""
    import pty

    path = tmp_path / "syn.mcap"
    stream = write_synthetic(path, 3.0, seed=8)
    want = [(k, p) for k, p, _ in stream if k.endswith("/plant/tracker")]
    sub = Subscriber()
    master_fd, slave_fd = pty.openpty()
    screen = b""
    try:
        p = subprocess.Popen([sys.executable, "-m", "teleop.cli", "replay", str(path), "--topics", "plant/tracker",
                              "--listen", replay_args(sub)[1], "--connect", sub.endpoint],
                             stdin=slave_fd, stderr=slave_fd, stdout=subprocess.PIPE)
        os.close(slave_fd)

        def pump(seconds):
            nonlocal screen
            t_end = time.monotonic() + seconds
            while time.monotonic() < t_end:
                import select
                if select.select([master_fd], [], [], 0.05)[0]:
                    try:
                        screen += os.read(master_fd, 4096)
                    except OSError:
                        return

        t_end = time.monotonic() + 60
        while sub.count() < 20 and time.monotonic() < t_end:
            pump(0.05)
        os.write(master_fd, b" ")
        pump(0.3)
        n_paused = sub.count()
        pump(1.0)
        assert sub.count() == n_paused  # 60 Hz topic: a running replay would have sent ~60 more
        assert b"PAUSED" in screen
        os.write(master_fd, b" ")
        pump(0.5)
        assert sub.count() > n_paused
        os.write(master_fd, b"q")
        p.wait(timeout=10)
        pump(0.2)
    finally:
        if p.poll() is None:
            p.kill()
        p.communicate()
        os.close(master_fd)
        sub.close()
    assert p.returncode == 0
    assert b"[#" in screen and b" s  x1" in screen  # the progress bar
    got = [(k, pl) for k, pl, _ in sub.got]
    assert got == want[:len(got)] and n_paused < len(got) < len(want)  # resumed where it paused, quit early


def test_default_recording_path_has_date_and_robot():
    from datetime import datetime
    from pathlib import Path

    from teleop.nodes.recorder import default_recording_path

    now = datetime(2026, 1, 2, 3, 4, 5)
    assert default_recording_path("xu-simaan-7.5mm", now=now) == Path("recordings/20260102-030405_xu-simaan-7.5mm.mcap")
    assert default_recording_path("a b/c", "out", now=now) == Path("out/20260102-030405_a_b_c.mcap")
