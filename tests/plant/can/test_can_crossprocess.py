"""Cross-process CAN: `calibrate plant serve --can udp_multicast/ff11::...` as a subprocess.

Loopback only: the group is interface-local (ff11::) and sent with hop limit 0; the test uses
its own group and port so it cannot see other tests' frames. Bounded: every wait has a
timeout and the server is stopped (SIGINT, then kill) in all cases.
"""

from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import sys
import threading
import time

import pytest

from plant.errors import RemoteError
from plant.link import protocol as P
from plant.link.client import PlantClient

pytestmark = [pytest.mark.network, pytest.mark.slow, pytest.mark.timeout(120)]


def _read_line(proc: subprocess.Popen, prefix: str, timeout_s: float) -> str:
    box: list[str] = []

    def reader() -> None:
        for line in proc.stdout:
            if line.startswith(prefix):
                box.append(line.strip())
                return

    t = threading.Thread(target=reader, daemon=True)
    t.start()
    t.join(timeout_s)
    if not box:
        raise AssertionError(f"server did not print {prefix!r} within {timeout_s} s")
    return box[0]


@pytest.fixture
def can_server():
    rnd = random.Random(os.getpid() ^ time.monotonic_ns())
    group = f"ff11::c4:{rnd.randrange(1, 0xFFFF):x}:{os.getpid() & 0xFFFF:x}"
    port = rnd.randrange(44000, 45000)
    cmd = [
        sys.executable,
        "-m",
        "calibrate",
        "plant",
        "serve",
        "--udp",
        "none",
        "--can",
        f"udp_multicast/{group}?port={port}",
        "--clock",
        "realtime",
        "--watchdog-ms",
        "1500",
        "--duration-s",
        "90",
        "--json",
    ]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        line = _read_line(proc, "listening can://", 60.0)
        assert line == f"listening can://udp_multicast/{group}?port={port}"
        yield proc, line.removeprefix("listening ")
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
            try:
                proc.wait(15)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(5)


def test_serve_over_udp_multicast(can_server):
    proc, address = can_server
    with PlantClient.connect(address, timeout_s=2.0) as c:
        assert c.info["clock"] == "realtime" and c.info["watchdog_s"] == pytest.approx(1.5)
        m = c.latest()
        assert 600.0 < m.values["speed_rpm"] < 1000.0  # idling
        assert m.values["t_exh_c"] > 0 and m.values["lambda"] > 1.0
        with pytest.raises(RemoteError) as err:
            c.set(torque_demand_nm=50.0)
        assert err.value.code == P.Code.NOT_ARMED
        c.arm()
        rev = c.set(dyno_mode="speed", dyno_value=1500.0, torque_demand_nm=80.0)["revision"]
        m = c.wait_for(lambda m: m.revision >= rev and abs(m.values["speed_rpm"] - 1500) < 40, 15.0)
        assert m.state == P.State.ARMED
        st = c.status()
        assert st["state"] == "armed" and st["watchdog"]["tripped"] is False
        link = c.stats()
        assert link["e2e"]["ok"] > 100
        assert not any(k.startswith("rejected.") for k in link)
    # the client is gone: no heartbeat, the plant's watchdog trips (1.5 s) and latches
    time.sleep(1.8)
    with PlantClient.connect(address, timeout_s=2.0, auto_heartbeat=False) as c:
        end = time.monotonic() + 10.0  # a loaded machine may run the server late
        while (st := c.status())["state"] != "tripped" and time.monotonic() < end:
            time.sleep(0.2)
        assert st["state"] == "tripped" and st["watchdog"]["tripped"] is True
        assert st["safe"] is True
        with pytest.raises(RemoteError) as err:
            c.arm()
        assert err.value.code == P.Code.TRIPPED
        c.reset()
        c.arm()
        assert c.status()["state"] == "armed"
        c.disarm()
    proc.send_signal(signal.SIGINT)
    out, err_text = proc.communicate(timeout=20)
    assert proc.returncode == 0, err_text
    stats = json.loads(out.strip().splitlines()[-1])["statistics"]
    link = next(v for k, v in stats["transports"].items() if k.startswith("can://"))
    assert link["rx"] >= 15 and link["e2e"]["ok"] >= 10
    assert not any(k.startswith("rejected.") for k in link)
    assert stats["watchdog_trips"] == 1
