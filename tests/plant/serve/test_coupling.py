"""The seed paper's check: NEDC 124-140 s, vehicle and engine in two processes over UDP."""

from __future__ import annotations

import time

import numpy as np
import pytest

from plant.cycles import load_cycle
from plant.link.client import PlantClient
from tests.plant.serve import procs

pytestmark = [pytest.mark.network, pytest.mark.slow, pytest.mark.timeout(240)]

T_START, T_CHECK, T_END = 115.0, 124.0, 140.0  # at rest and idling at 115 s


def _drive(addr: str):
    cyc = load_cycle("nedc")
    ts, vs = cyc["time_s"].to_numpy(float), cyc["speed_kmh"].to_numpy(float)
    got = []
    with PlantClient.connect(addr, timeout_s=10.0) as c:
        c.subscribe(
            lambda m: got.append(
                (m.time_s, m.values["vehicle_kmh"], m.values["gear"], m.values["clutch"])
            )
        )
        c.arm()
        t = 0.0
        while t < T_END - T_START - 1e-9:
            c.set(vehicle_speed_demand_kmh=float(np.interp(T_START + t + 0.05, ts, vs)))
            c.step(100)
            t += 0.1
        status = c.status()
        time.sleep(0.1)
    r = np.array(got)
    r[:, 0] += T_START
    return r, status, ts, vs


@pytest.fixture(scope="module")
def engine():
    """One engine server for the three link rates (each coupling resets it at start)."""
    with procs.serve("--part", "engine", "--clock", "lockstep", "--seed", "3") as (eng, _e):
        yield eng


@pytest.mark.parametrize(
    "mode, link_hz", [("m-alpha", 10), ("m-alpha", 100), ("m-alpha", 1000), ("n-alpha", 10)]
)
def test_nedc_split_stays_in_band(mode, link_hz, engine, no_thread_leak):
    with procs.serve(
        "--part",
        "vehicle",
        "--clock",
        "lockstep",
        "--engine",
        engine,
        "--coupling",
        mode,
        "--link-hz",
        str(link_hz),
    ) as (veh, _v):
        t0 = time.monotonic()
        r, status, ts, vs = _drive(veh)
        wall = time.monotonic() - t0
    window = (r[:, 0] >= T_CHECK) & (r[:, 0] <= T_END)
    w = r[window]
    assert len(w) >= 1500  # 100 Hz stream over 16 s
    err = w[:, 1] - np.interp(w[:, 0], ts, vs)
    assert np.max(np.abs(err)) <= 2.0, f"max deviation {np.max(np.abs(err)):.2f} km/h"
    gears = w[:, 2]
    upshifts = int(np.sum(np.diff(gears) > 0.5))
    assert upshifts >= 2 and gears[-1] >= 3 > gears[0]
    clutch = w[:, 3]
    assert clutch.min() < 0.2 and clutch[-1] > 0.95  # opened for the shifts and closed again
    cpl = status["stats"]["coupling"]
    assert cpl["mode"] == mode and cpl["engine_lockstep"]
    assert cpl["exchanges"] == pytest.approx((T_END - T_START) * link_hz, abs=2)
    print(f"{mode} link {link_hz} Hz: max |dv| {np.max(np.abs(err)):.2f} km/h, wall {wall:.1f} s")
