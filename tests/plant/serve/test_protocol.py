"""UDP codec: byte literals, round trips (hypothesis), rejection reasons, raw-bytes fuzz."""

from __future__ import annotations

import math
import struct
import zlib

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from plant.errors import FrameError
from plant.link import protocol as P
from plant.signals import FACTORS

pytestmark = pytest.mark.timeout(120)


def test_heartbeat_frame_byte_literal():
    frame = P.encode(P.Heartbeat(), counter=7)
    body = bytes.fromhex("0102010000000007000100")
    assert frame == body + struct.pack("!I", zlib.crc32(body))
    assert P.decode(frame)[1] == P.Heartbeat()


def test_step_and_arm_byte_literals():
    step = P.encode(P.Step(1000), counter=0xFFFFFFFF)
    assert step[:10] == bytes.fromhex("01110100ffffffff0004")
    assert step[10:14] == (1000).to_bytes(4, "big")
    arm = P.encode(P.Arm(), counter=1)
    assert len(arm) == 14 and arm[8:10] == b"\x00\x00"
    assert isinstance(P.decode(arm)[1], P.Arm)


finite = st.floats(allow_nan=False, allow_infinity=False, width=64)
opt = st.none() | finite
names = st.sampled_from(FACTORS) | st.text(min_size=1, max_size=20).filter(
    lambda s: 0 < len(s.encode()) <= 255
)


@st.composite
def setpoints(draw):
    clear = draw(st.booleans() | st.lists(names, max_size=4).map(tuple))
    if clear == ():
        clear = False
    return P.SetPoint(
        dyno_mode=draw(st.none() | st.sampled_from(P.DYNO_MODES)),
        dyno_value=draw(opt),
        torque_demand_nm=draw(opt),
        pedal_pct=draw(opt),
        vehicle_speed_demand_kmh=draw(opt),
        engine_speed_rpm=draw(opt),
        engine_torque_nm=draw(opt),
        overrides=tuple(draw(st.lists(st.tuples(names, finite), max_size=6))),
        clear_overrides=clear,
    )


@settings(max_examples=200, deadline=None)
@given(sp=setpoints(), counter=st.integers(0, 2**32 - 1))
def test_setpoint_round_trip(sp, counter):
    frame, msg = P.decode(P.encode(sp, counter))
    assert frame.counter == counter and frame.data_id == P.MsgId.SETPOINT
    assert msg == sp


values = st.dictionaries(
    st.sampled_from(P.STREAM_SIGNALS), st.floats(allow_infinity=False, width=64)
)


@settings(max_examples=100, deadline=None)
@given(
    t=finite,
    step=st.integers(0, 2**64 - 1),
    rev=st.integers(0, 2**32 - 1),
    state=st.sampled_from(list(P.State)),
    safe=st.booleans(),
    vals=values,
)
def test_measurement_round_trip(t, step, rev, state, safe, vals):
    m = P.Measurement(t, step, rev, state, safe, vals)
    _, back = P.decode(P.encode(m, 3))
    assert (back.time_s, back.step, back.revision, back.state, back.safe) == (
        t,
        step,
        rev,
        state,
        safe,
    )
    assert set(back.values) == set(P.STREAM_SIGNALS)
    for name in P.STREAM_SIGNALS:
        a, b = vals.get(name, math.nan), back.values[name]
        assert (math.isnan(a) and math.isnan(b)) or a == b


json_vals = st.recursive(
    st.none() | st.booleans() | st.integers(-(2**53), 2**53) | finite | st.text(max_size=10),
    lambda ch: st.lists(ch, max_size=3) | st.dictionaries(st.text(max_size=5), ch, max_size=3),
    max_leaves=8,
)


@settings(max_examples=100, deadline=None)
@given(
    rc=st.integers(0, 2**32 - 1),
    code=st.sampled_from(list(P.Code)),
    text=st.text(max_size=50),
    body=st.none() | st.dictionaries(st.text(max_size=8), json_vals, max_size=4),
)
def test_reply_round_trip(rc, code, text, body):
    r = P.Reply(rc, code, text, body)
    _, back = P.decode(P.encode(r, 1))
    assert back == r


@pytest.mark.parametrize(
    "msg",
    [
        P.Hello(b"abcdefgh"),
        P.Heartbeat(True),
        P.Arm(),
        P.Disarm(),
        P.Reset(True),
        P.Reset(False),
        P.StatusRequest(),
        P.Subscribe(False),
        P.Step(1),
        P.Step(P.MAX_STEPS),
        P.Step(5, P.SetPoint(pedal_pct=3.0, dyno_mode="torque")),
    ],
)
def test_command_round_trip(msg):
    assert P.decode(P.encode(msg, 42))[1] == msg


def _good() -> bytes:
    return P.encode(P.SetPoint(pedal_pct=10.0, overrides=(("soi_deg", 2.0),)), 5)


def _hb() -> bytes:
    return P.encode(P.Heartbeat(), 1)


def _recrc(b: bytes) -> bytes:
    return b[:-4] + struct.pack("!I", zlib.crc32(b[:-4]))


@pytest.mark.parametrize(
    "mutate, reason",
    [
        (lambda b: b[:10], "truncated"),
        (lambda b: b"", "truncated"),
        (lambda b: b + b"\x00" * P.MAX_FRAME, "oversize"),
        (lambda b: b[:-5] + b[-4:], "length"),
        (lambda b: b[:12] + bytes([b[12] ^ 0x01]) + b[13:], "crc"),
        (lambda b: b[:-1] + bytes([b[-1] ^ 0x80]), "crc"),
        (lambda b: _recrc(b[:2] + b"\x02" + b[3:]), "version"),
        (lambda b: _recrc(b"\x7f\x7f" + b[2:]), "data_id"),
        (lambda b: _recrc(_hb()[:3] + b"\x01" + _hb()[4:]), "length"),  # auth flag, short body
    ],
)
def test_rejections_have_reasons(mutate, reason):
    with pytest.raises(FrameError) as ei:
        P.decode(mutate(_good()))
    assert ei.value.reason == reason


def test_unknown_signal_id_and_name():
    sp = bytearray(P.encode_payload(P.SetPoint(overrides=(("soi_deg", 1.0),))))
    pos = P._SP_HEAD.size + 1
    sp[pos : pos + 2] = (999).to_bytes(2, "big")
    with pytest.raises(FrameError) as ei:
        P.decode(P.encode_frame(P.MsgId.SETPOINT, bytes(sp), 1))
    assert ei.value.reason == "signal" and "999" in str(ei.value)
    # an unknown *name* survives the codec so the server can refuse it by name
    msg = P.decode(P.encode(P.SetPoint(overrides=(("bogus_x", 1.0),)), 1))[1]
    assert msg.overrides == (("bogus_x", 1.0),)


def test_measurement_layout_mismatch_refused():
    payload = bytearray(
        P.encode_measurement_payload(P.Measurement(0.0, 0, 0, P.State.ARMED, False, {}))
    )
    payload[22:26] = b"\x00\x00\x00\x01"  # layout id
    with pytest.raises(FrameError) as ei:
        P.decode(P.encode_frame(P.MsgId.MEASUREMENT, bytes(payload), 1))
    assert ei.value.reason == "layout"


@settings(max_examples=800, deadline=None)
@given(data=st.binary(max_size=300))
def test_fuzz_raw_bytes_only_frame_errors(data):
    try:
        P.decode(data)
    except FrameError as exc:
        assert exc.reason
    # and with a valid header + CRC around random payload bytes
    for mid in P.MsgId:
        framed = P.encode_frame(mid, data, 9)
        try:
            P.decode(framed)
        except FrameError as exc:
            assert exc.reason in ("payload", "signal", "layout")


@pytest.mark.parametrize(
    "seq, expected, lost",
    [
        ([1, 2, 3, 4], ["initial", "ok", "ok", "ok"], 0),
        ([1, 2, 5, 6], ["initial", "ok", "lost_some", "ok"], 2),  # loss
        ([1, 2, 2, 3], ["initial", "ok", "repeated", "ok"], 0),  # duplication
        ([1, 3, 2, 4], ["initial", "lost_some", "wrong_sequence", "ok"], 1),  # reordering
        ([2**32 - 1, 0, 1], ["initial", "ok", "ok"], 0),  # wrap-around
        ([1, 2, 100_000, 100_001], ["initial", "ok", "wrong_sequence", "ok"], 0),  # restart
    ],
)
def test_sequence_classification(seq, expected, lost):
    chk = P.SequenceChecker(max_delta=1000)
    assert [chk.classify(c).value for c in seq] == expected
    assert chk.lost == lost
    assert sum(chk.counts.values()) == len(seq)


def test_protocol_md_signal_table_matches_dictionary():
    import re
    from pathlib import Path

    import plant

    text = (Path(plant.__file__).parent / "link" / "PROTOCOL.md").read_text()
    rows = re.findall(r"^\| (\d+) \| `([a-z_0-9]+)` \| ([^|]+) \|$", text, re.M)
    assert [(int(i), n) for i, n, _ in rows] == list(enumerate(P.STREAM_SIGNALS))
    from plant.signals import BY_NAME

    assert all(BY_NAME[n].unit == u.strip() for _, n, u in rows)
    assert f"0x{P.LAYOUT_ID:08x}" in text
