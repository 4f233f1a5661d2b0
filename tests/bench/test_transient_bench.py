"""The transient bench: a manoeuvre per point on a served plant, its trace into the store."""

from __future__ import annotations

import dataclasses

import numpy as np
import pandas as pd
import pytest

from bench.session import BenchSession
from bench.settings import CampaignRecord, FactorRange, LimitSpec, PlantSpec
from bench.store import Store
from bench.transient import TransientExecutor, TransientSettings, TransientSpec, run_transient
from plant.errors import ConfigError
from plant.family import get_plant
from plant.scenario import find_scenario, load_file, run_scenario

SC = load_file(find_scenario("idle-load-step", "aero-diesel"))
GAINS = [(0.3, 0.5), (0.8, 1.2), (0.5, 0.2)]


def _responses(trace: pd.DataFrame) -> dict[str, float]:
    t, n = trace["time_s"].to_numpy(), trace["speed_rpm"].to_numpy()
    on = (t >= 1.0) & (t < 4.0)
    off = t >= 4.0
    return {"dip_rpm": 800.0 - n[on].min(), "peak_rpm": n[off].max() - 800.0}


def _spec(limits: list[LimitSpec] | None = None, **plant: object) -> TransientSpec:
    settings = TransientSettings(
        factors=["idle_kp", "idle_ki"],
        bounds={"idle_kp": (0.1, 1.0), "idle_ki": (0.1, 1.5)},
        scenario=SC,
        limits=limits or [],
    )
    record = CampaignRecord(
        "t", "0" * 64, (FactorRange("idle_kp", 0.1, 1.0), FactorRange("idle_ki", 0.1, 1.5))
    )
    ps = PlantSpec(
        model="aero-diesel",
        address="inproc",
        clock="lockstep",
        watchdog_ms=2000.0,
        serve_args=("--param", "engine_running=1"),
        **plant,  # type: ignore[arg-type]
    )
    return TransientSpec(record, settings, ps)


def _plan(gains=GAINS) -> pd.DataFrame:
    return pd.DataFrame(
        {
            "point_id": range(len(gains)),
            "op_id": 0,
            "speed_rpm": 0.0,
            "torque_nm": 0.0,
            "idle_kp": [g[0] for g in gains],
            "idle_ki": [g[1] for g in gains],
        }
    )


def test_the_bench_trace_is_the_manoeuvre_and_the_store_keeps_it(tmp_path):
    store = tmp_path / "s.db"
    summary = run_transient(_spec(), _plan(), store, _responses)
    assert summary["complete"] and summary["counts"]["done"] == 3 and summary["ran"] == 3
    plant = get_plant("aero-diesel")
    with Store.open(store, readonly=True) as st:
        meas = st.measurements().set_index("point_id")
        for pid, (kp, ki) in enumerate(GAINS):
            tr = st.trace(pid)
            assert len(tr) == 700 and tr["time_s"].iloc[0] == pytest.approx(0.01)
            assert tr["idle_kp"].iloc[0] == pytest.approx(kp)  # the set inputs are traced
            ref = run_scenario(
                dataclasses.replace(SC, initial={**SC.initial, "idle_kp": kp, "idle_ki": ki}),
                plant,
            ).trace
            ref = ref.set_index(ref["time_s"].round(6))
            mine = tr.set_index(tr["time_s"].round(6))
            common = ref.index.intersection(mine.index)
            assert len(common) >= 690
            # the same manoeuvre as in process (float32 in the store)
            np.testing.assert_allclose(
                mine.loc[common, "speed_rpm"], ref.loc[common, "speed_rpm"], rtol=1e-5
            )
            # the set-points at the same samples as the scenario runner's
            np.testing.assert_array_equal(
                mine.loc[common, "load_torque_nm"], ref.loc[common, "load_torque_nm"]
            )
            assert meas.at[pid, "dip_rpm"] == pytest.approx(_responses(tr)["dip_rpm"])
            assert st.evidence(pid)["samples"] == 700
    # the responses are a property of the gains: a stiffer controller dips less
    assert meas.at[1, "dip_rpm"] < meas.at[0, "dip_rpm"]


def test_resume_runs_only_what_is_left(tmp_path):
    store = tmp_path / "s.db"
    first = run_transient(_spec(), _plan(), store, _responses, limit_points=1)
    assert not first["complete"] and first["counts"]["done"] == 1
    with Store.open(store) as st:  # a run killed inside point 1: marked running, no record
        st.mark_running(1)
    again = run_transient(_spec(), _plan(), store, _responses)
    assert again["resumed"] and again["ran"] == 2 and again["complete"]
    with Store.open(store, readonly=True) as st:
        pts = st.points().set_index("point_id")
        assert list(pts["status"]) == ["done"] * 3
        assert pts.at[1, "attempts"] == 2 and pts.at[0, "attempts"] == 1
    done = run_transient(_spec(), _plan(), store, _responses)
    assert done["ran"] == 0 and done["plant"] is None  # nothing to run: no plant started
    with pytest.raises(Exception, match="another plan"):
        run_transient(_spec(), _plan(GAINS[:2]), store, _responses)


def test_a_hard_limit_ends_the_manoeuvre_and_the_next_point_still_runs(tmp_path):
    store = tmp_path / "s.db"
    lim = [LimitSpec("speed_rpm", "hard", "low", 780.0, persistence_s=0.05)]
    summary = run_transient(_spec(lim), _plan(), store, _responses)
    with Store.open(store, readonly=True) as st:
        pts = st.points().set_index("point_id")
        # the soft baseline gains dip below 780 rpm, the stiff ones do not
        assert pts.at[0, "status"] == "infeasible" and "hard limit" in pts.at[0, "reason"]
        assert pts.at[1, "status"] == "done"
        assert len(st.trace(0)) < 400 and len(st.trace(1)) == 700
        ev = st.limit_events(0)
        assert list(ev["signal"]) == ["speed_rpm"] and ev["level"].iloc[0] == "hard"
    assert summary["counts"]["infeasible"] >= 1


def test_the_executor_needs_a_lockstep_plant():
    session = BenchSession(lambda: None, lockstep=False)
    with pytest.raises(ConfigError, match="lockstep"):
        TransientExecutor(session, _spec().settings, _responses)
    odd = dataclasses.replace(_spec().settings, scenario=dataclasses.replace(SC, record_hz=300.0))
    with pytest.raises(ConfigError, match="record_hz 300"):
        _ = odd.steps_per_sample
