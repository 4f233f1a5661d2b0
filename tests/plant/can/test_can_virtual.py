"""CAN transports on python-can's in-process ``virtual`` bus, around a PlantServer."""

from __future__ import annotations

import contextlib
import itertools
import math
import time
from collections.abc import Iterator

import can as pycan
import pytest

from plant.errors import ConfigError, RemoteError, StreamStale, TransportError
from plant.link import can as codec
from plant.link import protocol as P
from plant.link.client import PlantClient
from plant.link.server import PlantServer, ServerConfig
from plant.link.transport_can import (
    CanClientTransport,
    CanServerTransport,
    check_local_group,
    parse_address,
)
from tests.plant.serve.fakeplant import FakePlant

pytestmark = [pytest.mark.timeout(60)]

_names = itertools.count()


@contextlib.contextmanager
def can_served(clock: str = "fast", **cfg) -> Iterator[tuple[PlantServer, FakePlant, str]]:
    """A PlantServer on a fresh virtual CAN channel, run in a thread; stopped on exit."""
    channel = f"can-test-{next(_names)}-{time.monotonic_ns()}"
    plant = FakePlant()
    # a watchdog of 2 s sim time at <= 4x real time: 500 ms of wall time on a loaded machine
    cfg.setdefault("watchdog_s", 2.0)
    cfg.setdefault("max_speedup", 4.0)
    srv = PlantServer(
        plant, [CanServerTransport("virtual", channel)], ServerConfig(clock=clock, **cfg)
    )
    srv.start()
    try:
        yield srv, plant, f"can://virtual/{channel}"
    finally:
        srv.stop()


def _setpoint_calls(plant):
    return [c for c in plant.calls if c[0] == "set_inputs"]


def test_connect_arm_set_stream_status(no_thread_leak):
    with can_served("fast") as (srv, plant, addr), PlantClient.connect(addr) as c:
        assert c.info["clock"] == "fast" and c.info["dt_s"] == pytest.approx(1e-3)
        assert c.info["watchdog_s"] == pytest.approx(2.0)
        assert c.info["max_speedup"] == pytest.approx(4.0)
        assert c.info["stream_hz"] == pytest.approx(100.0)
        with pytest.raises(RemoteError) as err:
            c.set(torque_demand_nm=50.0)
        assert err.value.code == P.Code.NOT_ARMED
        assert _setpoint_calls(plant) == [] and srv.revision == 0
        c.arm()
        r = c.set(
            dyno_mode="speed",
            dyno_value=1800.0,
            torque_demand_nm=120.0,
            overrides={"soi_deg": 2.5, "vgt_pct": 40.0},
        )
        assert r["revision"] == 1
        assert plant.inputs["dyno_mode"] == "speed"
        assert plant.inputs["dyno_value"] == pytest.approx(1800.0)
        assert plant.overrides == pytest.approx({"soi_deg": 2.5, "vgt_pct": 40.0})
        m = c.wait_for(lambda m: m.revision >= 1 and m.values["speed_rpm"] > 1790, 5.0)
        assert m.state == P.State.ARMED and m.values["torque_nm"] > 100
        assert m.step > 0 and m.time_s == pytest.approx(m.step * 1e-3)
        assert math.isnan(m.values["nox_g_h"])  # not modelled by the fake: NaN, not 0
        c.set(clear_overrides=["soi_deg"])
        assert plant.overrides == pytest.approx({"vgt_pct": 40.0})
        st = c.status()
        assert st["state"] == "armed" and st["watchdog"]["armed"] is True
        assert st["revision"] == 2 and st["safe"] is False
        assert st["stats"]["pacing"]["overruns"] == 0
        c.heartbeat()  # a heartbeat with a reply
        c.disarm()
        assert c.status()["state"] == "disarmed" and plant.safe
        stats = c.stats()
        assert stats["e2e"]["ok"] > 50 and stats.get("rejected.crc", 0) == 0
    server_stats = srv.statistics()["transports"]
    assert next(iter(server_stats.values()))["staged"] >= 3


def _lockstep_run() -> list[tuple[float, int, float, float]]:
    with can_served("lockstep") as (_, plant, addr), PlantClient.connect(addr) as c:
        c.arm()
        c.set(dyno_mode="speed", dyno_value=1500.0, torque_demand_nm=80.0)
        out = []
        for i in range(6):
            # the last steps carry a set-point in the same round trip (co-simulation style)
            m = c.step(25, dyno_value=1600.0) if i >= 4 else c.step(25)
            out.append((m.time_s, m.step, m.values["speed_rpm"], m.values["torque_nm"]))
        assert m.revision == 3 and plant.inputs["dyno_value"] == pytest.approx(1600.0)
        return out


def test_lockstep_steps_are_deterministic(no_thread_leak):
    a = _lockstep_run()
    b = _lockstep_run()
    assert a == b
    assert [s for _, s, _, _ in a] == [25 * (i + 1) for i in range(6)]
    assert a[-1][2] > a[0][2]  # speed moves towards 1500 rpm


class RawBench:
    """A bench speaking raw frames on the bus (to inject bad and partial frames)."""

    def __init__(self, channel: str) -> None:
        self.bus = pycan.Bus(interface="virtual", channel=channel)
        self.tx = codec.AliveCounters()

    def send(
        self,
        name: str,
        values: dict,
        *,
        txn: int = 0,
        counter: int | None = None,
        data: bytes | None = None,
    ) -> None:
        if data is None:
            c = self.tx.next(name) if counter is None else counter
            data = codec.encode(name, values, counter=c, txn=txn)
        self.bus.send(
            pycan.Message(
                arbitration_id=codec.message(name).frame_id, data=data, is_extended_id=False
            )
        )

    def command(self, command: str, request: int, arg: int = 0) -> None:
        self.send(
            "BENCH_COMMAND", {"command": codec.COMMANDS[command], "request": request, "arg": arg}
        )

    def reply(self, request: int, timeout: float = 2.0) -> dict | None:
        rx = codec.E2EReceiver("PLANT")
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            msg = self.bus.recv(0.05)
            if msg is None:
                continue
            fr = rx.accept(msg.arbitration_id, bytes(msg.data))
            if fr is not None and fr.name == "PLANT_REPLY" and fr.values["request"] == request:
                return fr.values
        return None

    def close(self) -> None:
        self.bus.shutdown()


def test_partial_setpoint_and_bad_frames_change_nothing(no_thread_leak):
    # lockstep: sim time (and so the watchdog) stands still while the raw bench is silent
    with can_served("lockstep") as (srv, plant, addr):
        bench = RawBench(addr.removeprefix("can://virtual/"))
        try:
            bench.command("hello", 1)
            assert bench.reply(1) is not None
            bench.command("arm", 2)
            assert bench.reply(2)["code"] == P.Code.OK
            before = len(_setpoint_calls(plant))
            # two staging frames announced, only one sent (the other "lost")
            pairs, mask = codec.setpoint_frames(
                {"dyno_mode": "speed", "dyno_value": 2000.0, "pedal_pct": 30.0}
            )
            assert len(pairs) == 2
            bench.send(pairs[0][0], pairs[0][1], txn=3)
            bench.command("set", 3, mask)
            rep = bench.reply(3)
            assert rep["code"] == P.Code.BAD_REQUEST
            assert rep["detail"] == mask & ~(1 << codec.SETPOINT_MESSAGES.index(pairs[0][0]))
            # the frames of the failed transaction are dropped, even when txn 3 comes again
            bench.send(pairs[1][0], pairs[1][1], txn=3)
            bench.command("set", 19, mask)
            assert bench.reply(19)["code"] == P.Code.BAD_REQUEST
            # a staged frame of another transaction does not complete this one
            bench.send(pairs[1][0], pairs[1][1], txn=9)
            bench.command("set", 4, mask)
            assert bench.reply(4)["code"] == P.Code.BAD_REQUEST
            # bad frames: wrong DLC, wrong CRC, repeated counter, unknown id
            good = codec.encode(
                "BENCH_COMMAND", {"command": codec.COMMANDS["disarm"], "request": 5}, counter=9
            )
            bench.send("BENCH_COMMAND", {}, data=good[:6])
            bench.send("BENCH_COMMAND", {}, data=bytes([good[0] ^ 0x5A]) + good[1:])
            last = (bench.tx.next("BENCH_COMMAND") - 1) % codec.COUNTER_MODULO
            bench.send(
                "BENCH_COMMAND",
                {},
                data=codec.encode(
                    "BENCH_COMMAND",
                    {"command": codec.COMMANDS["disarm"], "request": 6},
                    counter=last,
                ),
            )
            bench.bus.send(pycan.Message(arbitration_id=0x555, data=bytes(8), is_extended_id=False))
            assert bench.reply(5, timeout=0.3) is None and bench.reply(6, timeout=0.3) is None
            assert srv.state == P.State.ARMED  # the rejected disarms did nothing
            assert len(_setpoint_calls(plant)) == before and srv.revision == 0
            # a complete transaction is applied
            for name, fields in pairs:
                bench.send(name, fields, txn=7)
            bench.command("set", 7, mask)
            rep = bench.reply(7)
            assert rep["code"] == P.Code.OK and rep["detail"] == 1
            assert plant.inputs["dyno_value"] == pytest.approx(2000.0)
            assert plant.inputs["pedal_pct"] == pytest.approx(30.0)
            stats = srv.transports[0].stats()
            assert stats["rejected.dlc"] == 1 and stats["rejected.crc"] == 1
            assert stats["rejected.repeated"] == 1 and stats["rejected.unknown_id"] == 1
            assert stats["rejected.incomplete"] == 3
        finally:
            bench.close()


def test_stream_that_stops_is_reported(no_thread_leak):
    with can_served("fast") as (srv, _, addr):
        c = PlantClient.connect(addr, stale_after_s=0.3)
        try:
            assert c.latest(max_age_s=5.0).time_s > 0
            srv.stop()
            time.sleep(0.5)
            with pytest.raises(StreamStale):
                c.latest()
        finally:
            c.close()


def test_bus_errors_are_transport_errors(no_thread_leak, monkeypatch):
    with can_served("fast") as (_, _, addr):
        c = PlantClient.connect(addr, auto_heartbeat=False)
        try:
            bus = c.transport._bus

            def broken_send(msg, timeout=None):
                raise pycan.CanOperationError("bus-off (simulated)")

            monkeypatch.setattr(bus, "send", broken_send)
            with pytest.raises(TransportError, match="bus-off"):
                c.arm()

            def broken_recv(timeout=None):
                raise pycan.CanOperationError("controller error (simulated)")

            monkeypatch.setattr(bus, "recv", broken_recv)
            time.sleep(0.3)
            with pytest.raises(TransportError, match="controller error"):
                c.transport.check()
        finally:
            monkeypatch.undo()
            c.close()


def _feed(t: CanClientTransport, name: str, values: dict):
    m = codec.message(name)
    data = codec.encode(name, values, counter=t._tx.next(name))
    return t._decode_internal(
        pycan.Message(arbitration_id=m.frame_id, data=data, is_extended_id=False)
    )


def test_client_never_holds_values_of_missing_frames():
    t = CanClientTransport("virtual", "unused")  # not started: decode only
    assert _feed(t, "PLANT_SPEED", {"speed_rpm": 1200.0, "torque_nm": 50.0}) is None
    _feed(t, "PLANT_THERMAL", {"t_exh_c": 400.0})
    _feed(t, "PLANT_CYCLE", {"step": 10, "revision": 2})
    m1 = _feed(t, "PLANT_TIME", {"time_s": 0.01, "state": 1})
    assert m1.values["speed_rpm"] == 1200.0 and m1.values["t_exh_c"] == 400.0
    assert m1.step == 10 and m1.revision == 2 and m1.state == P.State.ARMED
    m2 = _feed(t, "PLANT_TIME", {"time_s": 0.02, "state": 1})  # PLANT_SPEED lost this cycle
    assert math.isnan(m2.values["speed_rpm"]) and m2.step == -1
    assert m2.values["t_exh_c"] == 400.0  # slow message, 10 ms old: still valid
    m3 = _feed(t, "PLANT_TIME", {"time_s": 0.5, "state": 1})
    assert math.isnan(m3.values["t_exh_c"])  # slow message too old now
    assert t.counters["stale_messages"] >= 2


def test_addresses_and_local_groups():
    assert parse_address("can://udp_multicast/ff11::1:2?port=43210&fd=false") == (
        "udp_multicast",
        "ff11::1:2",
        {"port": 43210, "fd": False},
    )
    assert parse_address("virtual/bench") == ("virtual", "bench", {})
    assert parse_address("can://udp_multicast") == ("udp_multicast", None, {})
    with pytest.raises(ConfigError, match="interface is missing"):
        parse_address("can:///x")
    with pytest.raises(ConfigError, match="key=value"):
        parse_address("can://virtual/x?port")
    check_local_group("ff11::42")
    for group in ("ff15::1", "239.1.2.3", "ff02::1"):
        with pytest.raises(ConfigError, match="not interface-local"):
            check_local_group(group)
    check_local_group("ff15::1", allow_remote=True)
    with pytest.raises(ConfigError, match="not a multicast"):
        check_local_group("::1")
    with pytest.raises(ConfigError, match="no authentication"):
        CanClientTransport("virtual", "x", key=b"secret")
    t = CanServerTransport("udp_multicast", "ff11::9?port=43999")
    assert t.channel == "ff11::9" and t.bus_kwargs == {"port": 43999}
    assert t.address == "can://udp_multicast/ff11::9?port=43999"
    assert parse_address(t.address) == ("udp_multicast", "ff11::9", {"port": 43999})
    with pytest.raises(ConfigError, match="unknown CAN interface"):
        CanServerTransport("nosuchbus", "x")
    with pytest.raises(ConfigError, match="not interface-local"):
        CanClientTransport("udp_multicast", "ff0e::1")


class _BusOff:
    state = pycan.BusState.ERROR

    def recv(self, timeout=None):  # pragma: no cover - never reached
        return None


class _Passive:
    state = pycan.BusState.PASSIVE

    def recv(self, timeout=None):
        return None


def test_error_passive_is_counted():
    t = CanClientTransport("virtual", "unused")
    t._bus = _Passive()
    assert t._recv_internal(0.0) is None
    assert t.counters["error_passive"] == 1


def test_bus_off_state_is_a_transport_error():
    t = CanClientTransport("virtual", "unused")
    t._bus = _BusOff()
    with pytest.raises(TransportError, match="bus-off"):
        t._recv_internal(0.01)
    t._bus = None
    with pytest.raises(TransportError, match="not open"):
        t._recv_internal(0.01)


def test_serve_cli_refuses_a_group_that_could_leave_the_host(capsys):
    from calibrate.cli import main

    rc = main(["plant", "serve", "--udp", "none", "--can", "udp_multicast/ff0e::1:2"])
    assert rc == 2
    assert "not interface-local" in capsys.readouterr().err


def test_server_stream_schedule_fast_and_slow_messages():
    t = CanServerTransport("virtual", "unused", max_stream_hz=1e6)  # no wall-time cap here
    names_per_cycle = []
    for k in range(25):
        m = P.Measurement(k * 0.01, k * 10, 0, P.State.ARMED, False, {"speed_rpm": 900.0})
        ((frames, _),) = t._encode_measurement(m)
        names_per_cycle.append([codec.message(f.arbitration_id).name for f in frames])
    slow_cycles = [k for k, names in enumerate(names_per_cycle) if "PLANT_THERMAL" in names]
    assert slow_cycles == [0, 10, 20]  # every 100 ms of simulation time
    for k, names in enumerate(names_per_cycle):
        assert names[-2:] == ["PLANT_CYCLE", "PLANT_TIME"]  # PLANT_TIME closes the cycle
        assert "PLANT_SPEED" in names and "PLANT_AIR_2" in names
        assert ("PLANT_STATUS_1" in names) == (k in slow_cycles)
    capped = CanServerTransport("virtual", "unused")  # default: at most 100 cycles/s of wall
    sent = sum(
        bool(capped._encode_measurement(P.Measurement(k * 1e-3, k, 0, P.State.ARMED, False, {})))
        for k in range(50)
    )
    assert 4 <= sent <= 8 and capped.counters["stream_skipped"] >= 42  # burst of 4, then cap


def test_step_reply_never_hands_out_an_older_sample():
    t = CanClientTransport("virtual", "unused")
    _feed(t, "PLANT_CYCLE", {"step": 10, "revision": 0})
    _feed(t, "PLANT_TIME", {"time_s": 0.01, "state": 1})
    reply = {"request": 4, "command": codec.COMMANDS["step"], "code": 0, "state": 1}
    ok = _feed(t, "PLANT_REPLY", {**reply, "detail": 10})
    assert ok.ok and ok.measurement.step == 10 and ok.request_counter == 4
    lost = _feed(t, "PLANT_REPLY", {**reply, "detail": 20})  # its sample never arrived
    assert lost.code == P.Code.PLANT_ERROR and lost.measurement is None
    assert t.counters["step_sample_lost"] == 1


def test_frames_of_an_unclosed_cycle_are_not_carried_into_the_next():
    t = CanClientTransport("virtual", "unused")
    _feed(t, "PLANT_SPEED", {"speed_rpm": 1000.0, "torque_nm": 10.0})
    _feed(t, "PLANT_FUEL", {"fuel_kg_h": 3.0})
    # PLANT_TIME of that cycle lost; the next cycle carries PLANT_SPEED only
    _feed(t, "PLANT_SPEED", {"speed_rpm": 1100.0, "torque_nm": 11.0})
    m = _feed(t, "PLANT_TIME", {"time_s": 0.02, "state": 1})
    assert m.values["speed_rpm"] == 1100.0
    assert math.isnan(m.values["fuel_kg_h"])
    assert t.counters["unclosed_cycles"] == 1
