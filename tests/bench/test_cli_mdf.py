"""``calibrate bench status | export-mdf | run`` (bad input) and the MDF4 export."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest
from bench_fixtures import SMALL_TOML, SyntheticPlant

from bench.runner import CampaignRunner
from bench.session import BenchSession
from bench.store import Store, StoreBusy
from calibrate.benchspec import bench_settings, bench_spec, campaign_record
from calibrate.campaign import loads
from calibrate.cli import main

FAST = """
[bench]
settle_s = 0.3
window_s = 0.5
measure_s = 0.3
timeout_s = 5.0
dwell_s = 0.2
steady.torque_nm = { range = 5.0, slope_per_s = 4.0 }
steady.t_exh_c = { range = 4.0, slope_per_s = 3.0 }

[[limits]]
signal = "t_exh_c"
soft_high = 560.0
persistence_s = 0.1
"""


@pytest.fixture(scope="module")
def store_path(tmp_path_factory):
    text = SMALL_TOML.split("[bench]")[0] + FAST
    camp = loads(text)
    plan = pd.DataFrame(
        [
            {
                "point_id": 0,
                "op_id": 0,
                "speed_rpm": 1500.0,
                "torque_nm": 80.0,
                "soi_deg": 2.0,
                "egr_pct": 10.0,
                "stage": 0,
                "order": 0,
            },
            {
                "point_id": 1,
                "op_id": 1,
                "speed_rpm": 2000.0,
                "torque_nm": 120.0,
                "soi_deg": 0.0,
                "egr_pct": 40.0,
                "stage": 0,
                "order": 1,
            },
        ]
    )
    path = tmp_path_factory.mktemp("cli") / "c.db"
    with (
        Store.create(path, campaign_record(camp, text), plan) as st,
        BenchSession(SyntheticPlant(seed=9).connect, lockstep=True) as session,
    ):
        CampaignRunner(bench_settings(camp), st, session, progress=False).run()
    return path


def test_status_json_and_text(store_path, capsys):
    assert main(["bench", "status", "--store", str(store_path), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["counts"]["done"] == 1 and out["counts"]["infeasible"] == 1
    assert out["campaign"] == "bench-small"
    assert any(e["signal"] == "t_exh_c" and e["level"] == "soft" for e in out["last_events"])
    assert main(["bench", "status", "--store", str(store_path)]) == 0
    text = capsys.readouterr().out
    assert "infeasible" in text and "t_exh_c" in text


def test_export_mdf_channels_units_and_values(store_path, tmp_path, capsys):
    from asammdf import MDF

    out = tmp_path / "traces.mf4"
    assert main(["bench", "export-mdf", "--store", str(store_path), "-o", str(out), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["points"] == 2 and out.is_file()
    with Store.open(store_path, readonly=True) as st:
        tr = st.trace(0)
    with MDF(out) as mdf:
        assert len(mdf.groups) == 2
        sig = mdf.get("t_exh_c", group=0)
        assert sig.unit == "degC"
        np.testing.assert_allclose(sig.samples, tr["t_exh_c"], rtol=1e-6)
        np.testing.assert_allclose(sig.timestamps, tr["time_s"])
        assert mdf.get("torque_nm", group=1).unit == "Nm"
        assert "point 0" in mdf.groups[0].channel_group.comment


def test_status_of_missing_store_exits_2(tmp_path, capsys):
    assert main(["bench", "status", "--store", str(tmp_path / "none.db")]) == 2
    assert "does not exist" in capsys.readouterr().err


def test_run_refuses_a_plan_not_matching_the_campaign(tmp_path, capsys):
    camp = tmp_path / "c.toml"
    camp.write_text(SMALL_TOML.replace('address = "inproc"', 'address = "udp://127.0.0.1:9"'))
    from calibrate.campaign import load_file
    from calibrate.planning import plan_from_campaign
    from plans.io import write_plan

    plan = plan_from_campaign(load_file(camp))
    plan.points.loc[plan.points.index[1], "soi_deg"] = 25.0  # outside -2..10
    plan_path = tmp_path / "plan.csv"
    write_plan(plan, plan_path)
    plan = plan_path
    rc = main(["bench", "run", str(camp), "--plan", str(plan), "--store", str(tmp_path / "s.db")])
    err = capsys.readouterr().err
    assert rc == 2, err
    assert "soi_deg" in err and "25" in err
    assert not (tmp_path / "s.db").exists()  # refused before anything was created


def test_run_refuses_another_campaign_against_existing_store(store_path, tmp_path, capsys):
    camp = tmp_path / "other.toml"
    camp.write_text(SMALL_TOML.replace("seed = 3", "seed = 11"))
    before = store_path.read_bytes()
    rc = main(["bench", "run", str(camp), "--store", str(store_path)])
    assert rc == 2  # bad input: another campaign's store (issue 18)
    assert "another campaign" in capsys.readouterr().err
    assert store_path.read_bytes() == before


def test_second_run_on_a_store_in_use_is_refused(tmp_path):
    import fcntl

    from bench.runner import run_campaign

    camp = loads(SMALL_TOML)
    store = tmp_path / "busy.db"
    lock = tmp_path / "busy.db.lock"
    with open(lock, "a+") as fh:
        fcntl.flock(fh.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        with pytest.raises(StoreBusy, match="in use by another bench run"):
            run_campaign(bench_spec(camp), pd.DataFrame(), store)
        assert lock.exists()  # the holder's lock is not touched
    assert not store.exists()


def test_the_run_lock_is_removed_when_the_run_ends_and_retaken_after(tmp_path):
    from bench.runner import _exclusive

    store = tmp_path / "s.db"
    lock = tmp_path / "s.db.lock"
    with _exclusive(store):
        assert lock.exists()
        with pytest.raises(StoreBusy), _exclusive(store):
            pass
    assert not lock.exists()
    with _exclusive(store):  # free again
        assert lock.exists()
    assert not lock.exists()


def test_export_mdf_groups_named_after_points_start_time_and_lookup(store_path, tmp_path):
    import datetime as dt

    from asammdf import MDF

    from bench.mdf import export_mdf, group_of

    out = tmp_path / "per_point.mf4"
    with Store.open(store_path, readonly=True) as st:
        info = export_mdf(st, out)
        times = st.point_times()
        tr1 = st.trace(1)
    first = min(dt.datetime.fromisoformat(s) for s in times["started"].dropna())
    with MDF(out) as mdf:
        names = [g.channel_group.acq_name for g in mdf.groups]
        assert names[0].startswith("point 0 op 0 (1500 rpm, 80 Nm) ")
        assert names[1].startswith("point 1 op 1 (2000 rpm, 120 Nm) ")
        assert mdf.header.start_time == first  # the measurement's start, not the export's
        g = group_of(mdf, 1)
        np.testing.assert_allclose(mdf.get("torque_nm", group=g).samples, tr1["torque_nm"], 1e-6)
        assert "torque_nm" in mdf.search("torque")
        for grp in mdf.groups:  # unit and comment on every channel
            for ch in grp.channels[1:]:
                assert ch.comment, ch.name
    assert info["start_time"] == first.isoformat() and info["groups"] == 2


def test_export_mdf_single_group_is_one_tidy_frame(store_path, tmp_path, capsys):
    from asammdf import MDF

    out = tmp_path / "one.mf4"
    argv = ["bench", "export-mdf", "--store", str(store_path), "-o", str(out)]
    assert main([*argv, "--single-group", "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["groups"] == 1 and info["points"] == 2
    with Store.open(store_path, readonly=True) as st:
        tr0, tr1 = st.trace(0), st.trace(1)
    with MDF(out) as mdf:
        assert len(mdf.groups) == 1
        df = mdf.to_dataframe(time_from_zero=False)
        assert len(df) == len(tr0) + len(tr1)
        assert set(df["point_id"].unique()) == {0, 1}
        assert df.groupby("point_id")["op_id"].first().to_dict() == {0: 0, 1: 1}
        np.testing.assert_allclose(df[df.point_id == 1]["t_exh_c"], tr1["t_exh_c"], rtol=1e-6)
        assert np.all(np.diff(df.index.to_numpy()) > 0)  # one increasing time base
        assert mdf.get("point_id").unit == "-" and mdf.get("speed_rpm").unit == "rpm"


def test_export_mdf_points_filter(store_path, tmp_path, capsys):
    from asammdf import MDF

    out = tmp_path / "p1.mf4"
    argv = ["bench", "export-mdf", "--store", str(store_path), "-o", str(out)]
    assert main([*argv, "--points", "1", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["points"] == 1
    with MDF(out) as mdf:
        assert len(mdf.groups) == 1 and mdf.groups[0].channel_group.acq_name.startswith("point 1 ")
    assert main([*argv, "--points", "1,7-8"]) == 2
    assert "no point 7 in the store (nor 8)" in capsys.readouterr().err
    assert main([*argv, "--points", "1-x"]) == 2
    assert "bad item '1-x'" in capsys.readouterr().err


def test_export_mdf_never_replaces_a_users_file(store_path, tmp_path, capsys):
    out = tmp_path / "theirs.mf4"
    out.write_bytes(b"MDF     4.10    somebody else's measurement")
    before = out.read_bytes()
    argv = ["bench", "export-mdf", "--store", str(store_path), "-o", str(out)]
    assert main(argv) == 2
    assert "not written by hil-calibrate" in capsys.readouterr().err
    assert out.read_bytes() == before
    assert main([*argv, "--force"]) == 0  # moved aside, visible
    aside = [p for p in tmp_path.iterdir() if p.name.startswith("theirs.mf4.old-")]
    assert len(aside) == 1 and aside[0].read_bytes() == before
    assert main(argv) == 0  # our own export is replaced
    capsys.readouterr()
