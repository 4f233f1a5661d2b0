"""Cross-process: ``calibrate plant serve`` as a subprocess, the client in the test."""

from __future__ import annotations

import json
import signal
import time

import pytest

from plant.errors import RemoteError, SignalError
from plant.link import protocol as P
from plant.link.client import PlantClient
from tests.plant.serve import procs

pytestmark = [pytest.mark.network, pytest.mark.slow, pytest.mark.timeout(120)]


def test_serve_set_stream_status_and_clean_shutdown(no_thread_leak):
    with procs.serve("--clock", "realtime", "--json") as (addr, proc):
        with PlantClient.connect(addr, timeout_s=2.0) as c:
            with pytest.raises(RemoteError):
                c.set(torque_demand_nm=50.0)  # not armed
            c.arm()
            r = c.set(dyno_mode="speed", dyno_value=1500.0, torque_demand_nm=80.0)
            m = c.wait_for(
                lambda m: (
                    m.revision >= r["revision"] and abs(m.values["speed_rpm"] - 1500.0) < 20.0
                ),
                10.0,
            )
            assert m.values["torque_nm"] > 20.0 and m.state == P.State.ARMED
            st = c.status()
            assert st["clock"] == "realtime" and st["state"] == "armed"
            assert st["stats"]["pacing"]["ticks"] > 100
            with pytest.raises(SignalError, match="not_a_factor"):
                c.set(overrides={"not_a_factor": 1.0})
        rc = procs.stop(proc, signal.SIGINT)
        out = json.loads(proc.stdout.read().strip().splitlines()[-1])
    assert rc == 0
    stats = out["statistics"]
    assert stats["steps"] > 100 and "lateness" in stats["pacing"]
    assert stats["transports"][addr]["rx"] > 3


@pytest.mark.parametrize("how", ["sigstop", "sigkill"])
def test_watchdog_trips_when_the_client_stops(how, no_thread_leak):
    with (
        procs.serve("--clock", "realtime", "--watchdog-ms", "200") as (addr, _srv),
        procs.python("tests.plant.serve.client_proc", addr) as client,
        PlantClient.connect(addr, auto_heartbeat=False, timeout_s=2.0) as observer,
    ):
        procs.read_line(client, "armed", 120.0)
        time.sleep(0.6)  # heartbeats flow: three timeouts long without a trip
        st = observer.status()
        assert st["state"] == "armed" and st["watchdog"]["trips"] == 0
        client.send_signal(signal.SIGSTOP if how == "sigstop" else signal.SIGKILL)
        t0 = time.monotonic()
        m = observer.wait_for(lambda m: m.state == P.State.TRIPPED, 5.0)
        assert time.monotonic() - t0 < 1.5
        assert m.safe
        st = observer.status()
        assert st["state"] == "tripped" and st["safe"] and st["watchdog"]["trips"] == 1
        assert st["watchdog"]["late_us"]["max_us"] < 20_000  # detected within steps
        with pytest.raises(RemoteError) as ei:
            observer.arm()
        assert ei.value.code == P.Code.TRIPPED


def _lockstep_run(addr):
    with PlantClient.connect(addr, timeout_s=5.0) as c:
        got = []
        c.subscribe(lambda m: got.append((m.time_s, tuple(m.values.values()))))
        c.arm()
        c.set(dyno_mode="speed", dyno_value=1200.0, torque_demand_nm=60.0)
        a = c.step(500)
        c.set(overrides={"soi_deg": 2.0}, torque_demand_nm=90.0)
        b = c.step(500)
        end = time.monotonic() + 3.0
        while len(got) < 100 and time.monotonic() < end:
            time.sleep(0.01)
        return repr((got, a.values, b.values))


def test_lockstep_two_runs_identical_streams(no_thread_leak):
    runs = []
    for _ in range(2):
        with procs.serve("--clock", "lockstep", "--seed", "7") as (addr, _p):
            runs.append(_lockstep_run(addr))
    assert runs[0] == runs[1]
    assert runs[0].count("(") > 100  # 100 stream samples compared


@pytest.mark.parametrize(
    "args, message",
    [
        (["--udp", "0.0.0.0:0"], "allow-remote"),
        (["--udp", "127.0.0.1:0", "--allow-remote"], "requires --key"),
        (["--udp", "127.0.0.1:0", "--watchdog-ms", "50"], "watchdog"),
        (["--udp", "127.0.0.1:x"], "not a number"),
        (["--udp", "127.0.0.1:0", "--part", "vehicle"], "--engine"),
        (["--udp", "127.0.0.1:0", "--key", "/nonexistent/key"], "does not exist"),
    ],
)
def test_cli_bad_input_exit_2(args, message, capsys):
    from calibrate.cli import main

    rc = main(["plant", "serve", *args])
    err = capsys.readouterr().err
    assert rc == 2, err
    assert message in err and len(err.strip().splitlines()) == 1


def test_serve_loads_a_calibration_file(tmp_path, no_thread_leak):
    import dataclasses

    from plant.ecu.ecu import baseline_calibration
    from plant.ecu.formats import dump_file
    from plant.ecu.labels import to_caldata

    cal = dataclasses.replace(baseline_calibration("pc-2.0"), IdleSpd_Set=1000.0)
    path = tmp_path / "idle1000.dcm"
    dump_file(to_caldata(cal), path)
    with (
        procs.serve("--clock", "lockstep", "--cal", str(path), "--no-noise") as (addr, _p),
        PlantClient.connect(addr, timeout_s=5.0) as c,
    ):
        m = c.step(3000)
    assert abs(m.values["speed_rpm"] - 1000.0) < 15.0  # the file's idle set-point, not 800
