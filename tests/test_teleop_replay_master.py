"""The master stream of a recorded MCAP trial as an operator device (teleop.nodes.master.RecordingDevice)."""

import math

import pytest
from mcap.writer import Writer

import teleop.messages as msg
from teleop.errors import ConfigError
from teleop.nodes.master import MasterOptions, RecordingDevice, make_device


def _write(path, samples, extra=()):
    with open(path, "wb") as fh:
        w = Writer(fh)
        w.start()
        sid = w.register_schema("cbr.teleop.binary", "", b"")
        cid = w.register_channel("cbr/test/master/pose", "cbr-binary-v1", sid)
        other = w.register_channel("cbr/test/slave/q_cmd", "cbr-binary-v1", sid)
        for k, (t, p, q, present, clutch) in enumerate(samples):
            data = msg.encode_master(k, 10**9 + k, int(t * 1e9), p, q, present, clutch)
            w.add_message(cid, log_time=int(t * 1e9), data=data, publish_time=int(t * 1e9), sequence=k)
            w.add_message(other, log_time=int(t * 1e9), data=b"not a master message", publish_time=0)
        for t, data in extra:
            w.add_message(cid, log_time=int(t * 1e9), data=data, publish_time=0)
        w.finish()


def test_replays_the_recorded_samples(tmp_path):
    q = (math.cos(0.1), math.sin(0.1), 0.0, 0.0)
    samples = [(5.0 + 0.002 * k, (0.001 * k, -0.002 * k, 0.0), q, k > 2, k == 7) for k in range(20)]
    path = tmp_path / "trial.mcap"
    _write(path, samples, extra=[(5.1, b"\x01garbage"),
                                 (5.0, msg.encode_master(99, 0, int(4.0e9), (0, 0, 0), q, True, False))])
    dev = make_device(MasterOptions(device=str(path)))
    assert isinstance(dev, RecordingDevice)
    assert dev.skipped == 2  # a malformed payload and one out of time order
    for t, p, qq, present, clutch in samples:
        s = dev.read(t - 5.0 + 1e-7)  # time zero at the first recorded sample (ns in the file)
        assert s.position_m == pytest.approx(p, abs=1e-6)  # 0.1 us later on a 0.5 m/s path
        assert s.quaternion == pytest.approx(qq, abs=1e-12)
        assert (s.operator_present, s.clutch) == (present, clutch)  # buttons: last sample's
    mid = dev.read(0.001)  # halfway between the first two samples
    assert mid.position_m == pytest.approx((0.0005, -0.001, 0.0), abs=1e-12)
    assert dev.read(100.0).position_m == pytest.approx(samples[-1][1])  # held after the end


@pytest.mark.parametrize("content, words", [
    (None, "No such file"),
    (b"this is not an mcap file at all, not even close", "not a readable MCAP"),
])
def test_bad_recordings_give_one_clear_error(tmp_path, content, words):
    path = tmp_path / "x.mcap"
    if content is not None:
        path.write_bytes(content)
    with pytest.raises(ConfigError) as info:
        RecordingDevice(path)
    assert words in str(info.value) and str(path) in str(info.value)


def test_recording_without_master_stream(tmp_path):
    path = tmp_path / "empty.mcap"
    with open(path, "wb") as fh:
        w = Writer(fh)
        w.start()
        w.finish()
    with pytest.raises(ConfigError) as info:
        RecordingDevice(path)
    assert "no master stream" in str(info.value)
