"""A logger killed with SIGKILL leaves a file that can be read and recovered (teleop recover); truncated
and corrupt files give one clear error or what could be read -- never a crash or a hang -- in recover,
inspect and replay."""

import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from replay_helpers import PREFIX, ROBOT, cli, one_line_error, raw_messages, write_synthetic

import teleop.messages as msg
from teleop.clock import StopFlag
from teleop.errors import ConfigError
from teleop.nodes.recorder import wait_ready
from teleop.recording import open_scanner
from teleop.recording.writer import FLUSH_INTERVAL_S
from teleop.tools.inspect import inspect_recording
from teleop.tools.recover import recover_recording
from teleop.tools.replay import ReplayOptions, run_replay
from teleop.transport import Node, free_port, loopback_endpoint, make_config, open_session

#: What a killed logger may lose (budget): the messages of its last 0.2 s.
LOSS_S = 0.2


def _scan(path):
    fh, sc = open_scanner(path)
    try:
        return [(c.topic, m.data, m.log_time) for c, m in sc.messages()], sc
    finally:
        fh.close()


def test_sigkill_logger_leaves_a_recoverable_file(tmp_path):
    assert FLUSH_INTERVAL_S <= LOSS_S / 2
    p_pub = free_port()
    pub = Node(open_session(make_config([loopback_endpoint(p_pub)], [])), PREFIX, "test")
    out = tmp_path / "killed.mcap"
    logger = subprocess.Popen([sys.executable, "-m", "teleop.cli", "record", "--robot", ROBOT, "--out", str(out),
                               "--listen", loopback_endpoint(free_port()), "--connect", loopback_endpoint(p_pub)],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    sent = []  # (t_publish_ns, key, payload)
    try:
        assert wait_ready(logger, 60.0), logger.stderr.read() if logger.poll() is not None else "no ready line"
        for t in ("master/pose", "plant/state"):
            pub.declare(t, drop=False)
        assert pub.wait_matched("master/pose", 20.0) and pub.wait_matched("plant/state", 20.0)
        q = (1.0, 0.0, 0.0, 0.0)
        t_end = time.monotonic() + 2.0
        k = 0
        t_kill = None
        while True:
            now = time.monotonic_ns()
            pm = msg.encode_master(k, now, now, (0.001 * k, 0.0, 0.0), q, True, False)
            pub.publish("master/pose", pm)
            sent.append((now, PREFIX + "/master/pose", pm))
            ps = msg.encode_state(k, now, k, [1e-5 * k] * 3, [0.0, 0.0], (0.0, 0.0, 0.03), q)
            pub.publish("plant/state", ps)
            sent.append((now, PREFIX + "/plant/state", ps))
            k += 1
            if t_kill is None and time.monotonic() >= t_end:
                t_kill = time.monotonic_ns()
                logger.send_signal(signal.SIGKILL)  # while messages keep coming
            if t_kill is not None and time.monotonic_ns() - t_kill > 0.1e9:
                break
            time.sleep(0.001)
        logger.wait(timeout=10)
    finally:
        if logger.poll() is None:
            logger.kill()
        logger.communicate()
        pub.close()
    assert logger.returncode == -signal.SIGKILL
    older = [(key, p) for t, key, p in sent if t < t_kill - LOSS_S * 1e9]
    assert len(older) > 1000

    # the killed file itself: no summary, and everything older than 0.2 s readable as it is
    info = inspect_recording(out)
    assert info["summary"] is False and info["damaged"]
    read, _ = _scan(out)
    read = [m for m in read if not m[0].startswith("/")]  # the raw channels (derived ones start with /)
    assert set(older) <= {(k, p) for k, p, _ in read}

    # teleop recover: a complete file with every message of the readable part, byte-identical, in order
    rec = tmp_path / "recovered.mcap"
    r = cli("recover", out, "-o", rec)
    assert r.returncode == 0, r.stderr
    assert "recovered" in r.stdout and "lost" in r.stdout and "bytes" in r.stdout
    got = raw_messages(rec)
    assert [(k, p) for k, p, _ in got] == [(k, p) for k, p, _ in read]
    assert set(older) <= {(k, p) for k, p, _ in got}
    by_key = {}
    for k, p, _ in got:
        by_key.setdefault(k, []).append(msg.peek_header(p).seq)
    for key, seqs in by_key.items():  # a prefix of what was published: nothing missing in between
        assert seqs == list(range(len(seqs))), key
    info2 = inspect_recording(rec)
    assert info2["summary"] is True and info2["metadata"]["robot"]["name"] == "xu-simaan-7.5mm"
    assert info2["metadata"]["recovery"]["complete_input"] == "False"


def test_recovering_a_complete_file_loses_nothing(tmp_path):
    src = tmp_path / "full.mcap"
    stream = write_synthetic(src, 1.0, seed=1)
    r = recover_recording(src, tmp_path / "again.mcap")
    assert r["complete_input"] and r["discarded_bytes"] == 0
    assert [(k, p, t) for k, p, t in raw_messages(tmp_path / "again.mcap")] == stream
    assert r["messages"] == len(_scan(src)[0])


def test_writer_flushes_on_time_without_finish(tmp_path):
    """A chunk is closed FLUSH_INTERVAL_S after the last flush even when it is small: what was written is
    on disk while the writer is still open (what a SIGKILL leaves)."""
    path = tmp_path / "open.mcap"
    stream, w, fh = write_synthetic(path, 0.05, finish=False, flush_interval_s=0.02)
    time.sleep(0.03)
    assert w.maybe_flush()
    read, sc = _scan(path)
    assert not sc.complete and sc.stop_reason.startswith("file ends without a footer")
    assert [(k, p, t) for k, p, t in read if not k.startswith("/")] == stream
    w.finish()
    fh.close()


def _truncations(size: int, n: int, seed: int):
    rng = np.random.default_rng(seed)
    return sorted({0, 1, 7, 8, 9, 30, size - 1, size - 8, size - 30, *map(int, rng.integers(0, size, n))})


def test_truncated_files_at_many_offsets(tmp_path):
    src = tmp_path / "src.mcap"
    write_synthetic(src, 0.6, seed=2)
    data = src.read_bytes()
    full, _ = _scan(src)
    cut = tmp_path / "cut.mcap"
    for n in _truncations(len(data), 30, seed=3):
        cut.write_bytes(data[:n])
        t0 = time.monotonic()
        try:
            r = recover_recording(cut, tmp_path / "out.mcap")
        except ConfigError as exc:
            assert str(cut) in str(exc)
            if n < 8:
                assert "no MCAP magic" in str(exc)
            else:  # only a cut inside the first chunk leaves nothing to recover
                assert "nothing to recover" in str(exc) and _scan(cut)[0] == [], n
        else:
            got = raw_messages(tmp_path / "out.mcap")
            raw_full = [m for m in full if not m[0].startswith("/")]
            assert got == raw_full[:len(got)]  # a prefix, unchanged
            assert r["discarded_bytes"] == n - r["valid_bytes"]
        try:
            inspect_recording(cut)
        except ConfigError:
            pass
        with pytest.raises(ConfigError):  # replay wants a complete file and says how to get one
            run_replay(make_config([], []), cut, ReplayOptions(wait_subscriber_s=0, progress=False, keyboard=False),
                       StopFlag(install=False))
        assert time.monotonic() - t0 < 10.0


def test_corrupt_bytes_never_crash_or_hang(tmp_path):
    src = tmp_path / "src.mcap"
    write_synthetic(src, 0.6, seed=4)
    data = src.read_bytes()
    rng = np.random.default_rng(5)
    bad = tmp_path / "bad.mcap"
    outcomes = {"ok": 0, "error": 0}
    for _ in range(25):
        b = bytearray(data)
        for pos in rng.integers(8, len(b), int(rng.integers(1, 6))):
            b[int(pos)] = int(rng.integers(0, 256))
        bad.write_bytes(bytes(b))
        t0 = time.monotonic()
        for fn in (lambda: recover_recording(bad, tmp_path / "o.mcap"), lambda: inspect_recording(bad),
                   lambda: run_replay(make_config([], []), bad, ReplayOptions(rate=1000.0, wait_subscriber_s=0,
                                                                                progress=False, keyboard=False),
                                      StopFlag(install=False))):
            try:
                fn()
                outcomes["ok"] += 1
            except ConfigError:
                outcomes["error"] += 1
        assert time.monotonic() - t0 < 20.0
    assert outcomes["error"] > 0


@pytest.mark.parametrize("content", [None, b"", b"junk junk junk", b"\x89MCAP0\r\n" + b"\x00" * 40])
def test_recover_bad_input_is_one_line_and_exit_2(tmp_path, content):
    path = tmp_path / "in.mcap"
    if content is not None:
        path.write_bytes(content)
    line = one_line_error(cli("recover", path, "-o", tmp_path / "o.mcap", timeout=60), "recover")
    assert str(path) in line


def test_recover_refuses_to_overwrite_its_input(tmp_path):
    path = tmp_path / "in.mcap"
    write_synthetic(path, 0.1)
    before = path.read_bytes()
    line = one_line_error(cli("recover", path, "-o", path, timeout=60), "recover")
    assert "-o" in line and path.read_bytes() == before
    assert os.path.exists(path)
