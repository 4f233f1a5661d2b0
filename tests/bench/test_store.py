"""The store: creation, one transaction per point, resume bookkeeping, refusal of others'
campaigns, readonly access, compact traces."""

from __future__ import annotations

import math
import os
import sqlite3

import numpy as np
import pytest
from bench_fixtures import SMALL_TOML, small_plan

from bench.store import PointRecord, Store, decode_channel, encode_channel
from calibrate.benchspec import campaign_record
from calibrate.campaign import loads
from plant.errors import StoreError


def _make(tmp_path, campaign):
    return Store.create(tmp_path / "s.db", campaign_record(campaign, SMALL_TOML), small_plan())


def _done(pid, soi=1.0):
    t = np.arange(0, 1, 0.1)
    return PointRecord(
        point_id=pid,
        status="done",
        applied={"soi_deg": soi, "egr_pct": 5.0},
        means={"nox_g_h": 10.0 + pid, "speed_rpm": 1500.5, "soi_deg": soi},
        spreads={"nox_g_h": 0.5, "speed_rpm": 2.0, "soi_deg": 0.0},
        evidence={"window": {"t_exh_c": {"range": 1.0}}},
        events=[
            {
                "time_s": 1.5,
                "signal": "t_exh_c",
                "level": "warn",
                "side": "high",
                "value": 655.0,
                "threshold": 650.0,
            }
        ],
        trace={"time_s": 100.0 + t, "nox_g_h": 10 + t},
        sim_start_s=100.0,
        sim_end_s=101.0,
    )


def test_create_wal_and_metadata(tmp_path, small_campaign):
    with _make(tmp_path, small_campaign) as st:
        assert st._conn.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
        assert st._conn.execute("PRAGMA synchronous").fetchone()[0] == 2  # FULL
        meta = st.meta()
        assert meta["name"] == "bench-small"
        assert meta["hash"] == small_campaign.source_hash and len(meta["hash"]) == 64
        assert meta["factors"] == ["soi_deg", "egr_pct"]
        assert st.campaign_text() == SMALL_TOML
        assert st.counts()["pending"] == 6 and st.counts()["total"] == 6
        ops = st.operating_points()
        assert list(ops["speed_rpm"]) == [1500.0, 2000.0]
        m = st.measurements()
        assert list(m.columns[:8]) == [
            "point_id",
            "op_id",
            "status",
            "attempts",
            "speed_rpm",
            "torque_nm",
            "soi_deg",
            "egr_pct",
        ]
        assert (m["status"] == "pending").all()


def test_commit_point_and_measurements_frame(tmp_path, small_campaign):
    with _make(tmp_path, small_campaign) as st:
        assert st.todo(3) == [0, 1, 2, 3, 4, 5]
        assert st.mark_running(1, 100.0) == 1
        st.commit_point(_done(1, soi=2.0), attempt=1)
        m = st.measurements().set_index("point_id")
        assert m.loc[1, "status"] == "done" and m.loc[1, "attempts"] == 1
        assert m.loc[1, "soi_deg"] == 2.0  # applied setting
        assert m.loc[0, "soi_deg"] == -2.0  # pending: the target
        assert m.loc[1, "nox_g_h"] == 11.0 and m.loc[1, "nox_g_h_sd"] == 0.5
        # colliding names: measured speed as speed_rpm_meas, planned speed kept
        assert m.loc[1, "speed_rpm"] == 1500.0 and m.loc[1, "speed_rpm_meas"] == 1500.5
        assert m.loc[1, "speed_rpm_sd"] == 2.0
        assert math.isnan(m.loc[0, "nox_g_h"])
        ev = st.limit_events()
        assert list(ev["signal"]) == ["t_exh_c"] and ev.loc[0, "point_id"] == 1
        tr = st.trace(1)
        assert list(tr.columns) == ["time_s", "nox_g_h"]
        assert tr["time_s"].iloc[-1] == pytest.approx(100.9)
        assert st.evidence(1)["window"]["t_exh_c"]["range"] == 1.0
        # not running any more: a second commit is refused
        with pytest.raises(StoreError, match="not running"):
            st.commit_point(_done(1))
        with pytest.raises(StoreError, match="status"):
            st.commit_point(PointRecord(point_id=2, status="running"))


def test_infeasible_boundary_columns(tmp_path, small_campaign):
    with _make(tmp_path, small_campaign) as st:
        st.mark_running(2)
        st.commit_point(
            PointRecord(
                point_id=2,
                status="infeasible",
                applied={"soi_deg": 3.0, "egr_pct": 12.0},
                boundary={"soi_deg": 3.0, "egr_pct": 12.0},
                reason="soft limit t_exh_c:soft_high",
            )
        )
        m = st.measurements().set_index("point_id")
        assert m.loc[2, "status"] == "infeasible"
        assert m.loc[2, "boundary_soi_deg"] == 3.0 and m.loc[2, "boundary_egr_pct"] == 12.0
        assert math.isnan(m.loc[1, "boundary_soi_deg"])
        assert "t_exh_c" in m.loc[2, "reason"]


def test_resume_bookkeeping(tmp_path, small_campaign):
    path = tmp_path / "s.db"
    with _make(tmp_path, small_campaign) as st:
        st.mark_running(0)
        st.commit_point(_done(0))
        st.mark_running(1)  # interrupted here
    with Store.open(path) as st:
        assert st.todo(max_attempts=2) == [1, 2, 3, 4, 5]
        st.mark_running(1)  # attempt 2, interrupted again
    with Store.open(path) as st:
        assert st.todo(max_attempts=2) == [2, 3, 4, 5]
        c = st.counts()
        assert c["done"] == 1 and c["failed"] == 1 and c["pending"] == 4
        assert "interrupted" in st.points().set_index("point_id").loc[1, "reason"]


def test_other_campaign_refused_and_force_new(tmp_path, small_campaign):
    path = tmp_path / "s.db"
    _make(tmp_path, small_campaign).close()
    other = loads(SMALL_TOML.replace("seed = 3", "seed = 4"))
    with Store.open(path) as st:
        st.check_campaign(campaign_record(small_campaign), small_plan())
        with pytest.raises(StoreError, match="another campaign"):
            st.check_campaign(campaign_record(other))
        plan = small_plan()
        plan.loc[0, "soi_deg"] = 0.5
        with pytest.raises(StoreError, match="another plan"):
            st.check_campaign(campaign_record(small_campaign), plan)
    with pytest.raises(StoreError, match="already exists"):
        Store.create(path, campaign_record(other), small_plan())
    with Store.create(path, campaign_record(other), small_plan(), force_new=True) as st:
        assert st.meta()["hash"] == other.source_hash
    assert (tmp_path / "s.db.bak").exists()


def test_readonly_and_bad_files(tmp_path, small_campaign):
    path = tmp_path / "s.db"
    _make(tmp_path, small_campaign).close()
    with Store.open(path, readonly=True) as st:
        assert st.counts()["total"] == 6
        with pytest.raises(StoreError, match="read-only"):
            st.mark_running(0)
    with pytest.raises(StoreError, match="does not exist"):
        Store.open(tmp_path / "nope.db")
    junk = tmp_path / "junk.db"
    junk.write_bytes(b"not a database at all" * 100)
    with pytest.raises(StoreError, match="not a bench store"):
        Store.open(junk)
    bad_plan = small_plan().drop(columns=["egr_pct"])
    with pytest.raises(StoreError, match="egr_pct"):
        Store.create(tmp_path / "x.db", campaign_record(small_campaign), bad_plan)
    assert not (tmp_path / "x.db").exists()


def test_channel_codec_is_compact_and_roundtrips():
    x = np.linspace(0, 1, 1000)
    dtype, n, blob = encode_channel(x)
    assert dtype == "<f4" and n == 1000 and len(blob) < 4000
    np.testing.assert_allclose(decode_channel(dtype, n, blob), x, rtol=1e-6)
    dt, n, blob = encode_channel(1e4 + x, channel="time_s")
    np.testing.assert_array_equal(decode_channel(dt, n, blob), 1e4 + x)


def test_rollback_leaves_no_half_written_point(tmp_path, small_campaign):
    with _make(tmp_path, small_campaign) as st:
        st.mark_running(3)
        rec = _done(3)
        rec.events = [{"time_s": 1.0, "signal": "t_exh_c"}]  # malformed: missing keys
        with pytest.raises(KeyError):
            st.commit_point(rec)
        assert st.point(3)["status"] == "running"
        assert st.trace(3).empty and st.limit_events(3).empty
        assert st._conn.execute("SELECT COUNT(*) FROM results").fetchone()[0] == 0
        assert st.integrity_check() == "ok"
    con = sqlite3.connect(tmp_path / "s.db")
    assert con.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
    con.close()


def test_schema_version_and_empty_export_refused(tmp_path, small_campaign):
    from bench.mdf import export_mdf

    path = tmp_path / "s.db"
    _make(tmp_path, small_campaign).close()
    with Store.open(path, readonly=True) as st, pytest.raises(StoreError, match="no traces"):
        export_mdf(st, tmp_path / "x.mf4")
    assert not (tmp_path / "x.mf4").exists()
    con = sqlite3.connect(path)
    con.execute("UPDATE meta SET value = '99' WHERE key = 'schema_version'")
    con.commit()
    con.close()
    with pytest.raises(StoreError, match="schema version 99"):
        Store.open(path)


# --- issue 18: read-only looks write nothing, a locked or damaged store is named ------------
def test_a_readonly_look_leaves_no_wal_or_shm_file(tmp_path, small_campaign):
    _make(tmp_path, small_campaign).close()
    look = tmp_path / "copy"
    look.mkdir()
    (look / "s.db").write_bytes((tmp_path / "s.db").read_bytes())
    before = (look / "s.db").read_bytes()
    with Store.open(look / "s.db", readonly=True) as st:
        assert st.counts()["total"] == 6 and len(st.measurements()) == 6
    assert sorted(p.name for p in look.iterdir()) == ["s.db"]
    assert (look / "s.db").read_bytes() == before


def test_a_readonly_look_follows_a_writer_that_starts_meanwhile(tmp_path, small_campaign):
    _make(tmp_path, small_campaign).close()
    path = tmp_path / "s.db"
    reader = Store.open(path, readonly=True)  # nobody writes: an immutable look
    assert reader.counts()["done"] == 0
    with Store.open(path) as writer:  # a bench run starts and commits a point
        writer.mark_running(1)
        writer.commit_point(_done(1), attempt=1)
        assert reader.counts()["done"] == 1  # seen through the WAL, not a stale snapshot
        assert reader.measurements().set_index("point_id").loc[1, "nox_g_h"] == 11.0
        late = Store.open(path, readonly=True)  # opened while the writer is at work
        assert late.counts()["done"] == 1
        late.close()
    reader.close()


def _hold(path, exclusive=False):
    con = sqlite3.connect(path, isolation_level=None)
    if exclusive:
        con.execute("PRAGMA locking_mode=EXCLUSIVE")
    con.execute("BEGIN EXCLUSIVE" if exclusive else "BEGIN IMMEDIATE")
    con.execute("UPDATE meta SET value = value WHERE key = 'name'")
    return con


def test_a_locked_store_is_named_within_the_busy_timeout(tmp_path, small_campaign, monkeypatch):
    import time

    from bench import store as store_mod

    monkeypatch.setattr(store_mod, "BUSY_TIMEOUT_S", 0.2)
    _make(tmp_path, small_campaign).close()
    path = tmp_path / "s.db"
    holder = _hold(path)
    try:
        t0 = time.monotonic()
        with pytest.raises(store_mod.StoreBusy, match=r"s\.db.*locked by another process"):
            Store.open(path)  # a writer: refused before any work starts
        assert time.monotonic() - t0 < 2.0
        with Store.open(path, readonly=True) as st:  # WAL: a reader still reads
            assert st.counts()["total"] == 6
    finally:
        holder.close()
    holder = _hold(path, exclusive=True)  # a tool holding it exclusively: readers wait too
    try:
        with pytest.raises(store_mod.StoreBusy, match=r"gave up after 0\.2 s"):
            Store.open(path, readonly=True)
    finally:
        holder.close()
    assert isinstance(store_mod.StoreBusy("x"), ValueError)  # the CLI's exit 2


@pytest.mark.parametrize(
    ("column", "value", "want"),
    [
        ("target", "{not json", "point 2, column points.target is not valid JSON"),
        ("target", '["a"]', "point 2, column points.target is not an object of numbers"),
        ("applied", '{"soi_deg": "early"}', "point 2, column points.applied is not an object"),
    ],
)
def test_a_damaged_json_column_names_store_point_and_column(
    tmp_path, small_campaign, column, value, want
):
    from bench.store import BadStore

    _make(tmp_path, small_campaign).close()
    con = sqlite3.connect(tmp_path / "s.db")
    con.execute(f"UPDATE points SET {column} = ? WHERE point_id = 2", (value,))
    con.commit()
    con.close()
    with Store.open(tmp_path / "s.db", readonly=True) as st:
        with pytest.raises(BadStore, match=want) as exc:
            st.measurements()
        assert "s.db" in str(exc.value)


def test_damaged_meta_and_trace_are_named(tmp_path, small_campaign):
    from bench.store import BadStore

    with _make(tmp_path, small_campaign) as st:
        st.mark_running(1)
        st.commit_point(_done(1), attempt=1)
    con = sqlite3.connect(tmp_path / "s.db")
    con.execute("UPDATE traces SET data = ? WHERE point_id = 1 AND channel = 'nox_g_h'", (b"xx",))
    con.execute("UPDATE meta SET value = '{oops' WHERE key = 'factors'")
    con.commit()
    con.close()
    with Store.open(tmp_path / "s.db", readonly=True) as st:
        with pytest.raises(BadStore, match="point 1, trace channel 'nox_g_h'"):
            st.trace(1)
        with pytest.raises(BadStore, match="meta 'factors'"):
            st.meta()


def test_create_removes_what_a_killed_creation_left(tmp_path, small_campaign):
    import subprocess
    import sys

    dead = subprocess.run(
        [sys.executable, "-c", "import os; print(os.getpid())"],
        text=True,
        capture_output=True,
        check=True,
    ).stdout.strip()
    left = tmp_path / f".s.db.{dead}.tmp"
    left.write_bytes(b"half a store")
    alive = tmp_path / f".s.db.{os.getppid()}.tmp"  # a live process's: left alone
    alive.write_bytes(b"being written")
    _make(tmp_path, small_campaign).close()
    assert not left.exists() and alive.exists()
