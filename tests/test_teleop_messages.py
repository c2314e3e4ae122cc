"""Message schemas: round trips and strict rejection, counted by reason."""

import math
import struct

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from teleop import messages as m
from teleop.errors import DecodeError

Q = (1.0, 0.0, 0.0, 0.0)


def _master(**kw):
    d = dict(seq=7, t_send_ns=123, t_sample_ns=120, position_m=(0.01, -0.02, 0.03), quaternion=Q,
             operator_present=True, clutch=False)
    d.update(kw)
    return m.encode_master(**d)


HEADER_SIZE = m.HEADER.size


def test_round_trips():
    s = m.decode_master(_master())
    assert s.seq == 7 and s.position_m == (0.01, -0.02, 0.03) and s.operator_present and not s.clutch
    c = m.decode_command(m.encode_command(3, 10, 7, 9, 2, 5, (0, 0, 0.03), Q, (1e-3, -2e-3, 1e-3)))
    assert c.values == (1e-3, -2e-3, 1e-3) and c.master_seq == 7 and c.limit_flags == 5
    st_ = m.decode_state(m.encode_state(1, 2, 3, (1e-3, 0, -1e-3), (0.1, 0.2), (0, 0, 0.03), Q))
    assert st_.n_segments == 1 and st_.bending_rad == (0.1, 0.2) and st_.base_q == ()
    sb = m.decode_state(m.encode_state(1, 2, 3, (1e-3, 0, -1e-3), (0.1, 0.2), (0, 0, 0.03), Q,
                                       (0.01, -0.02, 0.05, 0.3)))
    assert sb.q_m == (1e-3, 0.0, -1e-3) and sb.bending_rad == (0.1, 0.2) and sb.base_q == (0.01, -0.02, 0.05, 0.3)
    bad = bytearray(m.encode_state(1, 2, 3, (1e-3, 0, -1e-3), (0.1, 0.2), (0, 0, 0.03), Q, (0.01,)))
    bad[HEADER_SIZE + 10] = 2  # n_base says 2, the payload carries 1
    assert _reason(bytes(bad), m.decode_state) == "size"
    t = m.decode_tracker(m.encode_tracker(1, 2, 3, (0, 0, 0.03), Q))
    assert t.position_m == (0.0, 0.0, 0.03)
    s2 = m.decode_status(m.encode_status(4, 5, "following", {"counters": {"a": 1}}))
    assert s2.state == "following" and s2.body["counters"] == {"a": 1}
    assert m.decode_command(m.encode_command(0, 0, 0, 0, 0, 0, (0, 0, 0), Q, ())).values == ()


def _reason(payload, decoder):
    with pytest.raises(DecodeError) as ei:
        decoder(payload)
    return ei.value.reason


def test_rejections_by_reason():
    good = _master()
    assert _reason(good[:-1], m.decode_master) == "size"
    assert _reason(good + b"\0", m.decode_master) == "size"
    assert _reason(b"\x02" + good[1:], m.decode_master) == "version"
    assert _reason(good, m.decode_command) == "kind"
    body_off = m.HEADER.size + 8
    nan = good[:body_off] + struct.pack("<d", math.nan) + good[body_off + 8:]
    assert _reason(nan, m.decode_master) == "non_finite"
    inf = good[:body_off] + struct.pack("<d", math.inf) + good[body_off + 8:]
    assert _reason(inf, m.decode_master) == "non_finite"
    big = good[:body_off] + struct.pack("<d", 1e308) + good[body_off + 8:]
    assert _reason(big, m.decode_master) == "range"
    qoff = body_off + 24
    nonunit = good[:qoff] + struct.pack("<d", 0.9) + good[qoff + 8:]
    assert _reason(nonunit, m.decode_master) == "quaternion"
    zero = good[:qoff] + struct.pack("<4d", 0, 0, 0, 0) + good[qoff + 32:]
    assert _reason(zero, m.decode_master) == "quaternion"
    cmd = m.encode_command(3, 10, 7, 9, 2, 5, (0, 0, 0.03), Q, (1e-3, -2e-3, 1e-3))
    assert _reason(cmd[:-8], m.decode_command) == "size"
    bad_q = cmd[:-8] + struct.pack("<d", math.nan)
    assert _reason(bad_q, m.decode_command) == "non_finite"
    assert _reason(b"{", m.decode_status) == "json"
    assert _reason(b'{"version": 2, "kind": "status"}', m.decode_status) == "version"
    assert _reason(b'{"version": 1, "kind": "status", "seq": 1, "t_send_ns": 1, "state": "x", "v": NaN}',
                   m.decode_status) == "non_finite"


def test_encoders_refuse_nan_commands():
    with pytest.raises(DecodeError):
        m.encode_command(0, 0, 0, 0, 0, 0, (0, 0, 0), Q, (math.nan,))


def test_counter():
    c = m.InvalidCounter()
    for p in (b"", b"\x09" * 40, _master()[:-2]):
        try:
            m.decode_master(p)
        except DecodeError as e:
            c.add(e)
    assert c.total == 3 and c.by_reason["size"] == 2 and c.by_reason["version"] == 1


DECODERS = (m.decode_master, m.decode_command, m.decode_state, m.decode_tracker, m.decode_status)


@settings(max_examples=300, deadline=None)
@given(st.binary(max_size=200))
def test_random_bytes_never_crash(payload):
    for dec in DECODERS:
        try:
            dec(payload)
        except DecodeError as e:
            assert e.reason in m.REASONS


@settings(max_examples=300, deadline=None)
@given(st.lists(st.floats(allow_nan=True, allow_infinity=True, width=64), min_size=3, max_size=3))
def test_decoded_commands_are_finite(vals):
    payload = m.encode_command(0, 0, 0, 0, 0, 0, (0, 0, 0), Q, (0.0, 0.0, 0.0))
    payload = payload[:-24] + struct.pack("<3d", *vals)
    try:
        c = m.decode_command(payload)
    except DecodeError:
        assert not all(math.isfinite(v) and abs(v) <= m.MAX_ABS_JOINT for v in vals)
    else:
        assert all(math.isfinite(v) for v in c.values)
