"""Fit and dense search on a two-process Dask LocalCluster give exactly the serial results;
``calibrate run`` opens one cluster for its stages; without workers Dask is never imported."""

from __future__ import annotations

import subprocess
import sys
import textwrap

import numpy as np
import pandas as pd
import pytest
from distributed import get_task_stream

from calibrate import parallel, pipeline
from calibrate.campaign import loads
from calibrate.fitting import fit_responses
from calibrate.optimise.dense import SteadyStateTruth, dense_cycle_search
from calibrate.rundir import RunDir

pytestmark = [pytest.mark.slow, pytest.mark.network, pytest.mark.timeout(300)]

TOML = """
[campaign]
name = "stages"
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
weight = 0.5

[[operating_points]]
speed_rpm = 2000.0
torque_nm = 100.0
weight = 0.3

[[operating_points]]
speed_rpm = 1800.0
torque_nm = 80.0
weight = 0.2
"""

RESPONSES = ["fuel_kg_h", "nox_g_h"]


@pytest.fixture(scope="module")
def campaign():
    return loads(TOML, source="stages.toml")


@pytest.fixture(scope="module")
def cluster():
    """Two worker processes (``processes=True``), made as ``calibrate run --workers 2`` makes
    them (:func:`bench.distributed.connect_cluster`)."""
    from bench.distributed import connect_cluster

    with connect_cluster(2) as client:
        yield client.scheduler.address, client


def _blas_threads() -> int:
    from threadpoolctl import threadpool_info

    return max(p["num_threads"] for p in threadpool_info() if p["user_api"] == "blas")


def _ran(stream, prefix: str) -> int:
    """How many tasks of ``prefix`` a task stream (``distributed.get_task_stream``) saw."""
    return sum(1 for t in stream.data if str(t["key"]).startswith(prefix + "-"))


def _measured(campaign, per_op: int = 8) -> pd.DataFrame:
    """Noise-free measurements at random settings of every operating point."""
    truth = SteadyStateTruth(campaign, RESPONSES)
    lo = [campaign.factors[f].low for f in truth.factors]
    hi = [campaign.factors[f].high for f in truth.factors]
    rng = np.random.default_rng(7)
    rows = [
        {"op_id": int(o.op_id), "speed_rpm": o.speed_rpm, "torque_nm": o.torque_nm}
        | dict(zip(truth.factors, x, strict=True))
        for o in truth.ops.itertuples()
        for x in rng.uniform(lo, hi, size=(per_op, len(lo)))
    ]
    m = truth.measure(pd.DataFrame(rows))
    m["point_id"] = np.arange(len(m))
    assert (m["status"] == "done").all()
    return m


def test_fit_on_two_workers_equals_serial(campaign, cluster):
    _, client = cluster
    data = _measured(campaign)
    factors = list(campaign.factors)
    kw = dict(transforms={"nox_g_h": "log"}, seed=3, kfold=True)
    settings = {"type": "auto", "scope": "local"}
    serial = fit_responses(data, factors, RESPONSES, settings, **kw)
    with parallel.using(client), get_task_stream(client=client) as stream:
        dist = fit_responses(data, factors, RESPONSES, settings, **kw)
    # one task per (response x operating point), on the cluster
    assert _ran(stream, "_candidates_task") == _ran(stream, "_finish_task") == len(RESPONSES) * 3
    assert dist.quality_table() == serial.quality_table()
    # the workers' BLAS has this process's thread count: the same sums in the same order
    assert set(client.run(_blas_threads).values()) == {_blas_threads()}
    q = data[["op_id", "speed_rpm", "torque_nm", *factors]]
    np.testing.assert_array_equal(dist.predict(q).to_numpy(), serial.predict(q).to_numpy())
    for name in RESPONSES:
        assert list(dist.responses[name].models) == [0, 1, 2]
        assert dist.responses[name].kind == serial.responses[name].kind


def test_dense_search_on_two_workers_equals_serial(campaign, cluster):
    _, client = cluster
    truth = SteadyStateTruth(campaign, RESPONSES)
    lo = [campaign.factors[f].low for f in truth.factors]
    hi = [campaign.factors[f].high for f in truth.factors]
    w = truth.ops["weight"].to_numpy()
    common = dict(objective="fuel_kg_h", levels=4, report=["nox_g_h"])
    fuel_only = dense_cycle_search(truth, w, lo, hi, refine=0, **common)
    nox = sum(wi * r["nox_g_h"] for wi, r in zip(w, fuel_only.responses, strict=True))
    budget = ("nox_g_h", 0.8 * nox)  # binds: the fuel-only optimum's NOx is over it
    serial = dense_cycle_search(truth, w, lo, hi, refine=1, budget=budget, **common)
    fresh = SteadyStateTruth(campaign, RESPONSES)  # nothing memoised: the workers evaluate
    with get_task_stream(client=client) as stream:
        dist = dense_cycle_search(
            fresh, w, lo, hi, refine=1, budget=budget, client=client, **common
        )
    assert _ran(stream, "_evaluate_task") >= 6  # grid and refinement, split over the workers
    assert len({t["worker"] for t in stream.data}) == 2
    assert serial.multiplier > 0 and serial.budget_used <= budget[1]
    np.testing.assert_array_equal(dist.settings, serial.settings)
    assert dist.responses == serial.responses
    assert (dist.objective, dist.multiplier, dist.evaluations) == (
        serial.objective,
        serial.multiplier,
        serial.evaluations,
    )


def test_run_shares_one_cluster_with_its_stages(campaign, cluster, tmp_path, monkeypatch):
    address, _ = cluster
    seen = {}

    def stages(campaign, rundir, out, timed, say, bench_opts):
        seen["bench"] = dict(bench_opts)
        seen["client"] = parallel.active_client()
        seen["workers"] = parallel.worker_count(seen["client"])
        return out

    monkeypatch.setattr(pipeline, "_run_stages", stages)
    rundir = RunDir.at(tmp_path / "run")
    pipeline.run(campaign, rundir, scheduler=address, workers=None)
    # the bench stage joins the run's cluster; fit and dense search see it as the run's
    assert seen["bench"]["scheduler"] == address and seen["bench"]["workers"] is None
    assert seen["client"] is not None and seen["workers"] == 2
    assert parallel.active_client() is None  # closed and unset after the run
    assert seen["client"].status == "closed"


def test_no_workers_no_dask():
    code = textwrap.dedent(
        """
        import sys
        import numpy as np, pandas as pd
        from calibrate import cli, parallel, pipeline
        from calibrate.campaign import loads
        from calibrate.fitting import fit_responses
        from calibrate.optimise.dense import dense_cycle_search

        camp = loads(sys.stdin.read(), source="stages.toml")
        with pipeline.run_cluster(camp, None, None) as client:
            assert client is None and parallel.active_client() is None
            rng = np.random.default_rng(0)
            X = rng.uniform(size=(12, 2))
            f = pd.DataFrame({"op_id": 0, "speed_rpm": 1500.0, "torque_nm": 60.0,
                              "a": X[:, 0], "b": X[:, 1], "y": X[:, 0] ** 2 + X[:, 1]})
            fit_responses(f, ["a", "b"], ["y"], {"type": "poly", "scope": "local"})
            def truth(i, X):
                return {"y": X[:, 0] ** 2 + X[:, 1]}
            r = dense_cycle_search(truth, [1.0], [0, 0], [1, 1], objective="y", levels=3)
            assert r.objective == 0.0
        bad = sorted(m for m in sys.modules if m.split(".")[0] in ("dask", "distributed"))
        assert not bad, bad
        print("ok")
        """
    )
    res = subprocess.run(
        [sys.executable, "-c", code], input=TOML, capture_output=True, text=True, timeout=120
    )
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == "ok"
