"""Scenario files: parsing with line-numbered errors, validation against a plant, checks,
the runner, and the ``calibrate plant simulate --scenario`` command."""

from __future__ import annotations

import json
import math
import textwrap

import pandas as pd
import pytest

from calibrate.cli import main
from plant.errors import FormatError, UnknownNameError
from plant.family import get_plant
from plant.scenario import (
    Check,
    evaluate,
    find_scenario,
    list_scenarios,
    load_file,
    loads,
    loads_csv,
    run_scenario,
    validate,
)

BASE = """
[scenario]
name = "t"
model = "aero-diesel"
duration_s = 2.0

[initial]
prop_speed_set_rpm = 2200

[[setpoint]]
t_s = 0.5
engine_on = 1

[[setpoint]]
t_s = 1.0
ramp_s = 0.5
fuel_cmd_pct = 50
"""


@pytest.fixture(scope="module")
def aero():
    return get_plant("aero-diesel")


def _line_of(text: str, needle: str) -> int:
    return next(k + 1 for k, line in enumerate(text.splitlines()) if needle in line)


def test_parse_setpoints_and_schedule(aero):
    sc = loads(BASE)
    assert sc.name == "t" and sc.model == "aero-diesel" and sc.duration_s == 2.0
    assert [(s.t_s, s.signal, s.value, s.ramp_s) for s in sc.setpoints] == [
        (0.5, "engine_on", 1.0, 0.0),
        (1.0, "fuel_cmd_pct", 50.0, 0.5),
    ]
    assert sc.setpoints[1].line == _line_of(BASE, "[[setpoint]]") + 4
    res = run_scenario(sc, aero)
    tr = res.trace.set_index("time_s")
    assert tr.loc[0.49, "engine_on"] == 0.0 and tr.loc[0.5, "engine_on"] == 1.0
    assert tr.loc[1.0, "fuel_cmd_pct"] == 0.0
    assert tr.loc[1.25, "fuel_cmd_pct"] == pytest.approx(25.0)
    assert tr.loc[1.5, "fuel_cmd_pct"] == 50.0 and tr.loc[2.0, "fuel_cmd_pct"] == 50.0
    assert len(res.trace) == 201 and res.trace["time_s"].iloc[-1] == pytest.approx(2.0)
    assert res.passed and res.checks == []


def test_times_out_of_order_name_the_line():
    text = BASE + "\n[[setpoint]]\nt_s = 0.2\nfuel_cmd_pct = 10\n"
    with pytest.raises(FormatError, match="times must not decrease") as exc:
        loads(text, source="x.toml")
    assert exc.value.line == len(BASE.splitlines()) + 2
    assert "x.toml" in str(exc.value) and f"line {exc.value.line}" in str(exc.value)


def test_overlapping_ramp_is_refused():
    text = BASE + "\n[[setpoint]]\nt_s = 1.2\nfuel_cmd_pct = 10\n"
    with pytest.raises(FormatError, match="before its previous ramp ends"):
        loads(text)


@pytest.mark.parametrize(
    ("extra", "match"),
    [
        ("\n[[setpoint]]\nt_s = 1.6\nwarp_drive_pct = 3\n", "'warp_drive_pct' is not an input"),
        ("\n[[setpoint]]\nt_s = 1.6\nspeed_rpm = 3\n", "'speed_rpm' is not an input"),
        ("\n[[setpoint]]\nt_s = 1.6\nfuel_cmd_pct = 130\n", r"out of range \[0, 100\]"),
        ("\n[[setpoint]]\nt_s = 1.6\nprop_speed_set_rpm = 900\n", "out of range"),
    ],
)
def test_validation_against_the_plant_names_the_line(aero, extra, match):
    text = BASE + extra
    sc = loads(text, source="s.toml")
    with pytest.raises(FormatError, match=match) as exc:
        validate(sc, aero)
    assert exc.value.line == len(BASE.splitlines()) + 2


def test_bad_parameter_and_initial_values(aero):
    with pytest.raises(FormatError, match="not one of A, B"):
        validate(loads(BASE + '\n[parameters]\nstarter_mode = "C"\n'), aero)
    with pytest.raises(FormatError, match="is not a parameter"):
        validate(loads(BASE + "\n[parameters]\nengine_on = 1\n"), aero)
    with pytest.raises(FormatError, match=r"\[initial\].*out of range"):
        validate(loads(BASE.replace("= 2200", "= 5000")), aero)


@pytest.mark.parametrize(
    ("check", "match"),
    [
        ('signal = "speed_rpm"\nkind = "median"\nmax = 1', "unknown kind 'median'"),
        ('signal = "speed_rpm"\nkind = "mean"', "needs target/tol or min/max"),
        ('signal = "speed_rpm"\nkind = "mean"\ntarget = 1', "target and tol together"),
        ('signal = "speed_rpm"\nkind = "settle"\nlevel = 800\nmax = 2', "needs band"),
        ('signal = "speed_rpm"\nkind = "first_above"\nmax = 2', "needs level"),
        ('signal = "speed_rpm"\nkind = "max"\nmax = 2\nwindow_s = [3, 1]', "end before start"),
        ('signal = "speed_rpm"\nkind = "max"\nmax = 2\nwhen = ["a", "!=", 1]', "when must be"),
        ('signal = "speed_rpm"\nkind = "max"\nmaximum = 2', "unknown key"),
    ],
)
def test_bad_checks_name_the_line(check, match):
    text = BASE + "\n[[check]]\n" + check + "\n"
    with pytest.raises(FormatError, match=match) as exc:
        loads(text)
    assert exc.value.line == len(BASE.splitlines()) + 2


def test_bad_toml_and_unknown_sections():
    with pytest.raises(FormatError, match="not valid TOML") as exc:
        loads("[scenario]\nduration_s = = 3\n")
    assert exc.value.line == 2
    with pytest.raises(FormatError, match="unknown section"):
        loads(BASE + "\n[setpoints]\na = 1\n")
    with pytest.raises(FormatError, match="needs duration_s"):
        loads("[scenario]\nname = 'x'\n")
    with pytest.raises(FormatError, match="duration_s must be positive"):
        loads("[scenario]\nduration_s = -1\n")


def test_csv_scenarios(tmp_path, aero):
    text = "time_s,signal,value,ramp_s\n0.5,engine_on,1,\n# comment\n1.0,fuel_cmd_pct,40,0.5\n"
    sc = loads_csv(text, name="c")
    assert sc.duration_s == pytest.approx(2.5)
    assert [s.line for s in sc.setpoints] == [2, 4]
    f = tmp_path / "c.csv"
    f.write_text(text)
    assert load_file(f).setpoints == sc.setpoints
    with pytest.raises(FormatError, match="header") as exc:
        loads_csv("t,signal,value\n")
    assert exc.value.line == 1
    with pytest.raises(FormatError, match="times must not decrease") as exc:
        loads_csv("time_s,signal,value\n1,engine_on,1\n0.5,engine_on,0\n")
    assert exc.value.line == 3
    with pytest.raises(FormatError, match="columns") as exc:
        loads_csv("time_s,signal,value\n1,engine_on\n")
    assert exc.value.line == 2
    with pytest.raises(FormatError, match="out of range") as exc:
        validate(loads_csv("time_s,signal,value\n1,fuel_cmd_pct,-5\n"), aero)
    assert exc.value.line == 2


def test_check_kinds_on_a_synthetic_trace():
    t = [0.0, 0.1, 0.2, 0.3, 0.4, 0.5]
    tr = pd.DataFrame({"time_s": t, "a": [0, 5, 12, 9, 10, 10], "b": [1, 1, 0, 0, 0, 0]})
    inf = math.inf

    def c(kind, lo=-inf, hi=inf, **kw):
        return Check(kind, "a", kind, low=lo, high=hi, **kw)

    res = evaluate(
        tr,
        [
            c("mean", 7.0, 8.0),
            c("max", hi=12.0),
            c("min", lo=1.0),
            c("first_above", hi=0.2, level=10.0),
            c("first_below", level=0.0, hi=1.0),
            c("settle", hi=0.35, level=10.0, band=1.0),
            c("step_max", hi=7.0),
            c("rise_max", hi=5.0),
            c("all", 0.0, 10.0, window_s=(0.3, 0.6)),
            c("all", 10.0, 10.0, when=("b", "<", 0.5)),
            c("at", 9.0, 9.0, window_s=(0.3, 0.5)),
        ],
    )
    got = {r.check.kind + ("" if r.passed else "!"): round(r.value, 6) for r in res}
    assert got == {
        "mean": pytest.approx(7.666667),
        "max": 12.0,
        "min!": 0.0,
        "first_above": 0.2,
        "first_below!": pytest.approx(math.nan, nan_ok=True),
        "settle": 0.3,
        "step_max": 7.0,
        "rise_max!": 7.0,
        "all": 10.0,
        "all!": 12.0,
        "at": 9.0,
    }


def test_shipped_scenarios_and_unknown_names():
    assert {"start-run-stop", "crank"} <= set(list_scenarios("aero-diesel"))
    assert find_scenario("start-run-stop").name == "start-run-stop.toml"
    with pytest.raises(UnknownNameError, match="start-run-stop"):
        find_scenario("no-such-scenario", "aero-diesel")


def test_cli_scenario_json_trace_and_plot(tmp_path, capsys):
    out, plot = tmp_path / "trace.csv", tmp_path / "plot.png"
    args = ["plant", "simulate", "--model", "aero-diesel", "--scenario", "start-run-stop"]
    rc = main([*args, "--json", "--out", str(out), "--plot", str(plot)])
    assert rc == 0
    payload = json.loads(capsys.readouterr().out)
    assert payload["passed"] is True and payload["model"] == "aero-diesel"
    checks = {c["name"]: c for c in payload["checks"]}
    assert checks["speed above 150 rpm"]["value"] == pytest.approx(0.69, abs=0.02)
    assert checks["governed speed"]["value"] == pytest.approx(2200.0, abs=10.0)
    assert len(pd.read_csv(out)) == 1801
    assert plot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_cli_scenario_failed_check_exits_3_and_bad_input_exits_2(tmp_path, capsys):
    bad = tmp_path / "strict.toml"
    bad.write_text(
        BASE + '\n[[check]]\nsignal = "speed_rpm"\nkind = "max"\nwindow_s = [1.5, 2]\nmax = 10\n'
    )
    assert main(["plant", "simulate", "--scenario", str(bad)]) == 3
    text = capsys.readouterr().out
    assert "FAIL" in text and "0/1 checks passed" in text
    order = tmp_path / "order.toml"
    order.write_text(textwrap.dedent(BASE) + "\n[[setpoint]]\nt_s = 0.1\nengine_on = 0\n")
    assert main(["plant", "simulate", "--scenario", str(order)]) == 2
    err = capsys.readouterr().err
    assert "order.toml" in err and "line" in err and "must not decrease" in err
    assert main(["plant", "simulate", "--model", "no-such", "--scenario", "crank"]) == 2
    assert "aero-diesel" in capsys.readouterr().err
    assert main(["plant", "simulate", "--plot", str(tmp_path / "x.png")]) == 2


def test_a_run_does_not_depend_on_the_last_reset(aero):
    aero.reset(engine_running=1)
    res = run_scenario(loads(BASE), aero)
    assert res.trace["speed_rpm"].iloc[0] == 0.0  # engine_running back to its start value
