"""``calibrate plant simulate --model turbojet | gt-2shaft --scenario``: output, exit codes."""

from __future__ import annotations

import json

import pytest

from calibrate.cli import main


def test_turbojet_pla_step_prints_checkpoints_and_plots(capsys, tmp_path):
    png = tmp_path / "tj.png"
    rc = main(
        ["plant", "simulate", "--model", "turbojet", "--scenario", "pla-step", "--plot", str(png)]
    )
    out = capsys.readouterr().out
    assert rc == 0, out
    assert "time to n 0.95" in out and "all checkpoints met" in out
    assert png.stat().st_size > 10_000


def test_gas_turbine_sweep_json(capsys):
    rc = main(
        [
            "plant",
            "simulate",
            "--model",
            "gt-2shaft",
            "--scenario",
            "load-steps",
            "--sampling-ms",
            "53,102",
            "--json",
        ]
    )
    payload = json.loads(capsys.readouterr().out)
    assert rc == 0 and payload["ok"]
    assert [r["label"] for r in payload["runs"]] == ["mil 53 ms", "mil 102 ms"]
    a, b = (r["figures"]["af_step1_pct"] for r in payload["runs"])
    assert b > a
    assert payload["sweep_checks"] and all(c["ok"] for c in payload["sweep_checks"])


@pytest.mark.parametrize(
    ("argv", "needle"),
    [
        (["--model", "turbojet", "--scenario", "barrel-roll"], "--scenario"),
        (["--model", "gt-2shaft", "--sampling-ms", "53,abc"], "--sampling-ms"),
        (["--model", "gt-2shaft", "--sampling-ms", "2"], "5 .. 500"),
        (["--model", "turbojet", "--plot", "x.pdf"], "--plot"),
    ],
)
def test_bad_input_exits_2(capsys, argv, needle):
    assert main(["plant", "simulate", *argv]) == 2
    assert needle in capsys.readouterr().err
