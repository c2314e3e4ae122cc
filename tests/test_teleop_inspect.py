"""`teleop inspect` on the shipped sample trial, a truncated copy and bad files."""

import os
import subprocess
import sys

import pytest
from mcap.reader import make_reader

import cbr.robots
from teleop.errors import ConfigError
from teleop.tools.inspect import inspect_recording

SAMPLE = os.path.join(os.path.dirname(__file__), "..", "recordings", "sample_circle_xu_simaan.mcap")
TOPICS = ("master/pose", "slave/q_cmd", "slave/base_cmd", "slave/status", "plant/state", "plant/tracker")


def _independent_counts(path):
    counts = {}
    with open(path, "rb") as fh:
        for _, channel, _ in make_reader(fh).iter_messages():
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
    return counts


def test_sample_trial_is_small_and_complete():
    assert os.path.getsize(SAMPLE) <= 2 * 1024 * 1024
    info = inspect_recording(SAMPLE)
    assert info["summary"] is True
    counts = _independent_counts(SAMPLE)
    assert {t: v["count"] for t, v in info["topics"].items()} == {t: n for t, n in counts.items() if t[0] != "/"}
    assert {t: v["count"] for t, v in info["derived_topics"].items()} == {t: n for t, n in counts.items()
                                                                         if t[0] == "/"}
    for topic in TOPICS:
        assert any(name.endswith("/" + topic) for name in info["topics"]), topic
    assert info["duration_s"] > 3.0
    rates = {k.split("/", 2)[2]: v["rate_hz"] for k, v in info["topics"].items()}
    assert rates["plant/state"] == pytest.approx(1000, rel=0.05)
    assert rates["master/pose"] == pytest.approx(500, rel=0.05)
    assert rates["plant/tracker"] == pytest.approx(60, rel=0.05)
    # the metadata records: robot description, calibration, software, session parameters
    md = info["metadata"]
    assert md["robot"]["description_toml"] == cbr.robots.shipped_robots()[md["robot"]["name"]].read_text()
    assert float(md["calibration"]["segments[0].plant_kappa"]) == pytest.approx(1.169)
    assert md["software"]["message_schema_version"] == "1" and md["session"]["master"] == "circle"


def test_truncated_recording_reports_what_it_can_read(tmp_path):
    data = open(SAMPLE, "rb").read()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    info = inspect_recording(cut)
    assert info["summary"] is False and "truncated" in info["damaged"]
    full = _independent_counts(SAMPLE)
    assert 0 < info["messages"] < sum(full.values())
    for topic, v in info["topics"].items():
        assert v["count"] <= full[topic]


@pytest.mark.parametrize("content", [None, b"junk", b"\x89MCAP0\r\n" + b"\x00" * 40])
def test_bad_files_are_one_clear_error(tmp_path, content):
    path = tmp_path / "bad.mcap"
    if content is not None:
        path.write_bytes(content)
    with pytest.raises(ConfigError):
        inspect_recording(path)
    r = subprocess.run([sys.executable, "-m", "teleop.cli", "inspect", str(path)], capture_output=True, text=True,
                       timeout=60)
    assert r.returncode == 2
    assert len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.stderr


@pytest.mark.parametrize("args", [["session", "--bogus"], ["session", "--seconds", "x"], ["inspect"], []])
def test_bad_command_line_is_one_line_and_exit_2(args):
    r = subprocess.run([sys.executable, "-m", "teleop.cli", *args], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("teleop") and "error:" in lines[0], r.stderr


def test_summary_and_scan_agree(tmp_path):
    """A complete file is described from its summary and message indexes; the same file without its
    summary section is scanned record by record: the same topics, counts, rates, times and metadata."""
    from teleop.recording import open_scanner

    fh, sc = open_scanner(SAMPLE)
    try:
        for _ in sc.messages():
            pass
    finally:
        fh.close()
    assert sc.complete
    cut = tmp_path / "no_summary.mcap"
    cut.write_bytes(open(SAMPLE, "rb").read()[: sc.valid_bytes])  # the data section, up to its DataEnd
    full, scanned = inspect_recording(SAMPLE), inspect_recording(cut)
    assert full["summary"] is True and scanned["summary"] is False
    for key in ("topics", "derived_topics", "messages", "derived_messages", "start_ns", "end_ns", "metadata"):
        assert full[key] == scanned[key], key


def test_metadata_records_the_calibration_the_controller_used():
    import cbr
    from teleop.nodes.recorder import recording_metadata
    robot = "xu-simaan-7.5mm"
    desc = cbr.load_description(robot)
    cal = recording_metadata(desc, robot, {"uncalibrated": "True"})["calibration"]
    assert float(cal["segments[0].kappa"]) == 1.0 and float(cal["segments[0].theta_lc_deg"]) == 0.0
    assert "uncalibrated" in cal["controller"] and float(cal["segments[0].plant_kappa"]) == pytest.approx(1.169)
    cal = recording_metadata(desc, robot, {"uncalibrated": "False"})["calibration"]
    assert float(cal["segments[0].kappa"]) == pytest.approx(1.169) and "controller" not in cal
