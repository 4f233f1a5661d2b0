"""The XCP slave with pyxcp, the field's open XCP master, as the client (loopback only)."""

from __future__ import annotations

import logging
import re
import subprocess
import sys
import threading
import time
from importlib import resources

import numpy as np
import pytest

from plant.ecu.a2l import a2l_name
from plant.ecu.ecu import baseline_calibration
from plant.ecu.labels import Map
from plant.executive import Plant
from plant.link.xcp.server import for_plant

pyxcp = pytest.importorskip("pyxcp")
from pyxcp import Master  # noqa: E402
from pyxcp.config import create_application_from_config, set_application  # noqa: E402
from pyxcp.daq_stim import DaqList, DaqOnlinePolicy  # noqa: E402
from pyxcp.master.errorhandler import SystemExit as XcpError  # noqa: E402
from pyxcp.types import XcpResponseError  # noqa: E402

pytestmark = pytest.mark.network

DAQ_SIGNALS = (
    "speed_rpm",
    "torque_nm",
    "fuel_mg",
    "soi_deg",
    "rail_bar",
    "egr_pct",
    "vgt_pct",
    "nox_g_h",
    "p_boost_bar",
    "lambda",
)


def master_for(port: int, policy=None, protocol: str = "UDP") -> Master:
    app = create_application_from_config(
        {"Transport": {"Eth": {"host": "127.0.0.1", "port": port, "protocol": protocol}}},
        log_level=logging.WARNING,
    )
    set_application(app)
    return Master("eth", config=app, policy=policy)


def session(x: Master) -> None:
    """CONNECT and GET_COMM_MODE_INFO (pyxcp needs the block-mode limits for push())."""
    x.connect()
    x.getCommModeInfo()


class Collect(DaqOnlinePolicy):
    """Keeps every decoded DAQ sample: (list, slave timestamp ns, values by name)."""

    def initialize(self):
        self.rows = []

    def on_daq_list(self, daq_list, timestamp0, timestamp1, payload):
        names = [h[0] for h in self.daq_lists[daq_list].headers]
        self.rows.append((daq_list, timestamp1, dict(zip(names, payload, strict=True))))

    def finalize(self):
        pass


@pytest.fixture
def ecu():
    plant = Plant("pc-2.0", noise=False)
    srv = for_plant(plant, "127.0.0.1:0").start()
    port = int(srv.address.rsplit(":", 1)[1])
    yield plant, srv, port
    srv.close()


def a2l_objects(text: str) -> dict[str, tuple[str, int]]:
    """name -> (type, address) of every CHARACTERISTIC and AXIS_PTS in an A2L text."""
    out = {}
    for m in re.finditer(r"/begin CHARACTERISTIC (\S+) \"[^\"]*\"\s+(\w+) (0x[0-9A-F]+)", text):
        out[m[1]] = (m[2], int(m[3], 16))
    for m in re.finditer(r"/begin AXIS_PTS (\S+) \"[^\"]*\"\s+(0x[0-9A-F]+)", text):
        out[m[1]] = ("AXIS_PTS", int(m[2], 16))
    return out


def test_identifier_a2l_and_every_label_agree_with_the_baseline(ecu):
    _plant, _srv, port = ecu
    cal = baseline_calibration("pc-2.0")
    with master_for(port) as x:
        session(x)
        assert x.identifier(1) == a2l_name("pc-2.0")
        text = x.identifier(4)
        shipped = resources.files("plant.ecu").joinpath("data/plant_ecu_pc_2_0.a2l")
        assert a2l_objects(text) == a2l_objects(shipped.read_text(encoding="utf-8"))
        objects = a2l_objects(text)
        axes = {"EngSpd_Ax": cal.SOI_Main_KF.x, "TrqDem_Ax": cal.SOI_Main_KF.y}
        axes["AccPed_Ax"] = cal.PedalToTrq_KF.y
        for name, (kind, address) in objects.items():
            if kind == "AXIS_PTS":
                want = axes[name]
            elif kind in ("MAP", "CURVE"):
                want = getattr(cal, name).z
            elif kind == "VALUE" and hasattr(cal, name):
                want = np.array([getattr(cal, name)])
            else:  # online override labels: off
                want = np.zeros(5 if kind == "VAL_BLK" else 1)
            x.setMta(address)
            got = np.frombuffer(x.fetch(want.size * 8), "<f8")
            np.testing.assert_array_equal(got, np.ravel(want), err_msg=name)
        x.disconnect()


def test_download_of_a_map_changes_the_engine_as_the_same_map_loaded_at_start(ecu):
    plant, _srv, port = ecu
    cal = baseline_calibration("pc-2.0")
    soi = Map(cal.SOI_Main_KF.x, cal.SOI_Main_KF.y, cal.SOI_Main_KF.z - 3.0, name="SOI_Main_KF")
    address = a2l_objects(
        resources.files("plant.ecu")
        .joinpath("data/plant_ecu_pc_2_0.a2l")
        .read_text(encoding="utf-8")
    )["SOI_Main_KF"][1]
    before = plant.step(10)
    with master_for(port) as x:
        session(x)
        x.push(address, 0, np.ascontiguousarray(soi.z).tobytes())
        x.getStatus()  # ends the download sequence: published
        x.setMta(address)
        assert x.fetch(soi.z.size * 8) == np.ascontiguousarray(soi.z).tobytes()
        x.disconnect()
    after = plant.step(20)
    assert after["soi_deg"] == pytest.approx(before["soi_deg"] - 3.0, abs=0.01)
    ref = Plant("pc-2.0", noise=False, calibration=cal.replace(SOI_Main_KF=soi))
    for p in (plant, ref):
        p.reset()
        p.set_inputs(dyno_mode="speed", dyno_value=2200.0, torque_demand_nm=180.0)
    assert plant.step(800) == ref.step(800)


def test_calibration_pages_checksum_and_write_protection(ecu):
    plant, _srv, port = ecu
    mem = plant.ecu_memory
    item = mem.layout.by_name["IdleSpd_Set"]
    with master_for(port) as x:
        session(x)
        x.setMta(item.address)
        x.push(item.address, 0, np.float64(760.0).tobytes())
        x.setCalPage(0x02, 0, 1)  # tool reads the reference page
        assert x.getCalPage(0x02, 0) == 1
        assert np.frombuffer(x.shortUpload(8, item.address), "<f8")[0] == 800.0
        with pytest.raises((XcpResponseError, XcpError)) as err:
            x.push(item.address, 0, np.float64(1.0).tobytes())
        assert "ERR_WRITE_PROTECTED" in str(err.value)
        x.setCalPage(0x01, 0, 1)  # ECU runs on the reference page
        assert plant.step(20) and plant.calibration.IdleSpd_Set == 800.0
        x.setCalPage(0x83, 0, 0)  # both back to the working page
        assert plant.step(20) and plant.calibration.IdleSpd_Set == 760.0
        x.setMta(mem.layout.by_name["EngSpd_Ax"].address)
        res = x.buildChecksum(mem.layout.cal_size)
        assert res.checksum == mem.checksum(
            mem.layout.by_name["EngSpd_Ax"].address, mem.layout.cal_size
        )
        x.copyCalPage(0, 1, 0, 0)  # restore the working page from the reference
        assert plant.step(20) and plant.calibration.IdleSpd_Set == 800.0
        x.disconnect()


def test_daq_of_ten_signals_at_10_ms_loses_nothing(ecu, no_thread_leak):
    plant, srv, port = ecu
    lay = plant.ecu_memory.layout
    daq = DaqList(
        name="ten",
        event_num=1,
        stim=False,
        enable_timestamps=True,
        measurements=[(n, lay.by_name[n].address, 0, "F32") for n in DAQ_SIGNALS],
        priority=0,
        prescaler=1,
    )
    policy = Collect([daq])
    truth: list[tuple[int, np.ndarray]] = []
    stop = threading.Event()
    started = threading.Event()
    sample = srv.slave.sample

    def recording_sample(steps: int, time_s: float) -> None:  # what the ECU RAM held
        if round(time_s * 1000) % 10 == 0:
            truth.append((round(time_s * 1e6), plant.ecu_memory.meas.copy()))
        sample(steps, time_s)

    srv.slave.sample = recording_sample

    def run() -> None:  # the plant at ~4x real time, 1 ms steps
        t0 = time.perf_counter()
        started.wait(10)
        k = 0
        while not stop.is_set() and k < 4000:
            plant.step(1)
            k += 1
            lag = t0 + k * 2.5e-4 - time.perf_counter()
            if lag > 0:
                time.sleep(lag)

    th = threading.Thread(target=run, name="test-plant")
    th.start()
    try:
        with master_for(port, policy) as x:
            session(x)
            policy.setup()
            policy.start()
            started.set()
            th.join(30)
            time.sleep(0.2)
            policy.stop()
            x.disconnect()
    finally:
        stop.set()
        started.set()
        th.join(10)
    rows = policy.rows
    ts = np.array([r[1] for r in rows]) // 1000  # ns -> us, relative to the first sample
    assert len(rows) >= 350
    assert len(rows) == len(truth), "lost or duplicated samples"
    assert np.all(np.diff(ts) == 10_000), "lost, duplicated or late samples"
    assert np.all(np.diff([t for t, _ in truth]) == 10_000)
    slots = {
        n: list(lay.by_name).index(n) - list(lay.by_name).index("speed_rpm") for n in DAQ_SIGNALS
    }
    for (_, _, values), (_, ram) in zip(rows, truth, strict=True):
        for n in DAQ_SIGNALS:
            assert values[n] == ram[slots[n]], n
    assert srv.counters.get("malformed", 0) == 0


def test_serve_cli_with_xcp_calibrates_the_running_plant(tmp_path):
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "calibrate",
            "plant",
            "serve",
            "--udp",
            "127.0.0.1:0",
            "--xcp",
            "127.0.0.1:0",
            "--clock",
            "fast",
            "--max-speedup",
            "2",
            "--duration-s",
            "40",
            "--no-noise",
            "--json",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        port = None
        deadline = time.monotonic() + 60
        while port is None and time.monotonic() < deadline:
            line = proc.stdout.readline()
            if not line:
                break
            if line.startswith("listening xcp://"):
                port = int(line.strip().rsplit(":", 1)[1])
        assert port, proc.stderr.read() if proc.poll() is not None else "no xcp line"
        policy = Collect(
            [DaqList("soi", 2, False, True, [("soi_deg", 0x20000 + 4 * 4, 0, "F32")], 0, 1)]
        )
        with master_for(port, policy) as x:
            session(x)
            assert x.identifier(1) == "plant_ecu_pc_2_0"
            objects = a2l_objects(x.identifier(4))
            policy.setup()
            policy.start()
            time.sleep(1.0)
            address = objects["SOI_Main_KF"][1]
            x.setMta(address)
            z = np.frombuffer(x.fetch(14 * 14 * 8), "<f8")
            x.push(address, 0, (z + 2.0).tobytes())
            x.getStatus()
            time.sleep(1.5)
            policy.stop()
            x.disconnect()
        soi = [r[2]["soi_deg"] for r in policy.rows]
        assert len(soi) > 10
        assert soi[-1] == pytest.approx(soi[0] + 2.0, abs=0.02)
    finally:
        proc.terminate()
        out, err = proc.communicate(timeout=30)
    assert proc.returncode == 0, err
    assert '"xcp"' in out


def test_xcp_on_tcp_on_the_same_port(ecu):
    plant, _srv, port = ecu
    lay = plant.ecu_memory.layout
    policy = Collect(
        [
            DaqList(
                "t",
                0,
                False,
                True,
                [("speed_rpm", lay.by_name["speed_rpm"].address, 0, "F32")],
                0,
                1,
            )
        ]
    )
    item = lay.by_name["Start_Fuel"]
    with master_for(port, policy, protocol="TCP") as x:
        session(x)
        assert x.identifier(1) == a2l_name("pc-2.0")
        x.push(item.address, 0, np.float64(12.5).tobytes())
        assert np.frombuffer(x.shortUpload(8, item.address), "<f8")[0] == 12.5
        policy.setup()
        policy.start()
        for _ in range(50):
            plant.step(1)
        time.sleep(0.3)
        policy.stop()
        x.disconnect()
    assert plant.calibration.Start_Fuel == 12.5
    ts = np.array([r[1] for r in policy.rows]) // 1000
    assert len(ts) == 50 and np.all(np.diff(ts) == 1000)
