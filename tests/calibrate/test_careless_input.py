"""Issue 18 for calibrate: a careless command loses nothing, writes nothing outside its place,
and answers bad input with one clear line and exit 2 before anything is written.

Every case checks the message, the exit code, that pre-existing files are byte-identical and
that no new file is left behind. The cases that need measured data use the session's small run
(``small_run``, marked slow); the others are fast.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from calibrate.campaign import example_path
from calibrate.cli import main
from calibrate.outputs import safe_name, sweep_stale
from plant.ecu.caldata import Axis, CalibrationData
from plant.ecu.formats import dump_file
from plant.errors import ConfigError

SMALL = example_path("small")


def _snapshot(root: Path) -> dict[str, bytes | None]:
    """Every path under ``root`` with its bytes (None for directories)."""
    return {
        str(p.relative_to(root)): (None if p.is_dir() else p.read_bytes())
        for p in sorted(root.rglob("*"))
    }


def _fails(argv: list[str], capsys, code: int = 2) -> str:
    assert main(argv) == code
    err = capsys.readouterr().err.strip()
    assert err and "internal error" not in err and "Traceback" not in err, err
    return err


def _campaign(tmp_path: Path, replace: dict[str, str] | None = None, name: str = "c.toml") -> Path:
    text = SMALL.read_text(encoding="utf-8")
    for a, b in (replace or {}).items():
        assert a in text, a
        text = text.replace(a, b)
    p = tmp_path / name
    p.write_text(text, encoding="utf-8")
    return p


def _user_dir(tmp_path: Path, name: str) -> Path:
    d = tmp_path / name
    (d / "sub").mkdir(parents=True)
    (d / "thesis.tex").write_text("my own work\n")
    (d / "sub" / "data.bin").write_bytes(os.urandom(256))
    return d


# --- 1. outputs never destroy what the project did not write --------------------------------
def test_fit_refuses_to_replace_a_users_models_dir(tmp_path, capsys):
    user = _user_dir(tmp_path, "mine")
    before = _snapshot(tmp_path)
    err = _fails(["fit", "--store", str(tmp_path / "s.db"), "--models-dir", str(user)], capsys)
    assert "--models-dir" in err and str(user) in err and "refusing to replace" in err
    assert _snapshot(tmp_path) == before


def test_optimise_refuses_a_users_directory_and_a_file(tmp_path, capsys):
    user = _user_dir(tmp_path, "result")
    afile = tmp_path / "notes.txt"
    afile.write_text("keep me\n")
    before = _snapshot(tmp_path)
    for target in (user, afile):
        argv = ["optimise", "--store", str(tmp_path / "s.db"), str(SMALL), "-o", str(target)]
        err = _fails(argv, capsys)
        assert str(target) in err and "refusing to replace" in err
    assert _snapshot(tmp_path) == before
    assert not list(tmp_path.glob(".*"))  # no hidden .NAME.old.PID either


def test_run_refuses_a_non_empty_directory_that_is_no_run(tmp_path, capsys):
    user = _user_dir(tmp_path, "work")
    before = _snapshot(tmp_path)
    err = _fails(["run", str(SMALL), "-o", str(user), "--plant", "inproc"], capsys)
    assert str(user) in err and "holds no previous run" in err
    assert _snapshot(tmp_path) == before


@pytest.mark.slow
@pytest.mark.network
def test_fit_force_moves_the_old_directory_aside(small_run, tmp_path, capsys):
    user = _user_dir(tmp_path, "models")
    old = _snapshot(user)
    store = small_run.directory / "store.db"
    argv = ["fit", "--store", str(store), "--models-dir", str(user), "--no-kfold", "--force"]
    assert main(argv) == 0
    capsys.readouterr()
    aside = [p for p in tmp_path.iterdir() if p.name.startswith("models.old-")]
    assert len(aside) == 1 and _snapshot(aside[0]) == old  # visible, intact
    assert (user / "manifest.json").is_file()
    # our own directory is replaced without --force
    assert main(["fit", "--store", str(store), "--models-dir", str(user), "--no-kfold"]) == 0


# --- run directories from sanitised names, nothing created before a refusal ------------------
def test_safe_name_stays_one_component():
    for bad in ("../x/../../y", "/etc/passwd", "..", "a/b\\c", "x" * 5000, "", ".hidden"):
        s = safe_name(bad)
        assert s and "/" not in s and "\\" not in s and ".." not in s and not s.startswith(".")
        assert len(s) <= 80
    assert safe_name("small") == "small" and safe_name("pc-2.0_v3") == "pc-2.0_v3"


@pytest.mark.parametrize("name", ["../x/../../y", "/tmp/abs", "n" * 5000])
def test_run_without_o_stays_in_the_working_dir_and_leaves_nothing(
    tmp_path, monkeypatch, capsys, name
):
    """A hostile name, and a plan the plant cannot run: refused, nothing created anywhere."""
    work = tmp_path / "a" / "b"
    work.mkdir(parents=True)
    camp = _campaign(
        work,
        {'name = "small"': f"name = {json.dumps(name)}", "torque_nm = 150.0": "torque_nm = 900.0"},
    )
    monkeypatch.chdir(work)
    before = _snapshot(tmp_path)
    err = _fails(["run", str(camp), "--plant", "inproc"], capsys)
    assert "full-load" in err and "900" in err
    assert _snapshot(tmp_path) == before
    assert not Path("/tmp/abs-run").exists()


# --- temp files: SIGTERM cleans up, the next run removes what SIGKILL left ------------------
def _result_dir(tmp_path: Path, cal: CalibrationData | None = None) -> Path:
    d = tmp_path / "result"
    d.mkdir()
    if cal is None:
        cal = CalibrationData()
        cal.add(
            CalibrationData.map_label(
                "SOI_Main_KF",
                Axis(np.array([1000.0, 2000.0]), "rpm", "speed_rpm"),
                Axis(np.array([50.0, 150.0]), "Nm", "torque_nm"),
                [[2.0, 3.5], [1.0, 2.5]],
                unit="degCA",
            )
        )
    dump_file(cal, d / "calibration.json")
    (d / "result.json").write_text(json.dumps({"campaign": "x", "campaign_hash": "ab" * 32}))
    return d


def test_sigterm_during_an_export_leaves_no_temp_file(tmp_path):
    res = _result_dir(tmp_path)
    out = tmp_path / "out" / "cal.dcm"
    out.parent.mkdir()
    # hold the writer inside its temp file (fsync) until the signal comes
    code = (
        "import os, sys, time\n"
        "os.fsync = lambda fd: time.sleep(60)\n"
        "from calibrate.cli import main\n"
        "sys.exit(main(['export', sys.argv[1], '-o', sys.argv[2]]))\n"
    )
    proc = subprocess.Popen(
        [sys.executable, "-c", code, str(res), str(out)],
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        deadline = time.monotonic() + 60
        while not list(out.parent.glob(".cal.dcm.*.tmp")):
            assert proc.poll() is None, proc.stderr.read()
            assert time.monotonic() < deadline, "the export never started writing"
            time.sleep(0.05)
        proc.send_signal(signal.SIGTERM)
        rc = proc.wait(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert rc == 143, proc.stderr.read()
    assert "terminated" in proc.stderr.read()
    assert list(out.parent.iterdir()) == []  # neither the temp file nor a half target


def test_the_next_export_removes_what_a_killed_one_left(tmp_path, capsys):
    res = _result_dir(tmp_path)
    out = tmp_path / "cal.dcm"
    stale_file = tmp_path / ".cal.dcm.k3j5x9qa.tmp"
    stale_file.write_bytes(b"\0" * 1000)
    fresh = tmp_path / ".cal.dcm.aaaabbbb.tmp"  # a writer that is still at work
    fresh.write_bytes(b"\0")
    swap = tmp_path / ".cal.dcm.swp"  # not ours
    swap.write_bytes(b"editor")
    old = time.time() - 3600
    for p in (stale_file, swap):
        os.utime(p, (old, old))
    assert main(["export", str(res), "-o", str(out)]) == 0
    capsys.readouterr()
    assert out.is_file() and not stale_file.exists()
    assert fresh.exists() and swap.read_bytes() == b"editor"


def test_sweep_removes_stale_temp_directories_only(tmp_path):
    target = tmp_path / "models"
    stale = [tmp_path / ".models.ab12cd34", tmp_path / ".models.old.4242"]
    keep = tmp_path / ".models.mine"
    for d in (*stale, keep):
        d.mkdir()
        (d / "f").write_text("x")
        os.utime(d, (0, 0))
    assert sorted(sweep_stale(target)) == sorted(stale)
    assert keep.is_dir()


# --- 2. identity checked where data meets a campaign ----------------------------------------
def _plan(tmp_path: Path, capsys, campaign: Path = SMALL) -> Path:
    out = tmp_path / "plan.csv"
    assert main(["plan", str(campaign), "-o", str(out)]) == 0
    capsys.readouterr()
    return out


def test_plan_check_refuses_rows_moved_to_another_operating_point(tmp_path, capsys):
    plan = _plan(tmp_path, capsys)
    text = plan.read_text().replace(",0,1500,80,", ",0,3000,900,", 2)
    plan.write_text(text)
    before = _snapshot(tmp_path)
    err = _fails(["plan", str(SMALL), "--check", str(plan)], capsys)
    assert "3000" in err and "not that of its operating point" in err
    # bench run --plan refuses it before the plant is touched: no store is made
    store = tmp_path / "s.db"
    argv = ["bench", "run", str(SMALL), "--plan", str(plan), "--store", str(store)]
    argv += ["--plant", "udp://127.0.0.1:9"]
    err = _fails(argv, capsys)
    assert "not that of its operating point" in err
    assert _snapshot(tmp_path) == before


def test_plan_check_refuses_another_campaigns_plan(tmp_path, capsys):
    plan = _plan(tmp_path, capsys)
    other = _campaign(tmp_path, {'name = "small"': 'name = "other"'}, "other.toml")
    err = _fails(["plan", str(other), "--check", str(plan)], capsys)
    assert "made for campaign 'small'" in err
    edited = _campaign(tmp_path, {"seed = 7": "seed = 7  # edited"}, "edited.toml")
    err = _fails(["plan", str(edited), "--check", str(plan)], capsys)
    assert "another version of the campaign file" in err
    # operating points changed in the campaign (sidecar hash removed to isolate the check)
    side = plan.with_suffix(".toml")
    side.write_text(
        "\n".join(ln for ln in side.read_text().splitlines() if "campaign_hash" not in ln)
    )
    moved = _campaign(tmp_path, {"speed_rpm = 2250.0": "speed_rpm = 2500.0"}, "moved.toml")
    err = _fails(["plan", str(moved), "--check", str(plan)], capsys)
    assert "operating points" in err and "2500" in err


@pytest.mark.slow
@pytest.mark.network
def test_fit_refuses_another_campaigns_store(small_run, tmp_path, capsys):
    store = small_run.directory / "store.db"
    models = tmp_path / "models"
    other = _campaign(tmp_path, {'name = "small"': 'name = "other"'}, "other.toml")
    err = _fails(["fit", "--store", str(store), str(other), "--models-dir", str(models)], capsys)
    assert "was measured for campaign 'small'" in err and "other.toml" in err
    wider = _campaign(tmp_path, {"high = 50.0": "high = 60.0"}, "wider.toml")
    err = _fails(["fit", "--store", str(store), str(wider), "--models-dir", str(models)], capsys)
    assert "[factors] differs" in err and "wider.toml" in err
    assert not models.exists()
    # another optimisation setting fits the same measurements (a warning, not a refusal)
    tweaked = _campaign(tmp_path, {"seed = 7": "seed = 7  # tweaked"}, "tweaked.toml")
    argv = ["fit", "--store", str(store), str(tweaked), "--models-dir", str(models), "--no-kfold"]
    assert main(argv) == 0
    assert (models / "manifest.json").is_file()


@pytest.mark.slow
@pytest.mark.network
def test_optimise_refuses_models_of_other_factor_bounds(small_run, tmp_path, capsys):
    other = _campaign(tmp_path, {"high = 50.0": "high = 40.0"}, "narrow.toml")
    out = tmp_path / "result"
    argv = ["optimise", "--store", str(small_run.directory / "store.db"), str(other)]
    argv += ["--models-dir", str(small_run.directory / "models"), "-o", str(out)]
    err = _fails(argv, capsys)
    assert "do not belong to this campaign" in err and "egr_pct" in err and "0..50" in err
    assert not out.exists()


# --- 3. calibrations checked on load ---------------------------------------------------------
def test_an_empty_calibration_is_not_exported(tmp_path, capsys):
    empty = tmp_path / "empty.dcm"
    empty.write_text("KONSERVIERUNG_FORMAT 2.0\n")
    res = _result_dir(tmp_path, CalibrationData())
    for src in (empty, res):
        out = tmp_path / "out.cdfx"
        err = _fails(["export", str(src), "-o", str(out)], capsys)
        assert "no labels" in err
        assert not out.exists()


# --- 4. plans checked against the plant ------------------------------------------------------
def test_plan_names_an_operating_point_beyond_full_load(tmp_path, capsys):
    camp = _campaign(
        tmp_path,
        {"speed_rpm = 2250.0": "speed_rpm = 2000.0", "torque_nm = 150.0": "torque_nm = 900.0"},
    )
    out = tmp_path / "plan.csv"
    err = _fails(["plan", str(camp), "-o", str(out)], capsys)
    assert "operating point 1 (2000 rpm, 900 Nm)" in err and "full-load curve" in err
    assert not out.exists()


# --- 5. numeric options, campaign size, bounded error output --------------------------------
@pytest.mark.parametrize(
    "argv",
    [
        ["bench", "status", "--store", "s.db", "--events", "-5"],
        ["run", str(SMALL), "--limit-points", "0"],
        ["bench", "run", str(SMALL), "--limit-points", "-1"],
        ["plan", str(SMALL), "--augment", "p.csv", "--new", "0"],
        ["plan", str(SMALL), "--seed", "-3"],
        ["validate", "--cal", "x.dcm", "--seed", "nan"],
        ["optimise", "--store", "s.db", str(SMALL), "--validate", "-1"],
    ],
)
def test_numeric_options_are_range_checked(argv, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert "must be at least" in err or "expected an integer" in err
    assert list(tmp_path.iterdir()) == []


def test_a_huge_campaign_is_refused_at_once(tmp_path, capsys):
    big = tmp_path / "big.toml"
    text = SMALL.read_text()
    point = "\n[[operating_points]]\nspeed_rpm = 1500.0\ntorque_nm = 80.0\nweight = 1.0\n"
    big.write_text(text + point * 50_000)
    t0 = time.perf_counter()
    err = _fails(["plan", str(big)], capsys)
    assert time.perf_counter() - t0 < 5.0
    assert "big.toml" in err and "MB" in err


def test_error_output_is_bounded(tmp_path, capsys):
    limits = "".join(f'\n[[limits]]\nsignal = "nope_{i}"\nmax = 1.0\n' for i in range(60))
    camp = tmp_path / "many.toml"
    camp.write_text(SMALL.read_text() + limits)
    assert main(["plan", str(camp)]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert "60 problems" in lines[0]
    assert len(lines) == 1 + 20 + 1 and lines[-1].strip() == "... and 40 more problems"


def test_a_huge_design_is_a_clear_error_not_a_memory_error(tmp_path, capsys):
    camp = _campaign(tmp_path, {"points = 12": "points = 10000000"})
    err = _fails(["plan", str(camp)], capsys)
    assert "design.points" in err and "at most" in err


# --- 6. no internal error for what a user can type -------------------------------------------
def test_report_to_an_existing_file_and_a_missing_or_foreign_store(tmp_path, capsys):
    f = tmp_path / "report.html"
    f.write_text("<p>mine</p>")
    err = _fails(["report", "--store", str(tmp_path / "s.db"), "-o", str(f)], capsys)
    assert "not a directory" in err and f.read_text() == "<p>mine</p>"
    junk = tmp_path / "junk.db"
    junk.write_bytes(b"this is not sqlite" * 10)
    for argv in (
        ["fit", "--store", str(junk), "--models-dir", str(tmp_path / "m")],
        ["fit", "--store", str(tmp_path / "missing.db"), "--models-dir", str(tmp_path / "m")],
        ["bench", "status", "--store", str(junk)],
    ):
        err = _fails(argv, capsys)
        assert "store" in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["junk.db", "report.html"]


def test_a_file_name_too_long_is_bad_input(tmp_path, capsys):
    err = _fails(["plan", str(SMALL), "-o", str(tmp_path / ("p" * 300 + ".csv"))], capsys)
    assert "too long" in err.lower()
    assert list(tmp_path.iterdir()) == []


def test_campaign_not_utf8_and_example_names_are_checked(tmp_path, capsys):
    bad = tmp_path / "utf16.toml"
    bad.write_bytes(SMALL.read_text().encode("utf-16"))
    err = _fails(["plan", str(bad)], capsys)
    assert "not UTF-8" in err and "utf16.toml" in err
    err = _fails(["demo", str(tmp_path / "d"), "--example", "../../../etc/passwd"], capsys)
    assert "no shipped example campaign" in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["utf16.toml"]


def test_a_locked_store_is_a_message_not_an_internal_error(monkeypatch, capsys):
    """The store's own busy timeout ends in sqlite's OperationalError; the CLI says what it is."""
    import sqlite3

    import calibrate.pipeline as pipeline

    def locked(*a, **kw):
        raise sqlite3.OperationalError("database is locked")

    monkeypatch.setattr(pipeline, "fit", locked)
    err = _fails(["fit", "--store", "s.db"], capsys, code=2)
    assert "store: database is locked" in err and "another process" in err


@pytest.mark.parametrize(
    ("argv", "want"),
    [
        (["plan", str(SMALL), "-o", "{tmp}"], "is a directory; give a file name"),
        (["plan", str(SMALL), "--check", "{tmp}/x.txt"], "is not a plan"),
        (["plan", "{tmp}"], "is not a regular file"),
        (["fit", "--store", "{tmp}", "--models-dir", "{tmp}/m"], "is not a file"),
    ],
)
def test_paths_of_the_wrong_kind(tmp_path, capsys, argv, want):
    (tmp_path / "x.txt").write_text("not a plan\n")
    before = _snapshot(tmp_path)
    err = _fails([a.replace("{tmp}", str(tmp_path)) for a in argv], capsys)
    assert want in err
    assert _snapshot(tmp_path) == before


# --- stores: locked, damaged, looked at read-only ---------------------------------------------
@pytest.fixture(scope="module")
def store_file(tmp_path_factory) -> Path:
    """A store of the small campaign with its plan and no measurement (made once)."""
    import pandas as pd

    from bench.store import Store
    from calibrate.benchspec import campaign_record
    from calibrate.campaign import load_file

    base = tmp_path_factory.mktemp("store")
    plan = base / "plan.csv"
    assert main(["plan", str(SMALL), "-o", str(plan)]) == 0
    camp = load_file(SMALL)
    path = base / "s.db"
    Store.create(path, campaign_record(camp, SMALL.read_text()), pd.read_csv(plan)).close()
    return path


def _copy(store_file: Path, tmp_path: Path) -> Path:
    p = tmp_path / "s.db"
    p.write_bytes(store_file.read_bytes())
    return p


def test_bench_status_on_a_copied_store_leaves_no_wal_or_shm(store_file, tmp_path, capsys):
    store = _copy(store_file, tmp_path)
    before = _snapshot(tmp_path)
    assert main(["bench", "status", "--store", str(store)]) == 0
    assert "pending    24" in capsys.readouterr().out
    assert _snapshot(tmp_path) == before  # no -wal, no -shm
    assert main(["report", "--store", str(store), "-o", str(tmp_path / "r")]) == 0
    capsys.readouterr()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["r", "s.db"]
    assert store.read_bytes() == before["s.db"]


def test_a_store_locked_by_another_writer_is_named_in_bounded_time(
    store_file, tmp_path, monkeypatch, capsys
):
    import sqlite3

    from bench import store as store_mod

    monkeypatch.setattr(store_mod, "BUSY_TIMEOUT_S", 0.3)
    store = _copy(store_file, tmp_path)
    holder = sqlite3.connect(store, isolation_level=None)
    holder.execute("PRAGMA locking_mode=EXCLUSIVE")
    holder.execute("BEGIN EXCLUSIVE")
    holder.execute("UPDATE meta SET value = value WHERE key = 'name'")
    try:
        for argv in (
            ["bench", "status", "--store", str(store)],
            ["fit", "--store", str(store), "--models-dir", str(tmp_path / "m")],
        ):
            t0 = time.monotonic()
            err = _fails(argv, capsys)
            assert time.monotonic() - t0 < 3.0
            assert str(store) in err and "locked by another process" in err
            assert "OperationalError" not in err
    finally:
        holder.close()
    assert not (tmp_path / "m").exists()


def test_a_store_with_a_corrupt_target_names_store_point_and_column(store_file, tmp_path, capsys):
    import sqlite3

    store = _copy(store_file, tmp_path)
    con = sqlite3.connect(store)
    con.execute("UPDATE points SET target = '{\"soi_deg\": 1.0,' WHERE point_id = 5")
    con.commit()
    con.close()
    before = _snapshot(tmp_path)
    for argv in (
        ["fit", "--store", str(store), "--models-dir", str(tmp_path / "m")],
        ["report", "--store", str(store), "-o", str(tmp_path / "r")],
    ):
        err = _fails(argv, capsys)
        assert str(store) in err and "point 5, column points.target is not valid JSON" in err
        assert "JSONDecodeError" not in err
    assert _snapshot(tmp_path) == before


# --- plant serve: numbers range-checked, an address in use is bad input ----------------------
@pytest.mark.parametrize(
    ("option", "value", "want"),
    [
        ("--stream-hz", "1e9", "--stream-hz 1e+09: must be > 0 and <= 100000"),
        ("--stream-hz", "nan", "--stream-hz nan: must be > 0"),
        ("--duration-s", "-1", "--duration-s -1: must be > 0"),
        ("--rate-hz", "0", "--rate-hz 0: must be > 0"),
        ("--max-speedup", "-1", "--max-speedup -1: must be in 0..1e+06"),
        ("--watchdog-ms", "1e9", "--watchdog-ms 1e+09: must be in 100..5000"),
        ("--spin-us", "-5", "--spin-us -5: must be in 0..100000"),
        ("--link-hz", "0", "--link-hz 0: must be > 0"),
        ("--rt-priority", "0", "--rt-priority 0: must be in 1..99"),
        ("--seed", "-1", "--seed -1: must be in 0..4294967295"),
        ("--fmu-step-s", "-1", "--fmu-step-s -1: must be > 0"),
    ],
)
def test_plant_serve_numbers_are_range_checked(option, value, want, capsys):
    err = _fails(["plant", "serve", "--udp", "127.0.0.1:0", option, value], capsys)
    assert want in err and len(err.splitlines()) == 1


def test_plant_serve_stream_faster_than_its_steps_is_refused(capsys):
    argv = ["plant", "serve", "--udp", "127.0.0.1:0", "--rate-hz", "500", "--stream-hz", "1000"]
    err = _fails(argv, capsys)
    assert "--stream-hz 1000 is faster than the step rate --rate-hz 500" in err


@pytest.mark.parametrize("flag", ["--udp", "--xcp"])
def test_plant_serve_on_a_port_in_use_exits_2_naming_the_address(flag, capsys):
    import socket

    taken = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    taken.bind(("127.0.0.1", 0))
    addr = f"127.0.0.1:{taken.getsockname()[1]}"
    try:
        argv = ["plant", "serve", "--clock", "fast", "--duration-s", "5", "--udp", "127.0.0.1:0"]
        err = _fails([*argv, flag, addr], capsys)
    finally:
        taken.close()
    assert f"{flag} {addr}: address already in use" in err
    assert "listening" not in capsys.readouterr().out


def test_bench_status_events_must_not_be_negative(tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["bench", "status", "--store", str(tmp_path / "s.db"), "--events", "-5"])
    assert exc.value.code == 2
    assert "--events: must be at least 0" in capsys.readouterr().err


# --- calibrations checked on load: limits, empty files, encodings ----------------------------
def _baseline_dcm(tmp_path: Path, first_soi: str | None = None, name: str = "cal.dcm") -> Path:
    from plant.ecu.ecu import baseline_calibration
    from plant.ecu.labels import to_caldata

    p = tmp_path / name
    dump_file(to_caldata(baseline_calibration("pc-2.0")), p)
    if first_soi is not None:
        text = p.read_text()
        head = text.index("KENNFELD SOI_Main_KF")
        at = text.index("WERT ", head) + len("WERT ")
        end = text.index(" ", at)
        p.write_text(text[:at] + first_soi + text[end:])
    return p


@pytest.mark.parametrize(("soi", "limit"), [("1e308", "1e+308"), ("-400", "-400")])
def test_a_soi_map_beyond_its_limits_is_refused_on_load(tmp_path, capsys, soi, limit):
    cal = _baseline_dcm(tmp_path, soi)
    before = _snapshot(tmp_path)
    for argv in (
        ["plant", "simulate", "--cycle", "nedc", "--cal", str(cal)],
        ["validate", "--cal", str(cal), "--cycle", "nedc"],
        ["plant", "serve", "--udp", "127.0.0.1:0", "--duration-s", "5", "--cal", str(cal)],
    ):
        err = _fails(argv, capsys)
        assert (
            f"label 'SOI_Main_KF' [0, 0] (at 600 rpm, 0 Nm): {limit} is outside its limits "
            "-20..30 degCA" in err
        ), err
    assert _snapshot(tmp_path) == before


def test_clamp_cal_clamps_and_reports_every_cell(tmp_path, capsys):
    from plant.ecu.labels import check_limits, clamp_to_limits
    from plant.serve import load_calibration

    cal = _baseline_dcm(tmp_path, "-400")
    data = load_calibration(str(cal), clamp=True)
    err = capsys.readouterr().err
    assert "--clamp-cal" in err and "-400 is outside" in err and "clamped to -20" in err
    assert data["SOI_Main_KF"].value[0, 0] == -20.0 and check_limits(data) == []
    # a breakpoint outside its limits is not clamped (the axis could stop increasing)
    from plant.ecu.formats import load_file

    text = cal.read_text().replace("ST/X 600.0 800.0", "ST/X -600.0 800.0", 1)
    cal.write_text(text)
    with pytest.raises(ValueError, match=r"x axis breakpoint 0: -600 .*not clamped"):
        clamp_to_limits(load_file(cal))


@pytest.mark.parametrize(
    ("name", "content"),
    [
        ("e.dcm", "KONSERVIERUNG_FORMAT 2.0\n"),
        ("e.csv", "label,kind,role,i,j,value,unit,axis\n"),
        ("e.json", None),
        ("e.cdfx", None),
    ],
)
def test_an_empty_calibration_is_refused_on_load(tmp_path, capsys, name, content):
    from plant.ecu.formats import dumps, format_for_path

    p = tmp_path / name
    p.write_text(content if content is not None else dumps(CalibrationData(), format_for_path(p)))
    before = _snapshot(tmp_path)
    err = _fails(["plant", "simulate", "--cycle", "nedc", "--cal", str(p)], capsys)
    assert f"{p}: the calibration holds no labels" in err
    err = _fails(["export", str(p), "-o", str(tmp_path / "out.dcm")], capsys)
    assert "holds no labels" in err
    assert _snapshot(tmp_path) == before


@pytest.mark.parametrize("encoding", ["utf-16", "utf-16-le", "utf-16-be"])
def test_a_utf16_dcm_is_read_with_or_without_bom(tmp_path, capsys, encoding):
    from plant.ecu.formats import load_file

    src = _baseline_dcm(tmp_path)
    p = tmp_path / "u16.dcm"
    p.write_bytes(src.read_text().encode(encoding))
    assert load_file(p).equals(load_file(src))
    binary = tmp_path / "bin.dcm"
    binary.write_bytes(bytes(range(256)) * 4)
    err = _fails(["export", str(binary), "-o", str(tmp_path / "o.json")], capsys)
    assert "bin.dcm, line 1: holds NUL bytes" in err


def test_export_never_replaces_a_file_hil_calibrate_did_not_write(tmp_path, capsys):
    res = _result_dir(tmp_path)
    mine = tmp_path / "mine.dcm"
    mine.write_text("* my own hand-tuned calibration\n")
    before = _snapshot(tmp_path)
    err = _fails(["export", str(res), "-o", str(mine)], capsys)
    assert str(mine) in err and "not written by hil-calibrate" in err
    assert _snapshot(tmp_path) == before
    ours = tmp_path / "ours.dcm"
    for _ in range(2):  # our own file is replaced without --force
        assert main(["export", str(res), "-o", str(ours)]) == 0
    assert main(["export", str(res), "-o", str(mine), "--force"]) == 0
    capsys.readouterr()
    aside = [p for p in tmp_path.iterdir() if p.name.startswith("mine.dcm.old-")]
    assert len(aside) == 1 and aside[0].read_text() == "* my own hand-tuned calibration\n"
    assert "hil-calibrate" in mine.read_text()


def test_plan_never_overwrites_the_campaign_or_a_foreign_file(tmp_path, capsys):
    camp = _campaign(tmp_path, name="small.toml")
    notes = tmp_path / "notes.csv"
    notes.write_text("my,own\n1,2\n")
    side = tmp_path / "other.toml"
    side.write_text('[campaign]\nname = "mine"\n')
    before = _snapshot(tmp_path)
    err = _fails(["plan", str(camp), "-o", str(tmp_path / "small.csv")], capsys)
    assert "would overwrite the campaign file itself" in err
    for out in (notes, tmp_path / "other.csv"):
        err = _fails(["plan", str(camp), "-o", str(out)], capsys)
        assert "is not a plan file" in err and "--force" in err
    assert _snapshot(tmp_path) == before
    ours = tmp_path / "p.csv"
    for _ in range(2):  # a plan of ours is replaced
        assert main(["plan", str(camp), "-o", str(ours)]) == 0
    assert main(["plan", str(camp), "-o", str(notes), "--force"]) == 0
    capsys.readouterr()
    aside = [p for p in tmp_path.iterdir() if p.name.startswith("notes.csv.old-")]
    assert len(aside) == 1 and aside[0].read_text() == "my,own\n1,2\n"


def test_a2l_never_replaces_a_foreign_file(tmp_path, capsys):
    mine = tmp_path / "ecu.a2l"
    mine.write_text("/* my own A2L */\n")
    err = _fails(["plant", "a2l", "-o", str(mine)], capsys)
    assert "not written by hil-calibrate" in err and mine.read_text() == "/* my own A2L */\n"
    ours = tmp_path / "ours.a2l"
    for _ in range(2):
        assert main(["plant", "a2l", "-o", str(ours)]) == 0


@pytest.mark.parametrize(
    ("xml", "want"),
    [
        ("<MSRSW><A></B></MSRSW>", "line 2, /MSRSW[1]/A[1]: not well-formed XML"),
        ("<MSRSW>&undefined;</MSRSW>", "Entity 'undefined' not defined"),
        (
            '<!DOCTYPE x [<!ENTITY a "aaaaaaaa"><!ENTITY b "&a;&a;&a;&a;&a;&a;">]>\n'
            "<MSRSW>&b;&b;&b;</MSRSW>",
            "refused: the document declares entities",
        ),
        (
            '<!DOCTYPE x [<!ENTITY e SYSTEM "file:///etc/passwd">]>\n<MSRSW>&e;</MSRSW>',
            "refused: the document declares entities",
        ),
    ],
)
def test_xml_errors_in_a_cdfx_are_bad_input_with_their_place(tmp_path, capsys, xml, want):
    p = tmp_path / "bad.cdfx"
    p.write_text('<?xml version="1.0"?>\n' + xml)
    err = _fails(["export", str(p), "-o", str(tmp_path / "out.dcm")], capsys)
    assert "bad.cdfx" in err and want in err and "ParseError" not in err
    assert sorted(q.name for q in tmp_path.iterdir()) == ["bad.cdfx"]


def test_simulate_out_never_replaces_a_users_file(tmp_path, capsys):
    """``plant simulate --out`` onto the user's own cycle file (or any CSV, which carries no
    mark of its writer) is refused before the run; --force moves it aside; a Parquet trace
    of ours is replaced."""
    cycle = tmp_path / "my_cycle.csv"
    cycle.write_text("time_s,speed_kmh\n0,0\n5,20\n10,0\n")
    before = cycle.read_bytes()
    argv = ["plant", "simulate", "--cycle", str(cycle), "--record-hz", "5", "--json"]
    assert main([*argv, "--out", str(cycle)]) == 2
    assert "not replaced" in capsys.readouterr().err
    assert cycle.read_bytes() == before and sorted(p.name for p in tmp_path.iterdir()) == [
        "my_cycle.csv"
    ]
    foreign = tmp_path / "t.parquet"
    foreign.write_bytes(b"PAR1 somebody else's data PAR1")
    assert main([*argv, "--out", str(foreign)]) == 2
    assert "not written by hil-calibrate" in capsys.readouterr().err
    assert main([*argv, "--out", str(foreign), "--force"]) == 0  # moved aside, then written
    capsys.readouterr()
    aside = [p for p in tmp_path.iterdir() if p.name.startswith("t.parquet.old-")]
    assert len(aside) == 1 and aside[0].read_bytes() == b"PAR1 somebody else's data PAR1"
    assert main([*argv, "--out", str(foreign)]) == 0  # our own trace: replaced
    capsys.readouterr()
    import pandas as pd

    assert len(pd.read_parquet(foreign)) > 0


def test_plot_outputs_never_replace_a_users_png(tmp_path, capsys):
    """``plan --plot`` onto a PNG the project did not write is refused before the plan is
    made; the project's own PNGs carry its mark and are replaced."""
    from calibrate.outputs import PNG_METADATA, check_png

    theirs = tmp_path / "holiday.png"
    theirs.write_bytes(b"\x89PNG\r\n\x1a\n somebody's photo")
    camp = str(example_path("small"))
    assert main(["plan", camp, "--plot", str(theirs)]) == 2
    assert "not written by hil-calibrate" in capsys.readouterr().err
    assert theirs.read_bytes() == b"\x89PNG\r\n\x1a\n somebody's photo"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["holiday.png"]
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ours = tmp_path / "ours.png"
    fig = plt.figure()
    fig.savefig(ours, metadata=PNG_METADATA)
    plt.close(fig)
    assert check_png(str(ours)) == ours  # recognised as ours
    with pytest.raises(ConfigError, match=r"must be a \.png"):
        check_png(str(tmp_path / "x.jpg"))
