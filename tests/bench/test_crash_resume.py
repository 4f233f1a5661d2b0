"""SIGKILL the runner at random moments several times; the next run resumes; at the end every
plan point is done exactly once and the database is intact."""

from __future__ import annotations

import os
import random
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytestmark = [pytest.mark.slow, pytest.mark.timeout(180)]

WORKER = Path(__file__).with_name("crash_worker.py")


def _env():
    env = dict(os.environ)
    root = str(Path(__file__).resolve().parents[2])
    env["PYTHONPATH"] = root + os.pathsep + env.get("PYTHONPATH", "")
    return env


def _done_count(path: Path) -> int:
    if not path.exists():
        return 0
    con = sqlite3.connect(f"file:{path}?mode=ro", uri=True)
    try:
        return con.execute("SELECT COUNT(*) FROM points WHERE status = 'done'").fetchone()[0]
    except sqlite3.DatabaseError:
        return 0
    finally:
        con.close()


def _running(path: Path) -> bool:
    if not path.exists():
        return False
    con = sqlite3.connect(f"file:{path}?mode=ro", uri=True, timeout=1.0)
    try:
        return con.execute("SELECT COUNT(*) FROM points WHERE status = 'running'").fetchone()[0] > 0
    except sqlite3.DatabaseError:
        return False
    finally:
        con.close()


def test_kill_and_resume(tmp_path):
    rng = random.Random(1234)
    store = tmp_path / "crash.db"
    kills = 0
    progress = []
    for _ in range(12):
        if kills >= 4:
            break
        proc = subprocess.Popen(
            [sys.executable, str(WORKER), str(store)],
            env=_env(),
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        # wait until the runner is inside a point, then kill at a random moment after
        deadline = time.monotonic() + 30
        while proc.poll() is None and time.monotonic() < deadline and not _running(store):
            time.sleep(0.01)
        time.sleep(rng.uniform(0.0, 0.6))
        if proc.poll() is None:
            proc.send_signal(signal.SIGKILL)
            kills += 1
        proc.communicate(timeout=30)
        progress.append(_done_count(store))
    assert kills >= 3, progress
    final = subprocess.run(
        [sys.executable, str(WORKER), str(store)],
        env=_env(),
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert final.returncode == 0, final.stderr[-2000:]
    assert "complete" in final.stdout
    # committed points survived every kill: the done count never went down
    assert progress == sorted(progress)
    con = sqlite3.connect(store)
    try:
        assert con.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
        rows = con.execute(
            "SELECT point_id, status, attempts, finished FROM points ORDER BY point_id"
        ).fetchall()
        assert [r[1] for r in rows] == ["done"] * 8
        assert all(r[3] is not None for r in rows)
        # exactly one result set and one trace per point (no duplicate or partial rows)
        per_point = dict(
            con.execute("SELECT point_id, COUNT(*) FROM results GROUP BY point_id").fetchall()
        )
        assert set(per_point) == set(range(8)) and len(set(per_point.values())) == 1
        ev = dict(
            con.execute("SELECT point_id, COUNT(*) FROM evidence GROUP BY point_id").fetchall()
        )
        assert ev == dict.fromkeys(range(8), 1)
        traces = con.execute(
            "SELECT point_id, COUNT(DISTINCT channel), COUNT(*) FROM traces GROUP BY point_id"
        ).fetchall()
        assert len(traces) == 8 and all(a == b for _, a, b in traces)
        # some point was interrupted and retried
        assert max(r[2] for r in rows) >= 2
    finally:
        con.close()
