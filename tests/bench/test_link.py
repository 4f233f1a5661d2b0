"""The bench over the real UDP link (in-process plant server around the synthetic engine):
streaming session, heartbeats keeping the watchdog fed, link loss and reconnect."""

from __future__ import annotations

import threading
import time

import pandas as pd
import pytest
from bench_fixtures import SMALL_TOML, SyntheticPlantModel

from bench.runner import CampaignRunner
from bench.session import BenchSession
from bench.store import Store
from calibrate.benchspec import bench_settings, campaign_record
from calibrate.campaign import loads
from plant.link.client import PlantClient
from plant.link.server import PlantServer, ServerConfig
from plant.link.transport_udp import UdpServerTransport

pytestmark = [pytest.mark.network, pytest.mark.timeout(120)]

TOML = (
    SMALL_TOML.split("[bench]")[0]
    + """
[bench]
settle_s = 0.5
window_s = 0.6
measure_s = 0.4
timeout_s = 8.0
dwell_s = 0.3
steady.torque_nm = { range = 5.0, slope_per_s = 4.0 }
steady.t_exh_c = { range = 4.0, slope_per_s = 3.0 }
"""
)

CONFIG = dict(clock="fast", stream_hz=50.0, watchdog_s=0.5, max_speedup=10.0)


def _plan(n):
    return pd.DataFrame(
        [
            {
                "point_id": i,
                "op_id": i // 3,
                "speed_rpm": 1500.0 + 500 * (i // 3),
                "torque_nm": 80.0,
                "soi_deg": -2.0 + 2.0 * (i % 3),
                "egr_pct": 5.0 * (i % 3),
                "stage": 0,
                "order": i,
            }
            for i in range(n)
        ]
    )


def _server(plant, port=0):
    st = UdpServerTransport("127.0.0.1", port)
    server = PlantServer(plant, [st], ServerConfig(**CONFIG))
    server.start()
    return server, st


def test_campaign_over_udp_stream(tmp_path, no_thread_leak):
    plant = SyntheticPlantModel(seed=1)
    server, st = _server(plant)
    try:
        camp = loads(TOML)
        addr = st.address
        with Store.create(tmp_path / "u.db", campaign_record(camp, TOML), _plan(3)) as store:
            with BenchSession(
                lambda: PlantClient.connect(addr, auto_heartbeat=False), stale_s=1.0
            ) as session:
                summary = CampaignRunner(bench_settings(camp), store, session, progress=False).run()
            m = store.measurements()
            assert list(m["status"]) == ["done"] * 3
            assert (abs(m["torque_nm_meas"] - 80.0) < 1.5).all()
            assert summary["samples"] > 100 and summary["reconnects"] == 0
        status = server.status()
        # heartbeats from the session kept the watchdog fed: never tripped
        assert status["state"] == "disarmed" and status["watchdog"]["trips"] == 0
    finally:
        server.stop()


def test_link_loss_mid_point_retried_after_reconnect(tmp_path, no_thread_leak):
    plant = SyntheticPlantModel(seed=2)
    server, st = _server(plant)
    port = st.port
    servers = [server]
    camp = loads(TOML)
    addr = st.address

    def blip():
        # wait until the bench is in the middle of point 1, then drop the link for 0.8 s
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            if store_state.get("running_seen"):
                break
            time.sleep(0.01)
        servers[0].stop()
        time.sleep(0.8)
        servers.append(_server(plant, port)[0])

    store_state: dict[str, bool] = {}
    try:
        with Store.create(tmp_path / "l.db", campaign_record(camp, TOML), _plan(3)) as store:
            orig = store.mark_running

            def mark(pid, sim=None):
                n = orig(pid, sim)
                if pid == 1:
                    store_state["running_seen"] = True
                return n

            store.mark_running = mark
            t = threading.Thread(target=blip, name="blip")
            t.start()
            try:
                with BenchSession(
                    lambda: PlantClient.connect(addr, auto_heartbeat=False, timeout_s=0.3),
                    stale_s=0.5,
                ) as session:
                    summary = CampaignRunner(
                        bench_settings(camp), store, session, progress=False
                    ).run()
            finally:
                t.join()
            m = store.measurements().set_index("point_id")
            assert list(m["status"]) == ["done"] * 3
            assert m.loc[1, "attempts"] == 2 and m.loc[0, "attempts"] == 1
            assert summary["reconnects"] >= 1
            assert store.integrity_check() == "ok"
    finally:
        for s in servers:
            s.stop()


class _SlowClient:
    """Records set-points; the first set blocks until released (a slow link)."""

    def __init__(self):
        import threading

        self.sets = []
        self.gate = threading.Event()
        self.info = {}

    def arm(self):
        pass

    def disarm(self):
        pass

    def status(self):
        return {"state": "armed"}

    def heartbeat(self):
        pass

    def subscribe(self, cb):
        return None

    def close(self):
        pass

    def set(self, **sp):
        self.gate.wait(5)
        self.sets.append(sp)


def test_sender_merges_pending_setpoints_latest_wins(no_thread_leak):
    client = _SlowClient()
    with BenchSession(lambda: client, heartbeat_s=0.05) as s:
        s.send(torque_demand_nm=10.0)  # taken by the sender thread, blocked in set()
        time.sleep(0.05)
        s.send(torque_demand_nm=20.0, overrides={"soi_deg": 1.0})
        s.send(clear_overrides=True)  # supersedes the pending override
        s.send(torque_demand_nm=30.0, overrides={"egr_pct": 5.0})
        client.gate.set()
        s.flush()
    assert client.sets[0] == {"torque_demand_nm": 10.0}
    assert client.sets[1] == {
        "torque_demand_nm": 30.0,
        "clear_overrides": True,
        "overrides": {"egr_pct": 5.0},
    }
    assert s.coalesced == 2
