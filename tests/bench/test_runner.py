"""Runner logic on a synthetic lockstep plant: measuring, soft-limit step-back with boundary,
hard limits, unstable points, link loss and retry."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
from bench_fixtures import SMALL_TOML, SyntheticPlant

from bench.runner import CampaignRunner
from bench.session import BenchSession
from bench.store import Store
from calibrate.benchspec import bench_settings, campaign_record
from calibrate.campaign import loads

BENCH = """
[bench]
settle_s = 0.5
window_s = 0.6
measure_s = 0.4
timeout_s = 6.0
dwell_s = 0.3
recover_s = 5.0
torque_tol_nm = 1.5
max_attempts = 3
steady.torque_nm = { range = 5.0, slope_per_s = 4.0 }
steady.t_exh_c = { range = 4.0, slope_per_s = 3.0 }
steady.speed_rpm = { range = 20.0, slope_per_s = 20.0 }
"""


def _campaign(extra: str = ""):
    text = SMALL_TOML.split("[bench]")[0] + BENCH + extra
    return loads(text), text


def _plan(rows):
    recs = []
    for i, (op, n, tq, soi, egr) in enumerate(rows):
        recs.append(
            {
                "point_id": i,
                "op_id": op,
                "speed_rpm": n,
                "torque_nm": tq,
                "soi_deg": soi,
                "egr_pct": egr,
                "stage": 0,
                "order": i,
            }
        )
    return pd.DataFrame(recs)


def _run(tmp_path, campaign, text, plan, plant, **kw):
    store = Store.create(tmp_path / "run.db", campaign_record(campaign, text), plan)
    settings = bench_settings(campaign)
    with BenchSession(plant.connect, lockstep=True, heartbeat_s=0.5) as session:
        summary = CampaignRunner(settings, store, session, progress=False, **kw).run()
    return store, summary


def test_feasible_points_are_measured_with_torque_held(tmp_path, no_thread_leak):
    camp, text = _campaign()
    plan = _plan([(0, 1500, 80, 0.0, 10.0), (0, 1500, 80, 8.0, 30.0), (1, 2000, 120, 4.0, 20.0)])
    plant = SyntheticPlant(seed=1)
    store, summary = _run(tmp_path, camp, text, plan, plant)
    with store:
        m = store.measurements().set_index("point_id")
        assert list(m["status"]) == ["done"] * 3 and summary["complete"]
        assert (m["attempts"] == 1).all()
        # torque held in closed loop although soi changes the efficiency
        assert np.allclose(m["torque_nm_meas"], m["torque_nm"], atol=1.5)
        # applied settings are the targets; the plant saw exactly these overrides
        assert m.loc[1, "soi_deg"] == 8.0 and m.loc[1, "soi_deg_meas"] == pytest.approx(8.0)
        # steady responses of the synthetic plant
        exp_texh = 250 + 1.5 * 80 + 4 * 30 - 6 * 8
        assert m.loc[1, "t_exh_c"] == pytest.approx(exp_texh, abs=3.0)
        assert m.loc[1, "t_exh_c_sd"] < 2.0
        ev = store.evidence(1)
        assert ev["window"]["t_exh_c"]["range"] <= 4.0 and ev["samples"] >= 30
        tr = store.trace(1)
        assert {"time_s", "t_exh_c", "soi_deg"} <= set(tr.columns) and len(tr) > 10
        assert np.all(np.diff(tr["time_s"]) > 0)
    assert plant.calls[-2:] == ["disarm", "close"]
    assert summary["ran"] == 3 and summary["points_per_min"] > 0


def test_soft_limit_steps_back_and_records_boundary(tmp_path):
    # t_exh soft limit 560: steady t_exh = 250 + 1.5*120 + 4*egr - 6*soi -> egr = 40, soi = 0
    # gives 590 (infeasible), the ECU's own setting (soi 4, egr 10) gives 446.
    camp, text = _campaign("""
[[limits]]
signal = "t_exh_c"
warn_high = 540.0
soft_high = 560.0
hard_high = 640.0
persistence_s = 0.1
hysteresis = 5.0
""")
    plan = _plan([(1, 2000, 120, 0.0, 40.0), (1, 2000, 120, 6.0, 10.0)])
    plant = SyntheticPlant(seed=2)
    store, _ = _run(tmp_path, camp, text, plan, plant)
    with store:
        m = store.measurements().set_index("point_id")
        assert m.loc[0, "status"] == "infeasible"
        assert m.loc[1, "status"] == "done"
        b_soi, b_egr = m.loc[0, "boundary_soi_deg"], m.loc[0, "boundary_egr_pct"]
        # the boundary lies on the line from the ECU's own setting at this operating point
        # (soi 4, egr 10 in the synthetic plant) to the target, inside the soft limit
        lam = (b_egr - 10.0) / (40.0 - 10.0)
        assert 0.0 < lam < 1.0
        assert b_soi == pytest.approx(4.0 + lam * (0.0 - 4.0), abs=1e-6)
        ss_texh = 250 + 1.5 * 120 + 4 * b_egr - 6 * b_soi
        assert ss_texh < 560.0 + 5.0
        # and not far below it: the re-approach with smaller steps got close
        assert ss_texh > 500.0
        ev = store.limit_events(0)
        soft = ev[(ev["level"] == "soft") & (ev["kind"] == "trip")]
        assert len(soft) == 3  # max_attempts violations, each logged with value and sim time
        assert (soft["value"] > 560.0).all() and soft["time_s"].is_monotonic_increasing
        assert "soft limit" in m.loc[0, "reason"]
        assert len(store.evidence(0)["violations"]) == 3
        # nothing measured for the infeasible point
        assert np.isnan(m.loc[0, "t_exh_c"])
        # the feasible point afterwards is measured normally (below the warn level)
        assert m.loc[1, "t_exh_c"] < 540.0


def test_hard_limit_aborts_point_and_is_not_exceeded_beyond_persistence(tmp_path):
    # pcp = 60 + 0.4*torque + 6*soi: soi 10 at 120 Nm -> 168 bar > hard 150
    camp, text = _campaign(
        """
[[limits]]
signal = "pcp_bar"
soft_high = 165.0
hard_high = 150.0
persistence_s = 0.05
""".replace("soft_high = 165.0\n", "")
    )
    plan = _plan([(1, 2000, 120, 10.0, 10.0), (1, 2000, 120, 2.0, 10.0)])
    plant = SyntheticPlant(seed=3, noise=0.05)
    store, _ = _run(tmp_path, camp, text, plan, plant)
    with store:
        m = store.measurements().set_index("point_id")
        assert m.loc[0, "status"] == "infeasible" and "hard limit" in m.loc[0, "reason"]
        assert m.loc[1, "status"] == "done"
        ev = store.limit_events(0)
        assert ((ev["level"] == "hard") & (ev["kind"] == "trip")).sum() == 1
        # boundary of a hard abort: the last safe setting (nominal here, pcp 132 bar)
        assert 60 + 0.4 * 120 + 6 * m.loc[0, "boundary_soi_deg"] <= 150.5
    # true peak pressure stayed beyond the hard level no longer than persistence + reaction
    hist = np.array(plant.history)
    beyond = hist[:, 1] > 150.0
    runs, cur = [], 0
    for b in beyond:
        cur = cur + 1 if b else 0
        runs.append(cur)
    assert max(runs) * SyntheticPlant.dt <= 0.05 + 0.1


def test_unstable_point_is_not_measured(tmp_path):
    camp, text = _campaign()
    plan = _plan([(0, 1500, 80, 4.0, 20.0)])
    plant = SyntheticPlant(seed=4, oscillate=True)
    store, summary = _run(tmp_path, camp, text, plan, plant)
    with store:
        m = store.measurements()
        assert list(m["status"]) == ["unstable"]
        assert np.isnan(m.loc[0, "t_exh_c"])
        assert "t_exh_c" in m.loc[0, "reason"]
    assert summary["ran_by_status"] == {"unstable": 1}


def test_link_loss_mid_point_is_retried_after_reconnect(tmp_path, no_thread_leak):
    camp, text = _campaign()
    plan = _plan([(0, 1500, 80, 0.0, 10.0), (0, 1500, 80, 8.0, 30.0)])
    plant = SyntheticPlant(seed=5, fail_at=[3.0])
    store, summary = _run(tmp_path, camp, text, plan, plant)
    with store:
        m = store.measurements().set_index("point_id")
        assert list(m["status"]) == ["done", "done"]
        assert sorted(m["attempts"]) == [1, 2]
        assert store.integrity_check() == "ok"
        # the retried point's trace is from the successful attempt only (one time base)
        retried = int(m.index[m["attempts"] == 2][0])
        tr = store.trace(retried)
        assert np.all(np.diff(tr["time_s"]) > 0)
    assert plant.connects == 2 and summary["reconnects"] == 1


def test_resume_runs_only_what_is_left(tmp_path):
    camp, text = _campaign()
    plan = _plan([(0, 1500, 80, 0.0, 10.0), (0, 1500, 80, 8.0, 30.0), (1, 2000, 120, 4.0, 20.0)])
    plant = SyntheticPlant(seed=6)
    store, s1 = _run(tmp_path, camp, text, plan, plant, limit_points=2)
    store.close()
    assert s1["ran"] == 2 and not s1["complete"]
    with Store.open(tmp_path / "run.db") as st:
        st.check_campaign(campaign_record(camp), plan)
        settings = bench_settings(camp)
        with BenchSession(plant.connect, lockstep=True) as session:
            s2 = CampaignRunner(settings, st, session, progress=False).run()
        assert s2["ran"] == 1 and s2["complete"]
        assert st.counts()["done"] == 3


def test_fuel_hold_keeps_fuel_fixed_and_torque_becomes_a_response(tmp_path):
    camp, text = _campaign()
    camp = loads(text.replace("[bench]\n", '[bench]\nhold = "fuel"\n'))
    text = text.replace("[bench]\n", '[bench]\nhold = "fuel"\n')
    # efficiency 1 - 0.004 (soi - 4)^2: soi 4 -> 1.0, soi 10 -> 0.856
    plan = _plan([(0, 1500, 80, 4.0, 10.0), (0, 1500, 80, 10.0, 10.0)])
    plant = SyntheticPlant(seed=7, noise=0.1)
    store, _ = _run(tmp_path, camp, text, plan, plant)
    with store:
        m = store.measurements().set_index("point_id")
        assert list(m["status"]) == ["done", "done"]
        # the fuel found for 80 Nm at the ECU's own setting is held for both points
        assert m.loc[0, "fuel_mg"] == pytest.approx(m.loc[1, "fuel_mg"], abs=1e-6)
        assert m.loc[0, "fuel_mg"] == pytest.approx(0.25 * 80.0, rel=0.03)
        # ... so torque follows the efficiency of the setting
        assert m.loc[0, "torque_nm_meas"] == pytest.approx(80.0, abs=2.0)
        assert m.loc[1, "torque_nm_meas"] == pytest.approx(
            0.856 * m.loc[0, "torque_nm_meas"], rel=0.03
        )


_SOFT_TEXH = """
[[limits]]
signal = "t_exh_c"
soft_high = 560.0
hard_high = 640.0
persistence_s = 0.1
hysteresis = 5.0
"""


class _Recording:
    """Wraps the default limit reaction, records what it was asked, and can give up at the
    first soft trip (a stricter lab rule injected into the executor)."""

    def __init__(self, give_up: bool = False) -> None:
        from bench.executor import StepBackReaction

        self.inner = StepBackReaction()
        self.give_up = give_up
        self.calls: list[str] = []

    def on_soft(self, ex, run, trip):
        self.calls.append(f"soft {trip}")
        if self.give_up:
            return run.abort(f"first soft limit {trip}")
        return self.inner.on_soft(ex, run, trip)

    def after_recover(self, ex, run, recovered):
        self.calls.append(f"recovered {recovered}")
        return self.inner.after_recover(ex, run, recovered)

    def on_hard(self, ex, run, trip):
        self.calls.append(f"hard {trip}")
        return self.inner.on_hard(ex, run, trip)


def test_executor_states_and_injected_limit_reaction(tmp_path):
    from bench.executor import PointExecutor

    camp, _ = _campaign(_SOFT_TEXH)
    settings = bench_settings(camp)
    feasible = {"point_id": 0, "speed_rpm": 2000, "torque_nm": 120}
    feasible["target"] = {"soi_deg": 6.0, "egr_pct": 10.0}
    too_hot = dict(feasible, point_id=1, target={"soi_deg": 0.0, "egr_pct": 40.0})
    with BenchSession(SyntheticPlant(seed=2).connect, lockstep=True) as session:
        default = _Recording()
        ex = PointExecutor(session, settings, reaction=default)
        ex.run(feasible)
        rec = ex.run(too_hot)
        assert rec.status == "infeasible" and "approach attempt" in rec.reason
        assert default.calls[0] == "soft t_exh_c:soft_high"
        assert "recovered True" in default.calls
        strict = _Recording(give_up=True)
        ex.reaction = strict
        ex.run(feasible)
        rec = ex.run(too_hot)
    # the stricter reaction ends the point at the first trip, without stepping back
    assert rec.status == "infeasible" and rec.reason == "first soft limit t_exh_c:soft_high"
    assert strict.calls == ["soft t_exh_c:soft_high"]
    assert "violations" not in rec.evidence


def test_executor_walks_the_states_of_a_measured_point():
    from bench.executor import PointExecutor, PointRun, State

    camp, _ = _campaign()
    seen: list[list[State]] = []

    class _Spy(PointExecutor):
        def _measured(self, run: PointRun, result):
            seen.append(list(run.states))
            return super()._measured(run, result)

    point = {"point_id": 0, "speed_rpm": 1500, "torque_nm": 80}
    point["target"] = {"soi_deg": 8.0, "egr_pct": 30.0}
    with BenchSession(SyntheticPlant(seed=1).connect, lockstep=True) as session:
        rec = _Spy(session, bench_settings(camp)).run(point)
    assert rec.status == "done"
    states = seen[0]
    assert states[0] is State.ENTER and states[-1] is State.MEASURE
    # approach_steps = 2: one held intermediate step, then the target
    assert states[1:3] == [State.APPROACH, State.APPROACH]
    assert State.SETTLE in states and State.STEP_BACK not in states


def test_torque_that_cannot_be_held_is_a_soft_limit_of_the_approach(tmp_path):
    # soi 14: efficiency 1 - 0.004 * 10^2 = 0.6, so 80 Nm needs a demand of 133 Nm - beyond
    # the trim limit (80 + 10 + 0.35 * 80 = 118 Nm): the torque hold saturates
    camp, text = _campaign()
    plan = _plan([(0, 1500, 80, 14.0, 10.0), (0, 1500, 80, 4.0, 10.0)])
    store, _ = _run(tmp_path, camp, text, plan, SyntheticPlant(seed=4))
    with store:
        m = store.measurements().set_index("point_id")
        assert m.loc[0, "status"] == "infeasible" and "torque_nm:hold" in m.loc[0, "reason"]
        assert m.loc[1, "status"] == "done"
        ev = store.limit_events(0)
        hold = ev[(ev["signal"] == "torque_nm") & (ev["kind"] == "trip")]
        assert len(hold) >= 1 and set(hold["side"]) == {"low"}
        assert (hold["threshold"] == 80.0 - 1.5).all()
        # the boundary is on the way from the ECU's soi (4) towards 14, short of it
        assert 4.0 <= m.loc[0, "boundary_soi_deg"] < 14.0
        violations = store.evidence(0)["violations"]
        assert violations and all(v["limits"] == "torque_nm:hold" for v in violations)
