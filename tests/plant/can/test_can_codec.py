"""Pure CAN codec: byte literals, E2E CRC, round trips (hypothesis), set-point frames."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from plant import signals as sigdict
from plant.errors import FrameError, SignalError
from plant.link import can


def crc8_j1850_bitwise(data: bytes) -> int:
    """Independent reference: CRC-8/SAE-J1850, poly 0x1D, init 0xFF, xorout 0xFF."""
    reg = 0xFF
    for byte in data:
        reg ^= byte
        for _ in range(8):
            reg = ((reg << 1) ^ 0x1D) & 0xFF if reg & 0x80 else (reg << 1) & 0xFF
    return reg ^ 0xFF


def test_crc_check_value_and_data_id():
    assert crc8_j1850_bitwise(b"123456789") == 0x4B
    body = bytes(range(1, 8))
    assert can.e2e_crc(0x200, body) == crc8_j1850_bitwise(b"\x00\x02" + body)
    assert can.e2e_crc(0x201, body) != can.e2e_crc(0x200, body)


def test_plant_speed_byte_literal():
    data = can.encode("PLANT_SPEED", {"speed_rpm": 1500.0, "torque_nm": 100.0}, counter=3)
    # speed raw 6000 at bit 12, torque raw (100 + 1000) / 0.1 = 11000 at bit 27
    word = 3 << 8 | 6000 << 12 | 11000 << 27
    body = word.to_bytes(8, "little")[1:]
    assert data == bytes([crc8_j1850_bitwise(b"\x00\x02" + body)]) + body
    assert data.hex() == "9a0377c157010000"
    frame = can.decode(0x200, data)
    assert frame.name == "PLANT_SPEED"
    assert frame.counter == 3
    assert frame.values == {"speed_rpm": 1500.0, "torque_nm": 100.0}


def test_heartbeat_literal_counter_wraps_at_15():
    counters = can.AliveCounters()
    seen = [counters.next("BENCH_HEARTBEAT") for _ in range(16)]
    assert seen == [*range(15), 0]
    data = can.encode("BENCH_HEARTBEAT", {}, counter=14)
    assert data[1:] == b"\x0e" + bytes(6)
    assert data[0] == crc8_j1850_bitwise(b"\x00\x01\x0e" + bytes(6))


def test_missing_signal_is_not_available_and_values_clamped():
    data = can.encode("PLANT_SPEED", {"speed_rpm": 99999.0}, counter=0)
    frame = can.decode(0x200, data)
    assert frame.values == {"speed_rpm": 8000.0}  # clamped; torque not available
    nan = can.decode(0x200, can.encode("PLANT_SPEED", {"torque_nm": math.nan}, counter=1))
    assert nan.values == {}


def test_encode_refuses_unknown_field_and_text():
    with pytest.raises(SignalError, match="no field 'nox_g_h'"):
        can.encode("PLANT_SPEED", {"nox_g_h": 1.0}, counter=0)
    with pytest.raises(SignalError, match="not a number"):
        can.encode("PLANT_SPEED", {"speed_rpm": "fast"}, counter=0)


@pytest.mark.parametrize(
    "mutate, reason",
    [
        (lambda d: d[:7], "dlc"),
        (lambda d: d + b"\x00", "dlc"),
        (lambda d: bytes([d[0] ^ 0x01]) + d[1:], "crc"),
        (lambda d: d[:5] + bytes([d[5] ^ 0x80]) + d[6:], "crc"),
    ],
)
def test_decode_rejects_before_reading(mutate, reason):
    good = can.encode("PLANT_FUEL", {"fuel_kg_h": 12.5, "power_kw": 80.0}, counter=5)
    with pytest.raises(FrameError) as err:
        can.decode(0x203, mutate(good))
    assert err.value.reason == reason


def test_decode_rejects_counter_15_and_unknown_id():
    fid = can.message("PLANT_TIME").frame_id
    body = bytearray(can.encode("PLANT_TIME", {"time_s": 1.0}, counter=0))
    body[1] |= 0x0F
    body[0] = can.e2e_crc(fid, bytes(body[1:]))
    with pytest.raises(FrameError) as err:
        can.decode(fid, bytes(body))
    assert err.value.reason == "counter"
    with pytest.raises(FrameError) as err:
        can.decode(0x7FF, bytes(8))
    assert err.value.reason == "unknown_id"


def _value_for(f: can.FieldDef) -> st.SearchStrategy[float]:
    top = min(f.raw_max - (1 if f.nullable else 0), round((f.maximum - f.offset) / f.scale))
    return st.integers(0, top).map(lambda r: r * f.scale + f.offset)


@st.composite
def frames(draw):
    m = draw(st.sampled_from(can.layout()))
    values = {
        f.name: draw(_value_for(f)) for f in m.fields if draw(st.booleans()) or not f.nullable
    }
    return m, values, draw(st.integers(0, 14)), draw(st.integers(0, 15))


@settings(max_examples=300, deadline=None)
@given(frames())
def test_round_trip_every_message(case):
    m, values, counter, txn = case
    data = can.encode(m.name, values, counter=counter, txn=txn)
    assert len(data) == can.DLC
    frame = can.decode(m.frame_id, data)
    assert frame.counter == counter
    assert frame.txn == (txn if m.has_txn else 0)
    assert set(frame.values) == set(values)
    for k, v in values.items():
        assert frame.values[k] == pytest.approx(v, abs=m.field_index[k].scale * 1e-6)


@settings(max_examples=200, deadline=None)
@given(st.sampled_from(sigdict.MEASURED), st.floats(-1e5, 1e5))
def test_physical_quantisation_within_half_resolution(name, value):
    m, _ = can.signal_location(name)
    sig = sigdict.get(name)
    frame = can.decode(m.frame_id, can.encode(m.name, {name: value}, counter=0))
    assert frame.values[name] == pytest.approx(sig.clamp(value), abs=sig.resolution / 2 + 1e-9)


@settings(max_examples=200, deadline=None)
@given(st.binary(min_size=0, max_size=12), st.sampled_from([m.frame_id for m in can.layout()]))
def test_fuzz_raw_bytes_only_frame_errors(data, frame_id):
    try:
        frame = can.decode(frame_id, data)
    except FrameError as exc:
        assert exc.reason in ("dlc", "crc", "counter")
    else:
        assert len(data) == 8 and frame.frame_id == frame_id


def test_measurement_frames_cover_all_measured_signals():
    values = {}
    for name in sigdict.MEASURED:
        s = sigdict.get(name)
        values[name] = s.low + round((s.high - s.low) / 3 / s.resolution) * s.resolution
    values["time_s"] = 1.0
    pairs = can.measurement_frames(values)
    assert len(pairs) == 10
    got: dict[str, float] = {}
    for name, fields in pairs:
        m = can.message(name)
        got.update(can.decode(m.frame_id, can.encode(name, fields, counter=0)).values)
    assert set(got) == set(sigdict.MEASURED)
    for k in got:
        assert got[k] == pytest.approx(values[k])
    fast = can.measurement_frames(values, include_slow=False)
    assert "PLANT_THERMAL" not in [n for n, _ in fast] and len(fast) == 9


SETPOINT_CASES = [
    {"dyno_mode": "speed", "dyno_value": 1500.0},
    {"dyno_mode": "torque", "dyno_value": -250.5, "torque_demand_nm": 120.0},
    {"pedal_pct": 35.25, "vehicle_speed_demand_kmh": 50.0},
    {"overrides": {"fuel_mg": 22.5, "soi_deg": -4.5, "vgt_pct": 60.0}},
    {"overrides": {"egr_pct": 12.0}, "clear_overrides": ["rail_bar", "soi_deg"]},
    {"clear_overrides": True},
    {"engine_speed_rpm": 2100.0, "engine_torque_nm": 310.0},
]


@pytest.mark.parametrize("setpoint", SETPOINT_CASES)
def test_setpoint_round_trip(setpoint):
    pairs, mask = can.setpoint_frames(setpoint)
    assert mask == sum(1 << can.SETPOINT_MESSAGES.index(n) for n, _ in pairs)
    decoded = []
    for name, fields in pairs:
        m = can.message(name)
        decoded.append(can.decode(m.frame_id, can.encode(name, fields, counter=0, txn=9)))
    assert all(f.txn == 9 for f in decoded)
    back = can.setpoint_from_frames(decoded)
    assert back.keys() == setpoint.keys()
    for k, v in setpoint.items():
        if k == "overrides":
            assert back[k] == pytest.approx(v)
        elif k == "clear_overrides":
            assert back[k] is True if v is True else sorted(back[k]) == sorted(v)
        elif isinstance(v, str):
            assert back[k] == v
        else:
            assert back[k] == pytest.approx(v, abs=0.05)


@pytest.mark.parametrize(
    "setpoint, name",
    [
        ({"throttle": 3.0}, "throttle"),
        ({"overrides": {"boost": 1.0}}, "boost"),
        ({"clear_overrides": ["nox"]}, "nox"),
        ({"dyno_mode": "warp"}, "dyno_mode"),
        ({"pedal_pct": math.inf}, "pedal_pct"),
    ],
)
def test_setpoint_refuses_with_the_name(setpoint, name):
    with pytest.raises(SignalError, match=name):
        can.setpoint_frames(setpoint)


def test_crc_is_thread_safe():
    """crc.Calculator keeps state in the object; the codec must not share one across threads."""
    import threading

    body = bytes(range(7))
    ref = crc8_j1850_bitwise(b"\x03\x02" + body)
    bad = []
    stop = threading.Event()

    def worker():
        while not stop.is_set():
            if can.e2e_crc(0x203, body) != ref:
                bad.append(1)

    threads = [threading.Thread(target=worker) for _ in range(3)]
    for t in threads:
        t.start()
    stop.wait(0.5)
    stop.set()
    for t in threads:
        t.join()
    assert bad == []
