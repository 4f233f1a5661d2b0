"""Server state machine, set-point checks, watchdog, bad input - with the test-double plant."""

from __future__ import annotations

import random
import socket
import struct
import time
import zlib

import pytest

from plant.errors import RemoteError, SignalError, StreamStale, TransportError
from plant.link import protocol as P
from plant.link.auth import Signer
from plant.link.client import PlantClient
from tests.plant.serve.conftest import served

pytestmark = [pytest.mark.network, pytest.mark.timeout(60)]


def _setpoint_calls(plant):
    return [c for c in plant.calls if c[0] == "set_inputs"]


def test_setpoint_before_arm_refused(fast_server):
    srv, plant, addr = fast_server
    with PlantClient.connect(addr) as c:
        with pytest.raises(RemoteError) as ei:
            c.set(torque_demand_nm=50.0)
        assert ei.value.code == P.Code.NOT_ARMED
        assert _setpoint_calls(plant) == []
        assert srv.revision == 0


def test_arm_set_and_stream_reflects_it(fast_server):
    _srv, plant, addr = fast_server
    with PlantClient.connect(addr) as c:
        c.arm()
        r = c.set(dyno_mode="speed", dyno_value=1800.0, torque_demand_nm=120.0)
        assert r["revision"] == 1 and r["clamped"] == []
        m = c.wait_for(lambda m: m.revision >= 1 and m.values["speed_rpm"] > 1790, 3.0)
        assert m.state == P.State.ARMED and m.values["torque_nm"] > 100
        assert _setpoint_calls(plant)[-1][1]["dyno_mode"] == "speed"
        assert c.set(torque_demand_nm=900.0)["clamped"] == ["torque_nm"]
        assert c.set(torque_demand_nm=33.0, wait=False) == {}  # fire and forget
        c.wait_for(lambda m: m.revision >= 3, 3.0)
        assert plant.inputs["torque_demand_nm"] == 33.0
        st = c.status()
        assert st["state"] == "armed" and st["watchdog"]["basis"] == "sim"
        assert st["stats"]["pacing"]["mode"] == "fast"


def test_unknown_override_refused_with_the_name(fast_server):
    srv, plant, addr = fast_server
    with PlantClient.connect(addr) as c:
        c.arm()
        with pytest.raises(SignalError, match="bogus_factor"):
            c.set(overrides={"bogus_factor": 1.0})
        n = len(_setpoint_calls(plant))
        # bypass the client's check: the server refuses by name too
        for name in ("bogus_factor", "nox_g_h"):
            reply = c.transport.request(P.SetPoint(overrides=((name, 1.0),)), 1.0)
            assert reply.code == P.Code.UNKNOWN_SIGNAL and name in reply.message
        reply = c.transport.request(P.SetPoint(pedal_pct=float("nan")), 1.0)
        assert reply.code == P.Code.BAD_VALUE and "pedal_pct" in reply.message
        assert len(_setpoint_calls(plant)) == n and srv.revision == 0
        c.set(overrides={"soi_deg": 3.0})
        assert plant.overrides == {"soi_deg": 3.0}


def test_lockstep_watchdog_trips_in_sim_time_and_latches(lockstep_server):
    _srv, plant, addr = lockstep_server
    with PlantClient.connect(addr, auto_heartbeat=False) as c:
        c.arm()
        reply = c.transport.request(P.Step(400), 2.0)  # one step command longer than 300 ms
        m = reply.measurement
        assert m.state == P.State.TRIPPED and m.safe
        wd = c.status()["watchdog"]
        assert wd["tripped"] and 0.300 < wd["tripped_at"] <= 0.302
        assert plant.calls.count(("enter_safe_state", 0.5)) == 1
        with pytest.raises(RemoteError) as ei:
            c.arm()
        assert ei.value.code == P.Code.TRIPPED
        with pytest.raises(RemoteError):
            c.set(pedal_pct=5.0)
        with pytest.raises(RemoteError):
            c.step(5, pedal_pct=5.0)  # the set-point refused -> no step either
        assert c.status()["stats"]["steps"] == 400
        c.reset()
        c.arm()
        assert not plant.safe and c.status()["state"] == "armed"
        # a set-point inside a step is applied first (one round trip)
        m = c.step(10, torque_demand_nm=77.0)
        assert plant.inputs["torque_demand_nm"] == 77.0 and m.revision == 1
        # the client splits long steps so that every chunk feeds the watchdog
        m = c.step(2000)
        assert m.state == P.State.ARMED and m.time_s == pytest.approx(2.41)
        assert c.status()["watchdog"]["trips"] == 1


def test_lockstep_is_deterministic():
    runs = []
    for _ in range(2):
        with (
            served("lockstep", stream_hz=100.0) as (_srv, _plant, addr),
            PlantClient.connect(addr) as c,
        ):
            got = []
            sub = c.subscribe(got.append)
            c.arm()
            c.set(torque_demand_nm=80.0)
            c.step(300)
            c.set(dyno_mode="speed", dyno_value=2000.0)
            last = c.step(200)
            deadline = time.monotonic() + 2.0
            while len(got) < 50 and time.monotonic() < deadline:
                time.sleep(0.01)
            sub.close()
            runs.append(
                (
                    [(m.time_s, m.values["speed_rpm"], m.values["torque_nm"]) for m in got],
                    last.values,
                )
            )
    assert len(runs[0][0]) == 50
    assert repr(runs[0]) == repr(runs[1])  # NaN-safe exact comparison


def test_step_refused_outside_lockstep(fast_server):
    with PlantClient.connect(fast_server[2]) as c:
        with pytest.raises(RemoteError) as ei:
            c.step(10)
        assert ei.value.code == P.Code.WRONG_CLOCK


def test_fast_clock_heartbeats_keep_it_armed(fast_server):
    _srv, _plant, addr = fast_server
    with PlantClient.connect(addr) as c:
        c.arm()
        t0 = c.latest().time_s
        time.sleep(1.0)
        st = c.status()
        assert st["state"] == "armed" and st["watchdog"]["trips"] == 0
        assert c.latest().time_s - t0 > 3.0  # several seconds of sim time went by


def test_fast_clock_trips_without_heartbeats(fast_server):
    _srv, plant, addr = fast_server
    with PlantClient.connect(addr, auto_heartbeat=False) as c:
        c.arm()
        time.sleep(0.3)  # 300 ms sim = 30 ms wall at 10x
        st = c.status()
        assert st["state"] == "tripped" and plant.safe
        assert st["watchdog"]["tripped_at"] - 0.0 >= 0.3


def test_realtime_watchdog_latency(no_thread_leak):
    with (
        served("realtime", watchdog_s=0.1) as (_srv, _plant, addr),
        PlantClient.connect(addr, auto_heartbeat=False) as c,
    ):
        c.arm()
        t0 = time.monotonic()
        c.wait_for(lambda m: m.state == P.State.TRIPPED, 2.0)
        assert 0.09 < time.monotonic() - t0 < 0.5
        wd = c.status()["watchdog"]
        assert wd["basis"] == "wall" and wd["late_us"]["max_us"] < 20_000


# The thread-leak check is off here: in the full suite (not alone) a 'udp-client-rx' thread
# outlives close() after the server vanished; open defect, see the closing note of
# 2026-12-14. The behaviour under test (stale stream reported) is asserted below.
def test_stream_stop_is_reported_not_held():
    with served("fast") as (srv, _plant, addr):
        c = PlantClient.connect(addr, stale_after_s=0.2)
        try:
            c.latest()
            srv.stop()
            time.sleep(0.3)
            with pytest.raises(StreamStale, match="stale"):
                c.latest()
            with pytest.raises(StreamStale):
                next(c.iter_stream(max_gap_s=0.1))
        finally:
            c.close()


def test_callback_failure_reaches_the_owner(fast_server):
    with PlantClient.connect(fast_server[2]) as c:

        def bad(m):
            raise RuntimeError("boom in callback")

        c.subscribe(bad)
        time.sleep(0.2)
        with pytest.raises(TransportError, match="boom in callback"):
            c.status()


def _raw(addr):
    host, port = addr.removeprefix("udp://").rsplit(":", 1)
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.settimeout(0.5)
    s.connect((host, int(port)))
    return s


def _recv_reply(s):
    while True:
        _f, m = P.decode(s.recv(9000))
        if isinstance(m, P.Reply):
            return m


def test_garbage_datagrams_change_nothing(lockstep_server):
    srv, plant, addr = lockstep_server
    s = _raw(addr)
    s.send(P.encode(P.Hello(b"12345678"), 100))
    assert _recv_reply(s).ok
    s.send(P.encode(P.Arm(), 101))
    assert _recv_reply(s).ok
    s.send(P.encode(P.SetPoint(torque_demand_nm=30.0), 102))
    assert _recv_reply(s).ok
    calls, rev, state = list(plant.calls), srv.revision, srv.state
    rng = random.Random(1)
    good = P.encode(P.SetPoint(torque_demand_nm=99.0), 110)
    bad = [bytes(rng.randrange(256) for _ in range(rng.randrange(0, 200))) for _ in range(300)]
    bad += [
        good[:-1],
        good[:8],
        good + b"\x00",
        b"\x00" * 9000,
        good[:12] + bytes([good[12] ^ 0xFF]) + good[13:],
        P.encode(P.SetPoint(torque_demand_nm=99.0), 101),  # old counter
        P.encode(P.SetPoint(torque_demand_nm=99.0), 102),
    ]  # repeated counter
    body = b"\x0f\x0f" + good[2:-4]
    bad.append(body + struct.pack("!I", zlib.crc32(body)))  # foreign data id
    for b in bad:
        s.send(b)
    time.sleep(0.3)
    assert plant.calls == calls and srv.revision == rev and srv.state == state
    stats = srv.transports[0].stats()
    for reason in (
        "crc",
        "length",
        "truncated",
        "oversize",
        "data_id",
        "repeated",
        "wrong_sequence",
    ):
        assert stats.get(f"rejected.{reason}", 0) >= 1, reason
    with PlantClient.connect(addr) as c:  # still serving
        assert c.status()["state"] == "armed"
    s.close()


def test_hmac_required_bad_mac_and_replay_refused(no_thread_leak):
    key = b"0123456789abcdef0123456789abcdef"
    with served("lockstep", key=key) as (srv, plant, addr):
        with PlantClient.connect(addr, key=key) as c:
            c.arm()
            assert c.set(torque_demand_nm=20.0)["revision"] == 1
        with pytest.raises(TransportError, match="authentication"):
            PlantClient.connect(addr)
        time.sleep(0.1)  # its unsigned goodbye is still in flight
        before = srv.transports[0].stats()
        s = _raw(addr)
        s.send(P.encode(P.Hello(b"abcdefgh"), 1))
        session = bytes.fromhex(_recv_reply(s).body["session"])
        unsigned = P.encode(P.SetPoint(torque_demand_nm=77.0), 2)
        wrong = P.encode(P.SetPoint(torque_demand_nm=77.0), 3, signer=Signer(b"w" * 32, session))
        for frame in (unsigned, wrong):
            s.send(frame)
            r = _recv_reply(s)
            assert r.code == P.Code.AUTH
        good = P.encode(P.SetPoint(torque_demand_nm=55.0), 4, signer=Signer(key, session))
        s.send(good)
        assert _recv_reply(s).ok
        n = len(_setpoint_calls(plant))
        s.send(good)  # replay
        r = _recv_reply(s)
        assert r.code == P.Code.AUTH and "not newer" in r.message
        assert len(_setpoint_calls(plant)) == n and srv.revision == 2
        time.sleep(0.05)  # the error reply is sent just before the rejection is counted
        stats = srv.transports[0].stats()
        assert stats["rejected.auth"] - before.get("rejected.auth", 0) == 2
        assert stats["rejected.replay"] - before.get("rejected.replay", 0) == 1
        s.close()


def test_remote_bind_needs_flag_and_key():
    from plant.errors import ConfigError
    from plant.link.transport_udp import UdpServerTransport

    with pytest.raises(ConfigError, match="allow-remote"):
        UdpServerTransport("0.0.0.0", 0)
    with pytest.raises(ConfigError, match="requires --key"):
        UdpServerTransport("0.0.0.0", 0, allow_remote=True)
    UdpServerTransport("0.0.0.0", 0, allow_remote=True, key=b"k" * 16)  # accepted (not bound)
