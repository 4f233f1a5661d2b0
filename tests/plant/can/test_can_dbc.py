"""The shipped DBC equals what plant.link.can derives, and matches the signal dictionary."""

from __future__ import annotations

import itertools
import subprocess
import sys

import cantools
import pytest

from plant import signals as sigdict
from plant.link import can


@pytest.fixture(scope="module")
def shipped():
    return can.load_dbc(can.default_dbc_path())


def test_shipped_dbc_is_current():
    assert can.default_dbc_path().read_bytes().decode("utf-8") == can.dbc_string()


def test_every_signal_scaling_range_unit_matches_dictionary(shipped):
    for sig in sigdict.SIGNALS:
        carriers = [
            (m, s)
            for m in shipped.messages
            for s in m.signals
            if s.name == sig.name and (m.senders == ["PLANT"] or sig.kind == "setpoint")
        ]
        assert len(carriers) == 1, sig.name
        msg, s = carriers[0]
        assert msg.name == sig.can_message or msg.name.startswith(sig.can_message + "_")
        assert s.scale == pytest.approx(sig.resolution)
        assert s.offset == pytest.approx(sig.low)
        assert s.minimum == pytest.approx(sig.low)
        assert s.maximum == pytest.approx(sig.high)
        assert (s.unit or "") == sig.unit
        assert s.length == sig.can_bits
        assert s.byte_order == "little_endian" and not s.is_signed


def test_signals_in_table_order_without_overlap(shipped):
    order = {s.name: i for i, s in enumerate(sigdict.SIGNALS)}
    for msg in shipped.messages:
        assert msg.length == 8
        spans = sorted((s.start, s.start + s.length, s.name) for s in msg.signals)
        assert spans[0][:2] == (0, 8) and spans[1][:2] == (8, 12)
        for (_, end, _), (start, _, _) in itertools.pairwise(spans):
            assert start >= end
        assert spans[-1][1] <= 64
        dict_starts = [s.start for s in msg.signals if s.name in order and msg.senders == ["PLANT"]]
        dict_order = [
            order[s.name]
            for s in sorted(msg.signals, key=lambda s: s.start)
            if s.name in order and msg.senders == ["PLANT"]
        ]
        assert dict_order == sorted(dict_order)
        assert len(dict_starts) == len(dict_order)


def test_cycle_times_and_senders(shipped):
    by_name = {m.name: m for m in shipped.messages}
    assert by_name["PLANT_SPEED"].cycle_time == 10
    assert by_name["PLANT_THERMAL"].cycle_time == 100
    assert by_name["PLANT_STATUS_1"].cycle_time == 100
    assert by_name["BENCH_HEARTBEAT"].cycle_time == 50
    assert by_name["BENCH_COMMAND"].cycle_time is None
    assert {m.senders[0] for m in shipped.messages} == {"PLANT", "BENCH"}
    assert "GenMsgCycleTime" in can.dbc_string()
    names = {m.name for m in shipped.messages}
    assert {"PLANT_AIR_1", "PLANT_AIR_2", "PLANT_ACTUATORS_1", "PLANT_ACTUATORS_2"} <= names


def test_foreign_tool_decodes_our_frames(shipped):
    """A plain cantools user with only the DBC file reads our frames."""
    data = can.encode("PLANT_AIR_2", {"p_boost_bar": 2.3456, "p_exh_bar": 3.1}, counter=7)
    decoded = shipped.decode_message(0x208, data)
    assert decoded["p_boost_bar"] == pytest.approx(2.3456)
    assert decoded["p_exh_bar"] == pytest.approx(3.1)
    assert decoded["e2e_counter"] == 7
    raw = shipped.get_message_by_name("BENCH_DYNO").encode(
        {
            "e2e_crc": 0,
            "e2e_counter": 2,
            "txn": 5,
            "dyno_mode": 2,
            "dyno_value_valid": 1,
            "dyno_value": 1800.0,
        },
        strict=False,
    )
    data = bytes([can.e2e_crc(0x110, raw[1:])]) + raw[1:]
    frame = can.decode(0x110, data)
    assert frame.txn == 5
    assert can.setpoint_from_frames([frame]) == {"dyno_mode": "speed", "dyno_value": 1800.0}


def test_write_dbc_script(tmp_path):
    out = tmp_path / "plant.dbc"
    res = subprocess.run(
        [sys.executable, "-m", "plant.link.can", "--write-dbc", str(out)],
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert res.returncode == 0, res.stderr
    assert out.read_text() == can.dbc_string()
    assert cantools.database.load_file(str(out)).get_message_by_name("PLANT_TIME")
    assert can.main(["--check-dbc", str(out)]) == 0
    out.write_text(out.read_text().replace("PLANT_TIME", "PLANT_CLOCK"))
    assert can.main(["--check-dbc", str(out)]) == 1
