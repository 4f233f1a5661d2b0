"""Dask distributed benches on a two-process LocalCluster: 2 workers store what 1 worker
stores, a worker SIGKILLed mid-group loses nothing, resume over another worker count, bad
addresses refused with exit code 2."""

from __future__ import annotations

import os
import signal
import socket
import threading
import time

import numpy as np
import pytest

from bench.runner import run_campaign
from bench.store import Store
from calibrate.benchspec import bench_spec
from calibrate.campaign import loads
from calibrate.cli import main
from calibrate.planning import plan_from_campaign

pytestmark = [pytest.mark.slow, pytest.mark.network, pytest.mark.timeout(300)]

TOML = """
[campaign]
name = "distributed"
seed = 1

[plant]
address = "inproc://lockstep"
clock = "lockstep"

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

[[operating_points]]
speed_rpm = 1800.0
torque_nm = 80.0

[design]
type = "lhs_maximin"
points = 4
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

SIGNALS = ["fuel_kg_h", "t_exh_c", "nox_g_h", "torque_nm_meas", "soot_g_h"]


@pytest.fixture(scope="module")
def campaign():
    camp = loads(TOML, source="distributed.toml")
    return camp, plan_from_campaign(camp)


@pytest.fixture(scope="module")
def cluster():
    """A two-process cluster the tests start themselves (reached through ``scheduler``)."""
    from distributed import Client, LocalCluster

    with (
        LocalCluster(
            n_workers=2,
            threads_per_worker=1,
            processes=True,
            dashboard_address=":0",
            silence_logs=50,
        ) as lc,
        Client(lc, set_as_default=False) as client,
    ):
        yield lc.scheduler_address, client


def _measured(path):
    with Store.open(path, readonly=True) as st:
        m = st.measurements().set_index("point_id").sort_index()
        return m, st.counts()


@pytest.fixture(scope="module")
def one_worker(tmp_path_factory, campaign):
    """The reference: the campaign on a LocalCluster of one worker (the runner's own)."""
    camp, plan = campaign
    path = tmp_path_factory.mktemp("one") / "one.db"
    summary = run_campaign(bench_spec(camp, TOML), plan, path, workers=1, progress=False)
    assert summary["workers"] == 1 and summary["complete"]
    return _measured(path)[0]


def test_two_workers_store_what_one_worker_stores(tmp_path, campaign, cluster, one_worker):
    camp, plan = campaign
    address, _ = cluster
    path = tmp_path / "two.db"
    summary = run_campaign(bench_spec(camp, TOML), plan, path, scheduler=address, progress=False)
    m, counts = _measured(path)
    assert summary["workers"] == 2 and counts["done"] == counts["total"] == len(plan.points)
    assert len(summary["points_by_worker"]) == 2  # both workers measured
    assert sum(summary["points_by_worker"].values()) == len(plan.points)
    assert list(m["status"]) == list(one_worker["status"]) == ["done"] * len(m)
    # same seed and the same start per operating point: identical means, not just close
    np.testing.assert_array_equal(m[SIGNALS].to_numpy(), one_worker[SIGNALS].to_numpy())
    assert np.isfinite(m[SIGNALS].to_numpy()).all()
    assert (m["attempts"] == 1).all()


def test_worker_sigkilled_mid_group_loses_nothing(tmp_path, campaign, cluster, one_worker):
    from bench.distributed import worker_progress

    camp, plan = campaign
    address, client = cluster
    path = tmp_path / "kill.db"
    out: dict[str, object] = {}

    def run():
        try:
            out["summary"] = run_campaign(
                bench_spec(camp, TOML), plan, path, scheduler=address, progress=False
            )
        except BaseException as exc:  # handed to the test thread
            out["error"] = exc

    runner = threading.Thread(target=run, name="distributed-run")
    runner.start()
    killed = None
    deadline = time.monotonic() + 120
    while killed is None and runner.is_alive() and time.monotonic() < deadline:
        states = client.run(worker_progress, on_error="ignore")
        busy = [st for st in states.values() if st["op_id"] is not None and st["done"] >= 1]
        if busy:  # a worker with at least one point of its group done, in the middle of it
            killed = busy[0]
            os.kill(int(killed["pid"]), signal.SIGKILL)
        else:
            time.sleep(0.05)
    runner.join(timeout=180)
    assert not runner.is_alive()
    assert "error" not in out, out.get("error")
    assert killed is not None, "no worker was caught in the middle of a group"
    with pytest.raises(ProcessLookupError):
        os.kill(int(killed["pid"]), 0)
    m, counts = _measured(path)
    # every point once, measured; the killed group ran again from the initial plant state
    assert counts["done"] == counts["total"] == len(plan.points)
    assert sorted(m.index) == sorted(plan.points["point_id"])
    assert (m["attempts"] == 1).all()
    np.testing.assert_array_equal(m[SIGNALS].to_numpy(), one_worker[SIGNALS].to_numpy())
    with Store.open(path, readonly=True) as st:
        # one evidence row and one trace per point: nothing committed twice
        assert len(st.traced_points()) == len(plan.points)


def test_resume_with_another_worker_count(tmp_path, campaign, cluster):
    camp, plan = campaign
    address, _ = cluster
    path = tmp_path / "resume.db"
    spec = bench_spec(camp, TOML)
    first = run_campaign(spec, plan, path, scheduler=address, limit_points=5, progress=False)
    assert first["ran"] == 5 and not first["complete"]
    second = run_campaign(spec, plan, path, workers=1, progress=False)
    assert second["resumed"] and second["ran"] == len(plan.points) - 5 and second["complete"]
    m, counts = _measured(path)
    assert counts["done"] == len(plan.points) and (m["attempts"] == 1).all()


def test_bad_cluster_addresses_exit_2(tmp_path, capsys):
    camp = tmp_path / "c.toml"
    camp.write_text(TOML)
    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    store = tmp_path / "s.db"
    rc = main(["bench", "run", str(camp), "--store", str(store), "--scheduler", "nowhere"])
    assert rc == 2 and "'nowhere'" in capsys.readouterr().err
    bad = f"tcp://127.0.0.1:{port}"
    rc = main(["bench", "run", str(camp), "--store", str(store), "--scheduler", bad])
    assert rc == 2 and bad in capsys.readouterr().err
    assert not store.exists()  # refused before the store is made
    rc = main(["bench", "run", str(camp), "--store", str(store), "--workers", "0"])
    assert rc == 2 and "workers" in capsys.readouterr().err
    bad_camp = tmp_path / "bad.toml"
    bad_camp.write_text(TOML.replace("[bench]\n", "[bench]\nworkers = 0\n"))
    rc = main(["bench", "run", str(bad_camp), "--store", str(store)])
    assert rc == 2 and "bench.workers" in capsys.readouterr().err
