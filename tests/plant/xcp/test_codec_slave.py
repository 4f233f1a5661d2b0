"""XCP codec and command processor: byte literals in and out, no sockets."""

from __future__ import annotations

import struct

import numpy as np
import pytest

from plant.ecu.ecu import baseline_calibration
from plant.ecu.memory import CAL_BASE, MEAS_BASE, EcuMemory
from plant.link.xcp import codec as C
from plant.link.xcp.server import XcpServer
from plant.link.xcp.slave import XcpSlave


def test_ethernet_framing_round_trips_and_refuses_bad_lengths():
    # LEN=2, CTR=1, CONNECT normal mode
    assert C.frame(1, bytes.fromhex("FF00")) == bytes.fromhex("02000100FF00")
    two = bytes.fromhex("02000100FF00") + bytes.fromhex("01000200FD")
    assert C.unframe(two) == [(1, b"\xff\x00"), (2, b"\xfd")]
    for bad in ("0200", "05000100FF00", "00000100", "02000100FF0001"):
        with pytest.raises(C.CodecError):
            C.unframe(bytes.fromhex(bad))


def test_response_layouts():
    p = C.SlaveParams()
    # RESOURCE CAL/PAG+DAQ, COMM_MODE_BASIC optional (Intel, byte granularity), MAX_CTO 255,
    # MAX_DTO 1400 (0x0578 little endian), protocol 1, transport 1
    assert C.connect_response(p) == bytes.fromhex("FF0580FF78050101")
    assert C.error(C.ERR_CMD_UNKNOWN) == bytes.fromhex("FE20")
    assert C.status_response(0x40) == bytes.fromhex("FF4000000000")
    assert C.comm_mode_info_response(p) == bytes.fromhex("FF000100FF000010")
    assert C.daq_resolution_info_response(p) == bytes.fromhex("FF0108010034" + "0100")


@pytest.fixture
def slave():
    mem = EcuMemory(baseline_calibration("pc-2.0"))
    s = XcpSlave(mem, lambda: 1.25, ident="plant_ecu_pc_2_0")
    assert s.handle(bytes.fromhex("FF00"))[0] == 0xFF
    return s


def cmd(hexstr: str) -> bytes:
    return bytes.fromhex(hexstr.replace(" ", ""))


def test_commands_are_ignored_before_connect():
    s = XcpSlave(EcuMemory(baseline_calibration("pc-2.0")), lambda: 0.0, ident="x")
    assert s.handle(cmd("FD")) is None
    assert s.counters["not_connected"] == 1


def test_get_id_points_the_mta_at_the_name(slave):
    res = slave.handle(cmd("FA01"))
    n = struct.unpack_from("<I", res, 4)[0]
    assert res[:2] == b"\xff\x00" and n == len("plant_ecu_pc_2_0")
    assert slave.handle(bytes((0xF5, n))) == b"\xff" + b"plant_ecu_pc_2_0"


def test_set_mta_upload_download_and_checksum(slave):
    item = slave.memory.layout.by_name["IdleSpd_Set"]
    addr = struct.pack("<I", item.address).hex()
    assert slave.handle(cmd("F6000000" + addr)) == b"\xff"
    res = slave.handle(cmd("F508"))
    assert struct.unpack("<d", res[1:])[0] == 800.0
    assert slave.handle(cmd("F6000000" + addr)) == b"\xff"
    assert slave.handle(b"\xf0\x08" + struct.pack("<d", 750.0)) == b"\xff"
    assert slave.memory.calibration.IdleSpd_Set == 800.0  # not yet published
    res = slave.handle(cmd("F4080000" + addr))  # SHORT_UPLOAD ends the download sequence
    assert struct.unpack("<d", res[1:])[0] == 750.0
    assert slave.memory.calibration.IdleSpd_Set == 750.0
    size = slave.memory.layout.cal_size
    slave.handle(cmd("F6000000" + struct.pack("<I", CAL_BASE).hex()))
    res = slave.handle(cmd("F3000000" + struct.pack("<I", size).hex()))
    assert res[1] == C.CHECKSUM_CRC_32
    assert struct.unpack_from("<I", res, 4)[0] == slave.memory.checksum(CAL_BASE, size)


def test_master_block_download_and_sequence_error(slave):
    item = slave.memory.layout.by_name["SOI_Main_KF"]
    new = np.ascontiguousarray(slave.memory.calibration.SOI_Main_KF.z + 1.0).tobytes()[:400]
    slave.handle(cmd("F6000000" + struct.pack("<I", item.address).hex()))
    assert slave.handle(bytes((0xF0, 255)) + new[:253]) is None  # block: no response yet
    assert slave.handle(bytes((0xEF, 1)) + new[253:254]) == bytes.fromhex("FE2902")
    assert slave.memory.dirty
    slave.handle(cmd("F6000000" + struct.pack("<I", item.address).hex()))
    assert slave.handle(bytes((0xF0, 255)) + new[:253]) is None
    assert slave.handle(bytes((0xEF, 2)) + new[253:255]) == b"\xff"
    slave.handle(cmd("FD"))
    got = slave.memory.calibration.SOI_Main_KF.z.ravel()
    np.testing.assert_array_equal(got[:31], np.frombuffer(new[:248], "<f8"))


@pytest.mark.parametrize(
    ("packet", "response"),
    [
        ("C5", "FE20"),  # unknown command
        ("F6", "FE21"),  # SET_MTA without its address
        ("F4080000" + "00000000", "FE24"),  # SHORT_UPLOAD outside the image
        ("F4080001" + struct.pack("<I", CAL_BASE).hex(), "FE22"),  # address extension 1
        ("F500", "FE22"),  # UPLOAD of 0 bytes
        ("EA0300", "FE27"),  # GET_CAL_PAGE with an invalid mode
        ("EB010002", "FE26"),  # SET_CAL_PAGE to page 2
        ("EB010100", "FE28"),  # SET_CAL_PAGE of segment 1
        ("E400000001", "FE23"),  # COPY_CAL_PAGE onto the reference page
        ("D5001100", "FE30"),  # ALLOC_DAQ of 17 lists (16 offered)
        ("D400000001", "FE29"),  # ALLOC_ODT before ALLOC_DAQ
        ("E1FF0400" + struct.pack("<I", MEAS_BASE).hex(), "FE29"),  # WRITE_DAQ without pointer
        ("DE010000", "FE22"),  # START_STOP_DAQ_LIST of a list that does not exist
        ("D7000900", "FE22"),  # GET_DAQ_EVENT_INFO of event 9
        ("FC", "FE00"),  # SYNCH
    ],
)
def test_errors_answer_the_standard_code_and_change_nothing(slave, packet, response):
    before = slave.memory.image_checksum()
    assert slave.handle(cmd(packet)) == cmd(response)
    assert slave.memory.image_checksum() == before


def test_download_into_measurement_or_reference_page_is_write_protected(slave):
    before = slave.memory.image_checksum()
    slave.handle(cmd("F6000000" + struct.pack("<I", MEAS_BASE).hex()))
    assert slave.handle(cmd("F00400000000")) == cmd("FE23")
    end = CAL_BASE + slave.memory.layout.cal_size - 4
    slave.handle(cmd("F6000000" + struct.pack("<I", end).hex()))
    assert slave.handle(cmd("F0080000000000000000")) == cmd("FE24")  # beyond the last label
    assert slave.handle(cmd("EB020001")) == b"\xff"  # tool on the reference page
    slave.handle(cmd("F6000000" + struct.pack("<I", CAL_BASE).hex()))
    assert slave.handle(cmd("F00400000000")) == cmd("FE23")
    assert slave.memory.image_checksum() == before


def test_dynamic_daq_sends_timestamped_dtos_on_its_event(slave):
    sent = []
    slave.send_dto = sent.append
    lay = slave.memory.layout
    slave.memory.meas[:] = np.arange(len(slave.memory.meas), dtype="<f4")
    a = struct.pack("<I", lay.by_name["speed_rpm"].address).hex()
    b = struct.pack("<I", lay.by_name["nox_g_h"].address).hex()
    for c, r in [
        ("D6", "FF"),
        ("D5000100", "FF"),
        ("D400000001", "FF"),
        ("D30000000002", "FF"),
        ("E20000000000", "FF"),
        ("E1FF0400" + a, "FF"),
        ("E1FF0400" + b, "FF"),
        ("E1FF0400" + a, "FE22"),  # past the last entry
        ("E010000001000100", "FF"),  # timestamps, event 1 (10 ms), prescaler 1
        ("DE020000", "FF00"),  # select, first PID 0
        ("DD01", "FF"),
    ]:
        assert slave.handle(cmd(c)) == cmd(r), c
    assert slave.memory.sampler is slave
    for ms in range(0, 30):
        slave.sample(ms, ms / 1000.0)
    nox = list(lay.by_name).index("nox_g_h") - list(lay.by_name).index("speed_rpm")
    want = [b"\x00" + struct.pack("<Iff", t * 1000, 0.0, float(nox)) for t in (0, 10, 20)]
    assert sent == want
    assert slave.handle(cmd("DD00")) == b"\xff"
    assert slave.memory.sampler is None


def test_random_datagrams_leave_the_image_unchanged_and_the_server_answering():
    mem = EcuMemory(baseline_calibration("pc-2.0"))
    srv = XcpServer(mem, lambda: 0.0, "127.0.0.1", 0)
    before = mem.image_checksum()
    rng = np.random.default_rng(13)
    for _ in range(100_000):
        n = int(rng.integers(1, 40))
        srv._datagram(rng.bytes(n), ("udp", ("127.0.0.1", 9)))
    assert mem.image_checksum() == before
    assert srv.counters["malformed"] > 90_000
    assert srv.slave.handle(cmd("FF00"))[0] == 0xFF


def test_random_commands_of_a_connected_master_leave_the_image_unchanged():
    mem = EcuMemory(baseline_calibration("pc-2.0"))
    srv = XcpServer(mem, lambda: 0.0, "127.0.0.1", 0)
    peer = ("udp", ("127.0.0.1", 9))
    srv._datagram(C.frame(0, cmd("FF00")), peer)
    before = mem.image_checksum()
    codes = np.array([*sorted(C.COMMAND_NAMES), 0xC5, 0x10], dtype=np.uint8)
    rng = np.random.default_rng(7)
    for k in range(100_000):
        body = bytes((int(rng.choice(codes)),)) + rng.bytes(int(rng.integers(0, 12)))
        srv._datagram(C.frame(k, body), peer)
        if not srv.slave.connected:
            srv._datagram(C.frame(0, cmd("FF00")), peer)
    srv.slave.idle()
    assert mem.image_checksum() == before
    c = srv.counters
    assert c["commands"] > 100_000 and c["err_unknown"] > 1000 and c["err_syntax"] > 1000


def test_a_new_master_takes_the_session_over_others_are_dropped():
    mem = EcuMemory(baseline_calibration("pc-2.0"))
    srv = XcpServer(mem, lambda: 0.0, "127.0.0.1", 0)
    a, b = ("udp", ("127.0.0.1", 9)), ("udp", ("127.0.0.1", 10))
    srv._datagram(C.frame(0, cmd("FF00")), a)
    srv._datagram(C.frame(1, cmd("D6")), a)
    srv._datagram(C.frame(2, cmd("D5000100")), a)
    srv._datagram(C.frame(0, cmd("FD")), b)
    assert srv.counters["foreign"] == 1 and srv._peer == a
    srv._datagram(C.frame(0, cmd("FF00")), b)
    assert srv.counters["takeover"] == 1 and srv._peer == b


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--xcp", "192.0.2.7:5555"], "non-loopback"),
        (["--xcp", "127.0.0.1:nope"], "--xcp"),
    ],
)
def test_serve_refuses_a_bad_xcp_address(args, message, capsys):
    from calibrate.cli import main

    assert main(["plant", "serve", "--udp", "127.0.0.1:0", "--duration-s", "1", *args]) == 2
    assert message in capsys.readouterr().err


def test_the_epk_at_addr_epk_is_the_one_in_the_a2l(slave):
    from plant.ecu.a2l import dumps
    from plant.ecu.memory import EPK_ADDRESS

    text = dumps(baseline_calibration("pc-2.0"))
    epk = text.split("    EPK ", 1)[1].split("\n", 1)[0].strip('"').encode()
    assert f"ADDR_EPK 0x{EPK_ADDRESS:08X}" in text
    res = slave.handle(bytes((0xF4, len(epk), 0, 0)) + struct.pack("<I", EPK_ADDRESS))
    assert res == b"\xff" + epk
    slave.handle(cmd("F6000000" + struct.pack("<I", EPK_ADDRESS).hex()))
    assert slave.handle(cmd("F00100")) == cmd("FE23")
