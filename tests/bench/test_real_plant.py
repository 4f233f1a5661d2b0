"""The bench on the real plant (plant.executive.Plant): lockstep in-process for the limit
search, and the embedded UDP server through the CLI (run, resume, status, SIGKILL)."""

from __future__ import annotations

import json
import os
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pandas as pd
import pytest

import plant
from bench.runner import CampaignRunner
from bench.session import BenchSession
from bench.store import Store
from calibrate.benchspec import bench_settings, campaign_record
from calibrate.campaign import loads
from calibrate.cli import main
from plant.executive import Plant
from plant.link.client import PlantClient

pytestmark = [pytest.mark.slow, pytest.mark.timeout(240)]

LIMITS_TOML = """
[campaign]
name = "limit-search"
seed = 5

[plant]
address = "inproc://lockstep"

[factors.soi_deg]
low = -2.0
high = 10.0

[factors.vgt_pct]
low = 25.0
high = 50.0

[[operating_points]]
speed_rpm = 2000.0
torque_nm = 180.0

[[limits]]
signal = "t_exh_c"
warn_high = 680.0
soft_high = 700.0
hard_high = 800.0
persistence_s = 0.3
hysteresis = 10.0

[[limits]]
signal = "pcp_bar"
hard_high = 122.0
persistence_s = 0.1
hysteresis = 3.0

[bench]
settle_s = 1.0
window_s = 1.5
measure_s = 1.0
timeout_s = 30.0
dwell_s = 1.0
max_attempts = 3
steady.speed_rpm = { range = 20.0, slope_per_s = 5.0 }
steady.torque_nm = { range = 8.0, slope_per_s = 3.0 }
steady.t_exh_c = { range = 8.0, slope_per_s = 3.0 }
"""

# steady truth at 2000 rpm / 180 Nm (plant.steady_state): soi 4 / vgt 30 -> t_exh ~600,
# pcp ~110; soi -2 / vgt 45 -> t_exh ~800 (beyond soft 700); soi 10 / vgt 25 -> pcp ~126
# (beyond hard 122)
POINTS = [(4.0, 30.0), (-2.0, 45.0), (10.0, 25.0), (6.0, 30.0)]


def _plan():
    return pd.DataFrame(
        [
            {
                "point_id": i,
                "op_id": 0,
                "speed_rpm": 2000.0,
                "torque_nm": 180.0,
                "soi_deg": soi,
                "vgt_pct": vgt,
                "stage": 0,
                "order": i,
            }
            for i, (soi, vgt) in enumerate(POINTS)
        ]
    )


@pytest.fixture(scope="module")
def limit_run(tmp_path_factory):
    camp = loads(LIMITS_TOML)
    path = tmp_path_factory.mktemp("limits") / "l.db"
    p = Plant("pc-2.0", seed=5)
    store = Store.create(path, campaign_record(camp, LIMITS_TOML), _plan())
    with BenchSession(
        lambda: PlantClient.connect("inproc://lockstep", plant=p, auto_heartbeat=False),
        lockstep=True,
        steps_per_sample=50,
    ) as session:
        CampaignRunner(bench_settings(camp), store, session, progress=False).run()
    yield store
    store.close()


def _truth(**kw):
    return plant.steady_state("pc-2.0", speed_rpm=2000.0, torque_nm=180.0, **kw)


def test_feasible_points_measured_near_truth(limit_run):
    m = limit_run.measurements().set_index("point_id")
    for pid in (0, 3):
        assert m.loc[pid, "status"] == "done"
        assert abs(m.loc[pid, "torque_nm_meas"] - 180.0) <= 2.0
        y = _truth(
            soi_deg=m.loc[pid, "soi_deg"],
            vgt_pct=m.loc[pid, "vgt_pct"],
            rail_bar=m.loc[pid, "rail_bar"],
            egr_pct=m.loc[pid, "egr_pct"],
        )
        assert m.loc[pid, "pcp_bar"] == pytest.approx(y["pcp_bar"], rel=0.03)
        assert m.loc[pid, "t_exh_c"] == pytest.approx(y["t_exh_c"], abs=15.0)


def test_soft_limit_steps_back_and_boundary_is_inside(limit_run):
    m = limit_run.measurements().set_index("point_id")
    assert m.loc[1, "status"] == "infeasible" and "t_exh_c:soft_high" in m.loc[1, "reason"]
    ev = limit_run.limit_events(1)
    trips = ev[(ev["signal"] == "t_exh_c") & (ev["level"] == "soft") & (ev["kind"] == "trip")]
    assert len(trips) >= 2  # stepped back and re-approached with smaller steps
    assert (trips["value"] > 700.0).all()
    b = {f: m.loc[1, f"boundary_{f}"] for f in ("soi_deg", "vgt_pct")}
    assert 30.0 <= b["vgt_pct"] < 45.0  # moved toward the target, stopped short of it
    y = _truth(
        soi_deg=b["soi_deg"],
        vgt_pct=b["vgt_pct"],
        rail_bar=m.loc[0, "rail_bar"],
        egr_pct=m.loc[0, "egr_pct"],
    )
    assert y["t_exh_c"] < 700.0 + 15.0


def test_hard_limit_aborts_and_is_not_exceeded_beyond_persistence(limit_run):
    m = limit_run.measurements().set_index("point_id")
    assert m.loc[2, "status"] == "infeasible" and "pcp_bar:hard_high" in m.loc[2, "reason"]
    ev = limit_run.evidence(2)
    beyond = ev["limits_max_beyond_s"]["pcp_bar:hard_high"]
    assert beyond <= 0.1 + 0.3  # persistence + reaction (overrides dropped at once)
    # the trace shows the plant back below the hard level after the abort
    tr = limit_run.trace(2)
    assert tr["pcp_bar"].iloc[-5:].max() < 122.0
    # and the point after it was measured normally
    assert m.loc[3, "status"] == "done"


# --------------------------------------------------------------------------- CLI, embedded
SMALL = """
[campaign]
name = "cli-embedded"
seed = 1

[plant]
address = "embedded"
max_speedup = 30

[factors.soi_deg]
low = 0.0
high = 6.0

[factors.egr_pct]
low = 0.0
high = 20.0

[[operating_points]]
speed_rpm = 1500.0
torque_nm = 60.0

[[operating_points]]
speed_rpm = 2000.0
torque_nm = 100.0

[design]
type = "lhs_maximin"
points = 3
model_order = 1

[bench]
settle_s = 1.0
window_s = 1.5
measure_s = 1.0
timeout_s = 30.0
dwell_s = 0.5
steady.speed_rpm = { range = 20.0, slope_per_s = 5.0 }
steady.torque_nm = { range = 8.0, slope_per_s = 3.0 }
steady.t_exh_c = { range = 8.0, slope_per_s = 3.0 }
"""


def _env():
    env = dict(os.environ)
    root = str(Path(__file__).resolve().parents[2])
    env["PYTHONPATH"] = root + os.pathsep + env.get("PYTHONPATH", "")
    return env


def _server_children(pid: int) -> list[int]:
    out = subprocess.run(["pgrep", "-P", str(pid)], capture_output=True, text=True)
    return [int(x) for x in out.stdout.split()]


def test_cli_run_embedded_resume_and_status(tmp_path, capsys):
    camp = tmp_path / "small.toml"
    camp.write_text(SMALL)
    store = tmp_path / "small.db"
    assert (
        main(["bench", "run", str(camp), "--store", str(store), "--limit-points", "2", "--json"])
        == 0
    )
    cap = capsys.readouterr()
    first = json.loads(cap.out)
    assert "pt/s" not in cap.err and "%|" not in cap.err  # no progress bar when not a TTY
    assert first["ran"] == 2 and not first["complete"] and first["plant"].startswith("udp://")
    assert main(["bench", "run", str(camp), "--store", str(store), "--json"]) == 0
    second = json.loads(capsys.readouterr().out)
    assert second["resumed"] and second["ran"] == 4 and second["complete"]
    assert second["counts"]["done"] == 6
    assert main(["bench", "run", str(camp), "--store", str(store), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["ran"] == 0  # nothing left
    with Store.open(store, readonly=True) as st:
        m = st.measurements()
        assert (abs(m["torque_nm_meas"] - m["torque_nm"]) <= 2.0).all()
        assert m["nox_g_h"].notna().all() and (m["nox_g_h_sd"] > 0).all()


def test_sigkill_of_the_cli_leaves_no_server_and_resumes(tmp_path):
    camp = tmp_path / "small.toml"
    camp.write_text(SMALL)
    store = tmp_path / "k.db"
    cmd = [sys.executable, "-m", "calibrate", "bench", "run", str(camp), "--store", str(store)]
    proc = subprocess.Popen(
        cmd, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    deadline = time.monotonic() + 60
    done = 0
    while time.monotonic() < deadline and proc.poll() is None:
        if store.exists():
            con = sqlite3.connect(f"file:{store}?mode=ro", uri=True)
            try:
                done = con.execute("SELECT COUNT(*) FROM points WHERE status='done'").fetchone()[0]
            except sqlite3.DatabaseError:
                done = 0
            finally:
                con.close()
            if done >= 2:
                break
        time.sleep(0.05)
    children = _server_children(proc.pid)
    assert children, "embedded plant server not found"
    proc.send_signal(signal.SIGKILL)
    proc.communicate(timeout=10)
    # the embedded server dies with its parent
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline and any(Path(f"/proc/{c}").exists() for c in children):
        time.sleep(0.1)
    alive = [
        c
        for c in children
        if Path(f"/proc/{c}").exists()
        and "zombie" not in Path(f"/proc/{c}/status").read_text().lower()
    ]
    assert not alive
    final = subprocess.run(
        [*cmd, "--json"], env=_env(), capture_output=True, text=True, timeout=120
    )
    assert final.returncode == 0, final.stderr[-2000:]
    summary = json.loads(final.stdout)
    assert summary["complete"] and summary["counts"]["done"] == 6
    assert summary["ran"] <= 6 - 2
    con = sqlite3.connect(store)
    assert con.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
    con.close()


@pytest.mark.network
def test_campaign_over_can_udp_multicast(tmp_path, capsys):
    pytest.importorskip("plant.link.transport_can")
    import random

    from bench.embedded import EmbeddedPlant

    camp = tmp_path / "can.toml"
    camp.write_text(SMALL)
    rng = random.Random(os.getpid())
    group = f"ff11::{rng.randrange(1, 0xFFFF):x}:{rng.randrange(1, 0xFFFF):x}"
    with EmbeddedPlant(
        max_speedup=10, stream_hz=10, watchdog_ms=5000, can=f"udp_multicast/{group}"
    ) as emb:
        assert emb.can_address == f"can://udp_multicast/{group}"
        rc = main(
            [
                "bench",
                "run",
                str(camp),
                "--store",
                str(tmp_path / "can.db"),
                "--plant",
                emb.can_address,
                "--json",
            ]
        )
    out = json.loads(capsys.readouterr().out)
    assert rc == 0 and out["complete"] and out["plant"].startswith("can://")
    assert out["counts"]["done"] == 6
    with Store.open(tmp_path / "can.db", readonly=True) as st:
        m = st.measurements()
        assert (abs(m["torque_nm_meas"] - m["torque_nm"]) <= 2.0).all()
        assert m["t_exh_c"].notna().all()


@pytest.mark.network
def test_lost_link_mid_point_on_the_real_plant(tmp_path, no_thread_leak):
    """Cut the UDP link to a real plant server for 1 s in the middle of a point: the plant's
    watchdog trips, the bench reconnects, resets, re-arms and retries the point."""
    import threading

    from bench_fixtures import UdpProxy

    from bench.embedded import EmbeddedPlant

    camp = loads(SMALL.replace('address = "embedded"', 'address = "udp://127.0.0.1:1"'))
    plan = pd.DataFrame(
        [
            {
                "point_id": i,
                "op_id": 0,
                "speed_rpm": 1500.0,
                "torque_nm": 60.0,
                "soi_deg": 1.0 + 2.0 * i,
                "egr_pct": 5.0 * i,
                "stage": 0,
                "order": i,
            }
            for i in range(3)
        ]
    )
    with EmbeddedPlant(max_speedup=20, stream_hz=20, watchdog_ms=2000) as emb:
        proxy = UdpProxy(int(emb.address.rsplit(":", 1)[1])).start()
        try:
            store = Store.create(tmp_path / "loss.db", campaign_record(camp, SMALL), plan)
            orig = store.mark_running
            cut = threading.Event()

            def mark(pid, sim=None):
                n = orig(pid, sim)
                if pid == 1 and not cut.is_set():
                    cut.set()
                    threading.Timer(0.05, lambda: setattr(proxy, "blocked", True)).start()
                    threading.Timer(1.05, lambda: setattr(proxy, "blocked", False)).start()
                return n

            store.mark_running = mark
            with (
                store,
                BenchSession(
                    lambda: PlantClient.connect(proxy.address, timeout_s=1.0, auto_heartbeat=False),
                    stale_s=0.5,
                ) as session,
            ):
                summary = CampaignRunner(bench_settings(camp), store, session, progress=False).run()
                status = session.status()
                m = store.measurements().set_index("point_id")
                assert list(m["status"]) == ["done"] * 3
                # the point running during the cut (1, or 2 when 1 finished first) was
                # retried once; the others ran once
                assert sorted(m["attempts"]) == [1, 1, 2] and m.loc[0, "attempts"] == 1
                assert summary["reconnects"] >= 1 and proxy.dropped > 0
                # the watchdog tripped during the outage, and was reset by the bench
                assert status["watchdog"]["trips"] >= 1 and status["state"] == "armed"
                assert (abs(m["torque_nm_meas"] - 60.0) <= 2.0).all()
        finally:
            proxy.stop()
