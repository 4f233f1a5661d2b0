"""E2E receiver: DLC / CRC / counter checks, sequence classification, counts by reason."""

from __future__ import annotations

import pytest

from plant.errors import ConfigError
from plant.link import can


def speed(counter: int, rpm: float = 1000.0) -> bytes:
    return can.encode("PLANT_SPEED", {"speed_rpm": rpm, "torque_nm": 0.0}, counter=counter)


def feed(rx: can.E2EReceiver, counters, frame_id=0x200):
    return [rx.accept(frame_id, speed(c, 1000.0 + i)) for i, c in enumerate(counters)]


def test_consecutive_frames_accepted_across_wrap():
    rx = can.E2EReceiver("PLANT")
    out = feed(rx, [12, 13, 14, 0, 1])
    assert all(f is not None for f in out)
    assert rx.counts["initial"] == 1 and rx.counts["ok"] == 4 and rx.rejected == 0


def test_one_lost_frame_accepted_and_counted():
    rx = can.E2EReceiver("PLANT", max_delta=2)
    out = feed(rx, [3, 4, 6, 7])
    assert out[2] is not None and out[2].lost == 1
    assert rx.counts["lost"] == 1 and rx.rejected == 0


def test_strict_receiver_rejects_any_gap():
    rx = can.E2EReceiver("PLANT", max_delta=1)
    out = feed(rx, [3, 4, 6, 7])
    assert out[2] is None and rx.counts["wrong_sequence"] == 1
    assert out[3] is not None and rx.counts["resync"] == 1


def test_repeated_frame_rejected_and_changes_nothing():
    rx = can.E2EReceiver("PLANT")
    a = rx.accept(0x200, speed(5, 1111.0))
    dup = rx.accept(0x200, speed(5, 2222.0))
    b = rx.accept(0x200, speed(6, 1500.0))
    assert a.values["speed_rpm"] == 1111.0
    assert dup is None and rx.counts["repeated"] == 1
    assert b is not None and b.lost == 0  # the repetition did not move the reference


def test_wrong_sequence_rejected_then_resync():
    rx = can.E2EReceiver("PLANT", max_delta=2)
    out = feed(rx, [0, 1, 9, 10, 11])
    assert out[2] is None and rx.counts["wrong_sequence"] == 1  # jump of 8 rejected
    assert out[3] is not None and rx.counts["resync"] == 1  # 10 follows the candidate 9
    assert out[4] is not None and out[4].lost == 0
    assert [f.values["speed_rpm"] for f in out if f] == [1000.0, 1001.0, 1003.0, 1004.0]


def test_reordered_frames_classified():
    rx = can.E2EReceiver("PLANT", max_delta=2)
    out = feed(rx, [0, 1, 3, 2, 4])
    # 3 after 1: one lost; 2 after 3: delta 14 -> wrong sequence; 4 after 3: ok
    assert out[2] is not None and out[2].lost == 1
    assert out[3] is None and rx.counts["wrong_sequence"] == 1
    assert out[4] is not None and out[4].lost == 0


@pytest.mark.parametrize(
    "data, reason",
    [
        (speed(1)[:6], "dlc"),
        (bytes([speed(1)[0] ^ 0xFF]) + speed(1)[1:], "crc"),
        (bytes(8), "crc"),
    ],
)
def test_bad_frames_counted_by_reason_and_state_unchanged(data, reason):
    rx = can.E2EReceiver("PLANT")
    rx.accept(0x200, speed(0))
    assert rx.accept(0x200, data) is None
    assert rx.counts[reason] == 1
    nxt = rx.accept(0x200, speed(1))
    assert nxt is not None and nxt.lost == 0


def test_unknown_id_and_other_direction():
    rx = can.E2EReceiver("BENCH")
    assert rx.accept(0x7AB, bytes(8)) is None
    assert rx.accept(0x200, speed(0)) is None  # a plant frame seen by the plant: ignored
    assert rx.counts["unknown_id"] == 1
    assert rx.counts["other_direction"] == 1
    assert rx.rejected == 1
    hb = can.encode("BENCH_HEARTBEAT", {}, counter=0)
    assert rx.accept(0x100, hb) is not None


def test_counters_independent_per_message():
    rx = can.E2EReceiver("PLANT")
    assert rx.accept(0x200, speed(4)) is not None
    t = can.encode("PLANT_TIME", {"time_s": 0.5, "state": 1}, counter=11)
    assert rx.accept(can.message("PLANT_TIME").frame_id, t) is not None
    assert rx.accept(0x200, speed(5)) is not None
    assert rx.rejected == 0


def test_max_delta_validated():
    with pytest.raises(ConfigError, match="max_delta"):
        can.E2EReceiver("PLANT", max_delta=0)
