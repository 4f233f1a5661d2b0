"""``python -m plant serve``: the plant's own entry point, same arguments as
``calibrate plant serve``."""

from __future__ import annotations

import json
import subprocess
import sys

ARGS = ("--duration-s", "0.5", "--json")


def _opts(parser) -> set[str]:
    return {o for a in parser._actions for o in a.option_strings}


def test_same_arguments_as_calibrate_plant_serve():
    from calibrate.cli import build_parser as calibrate_parser
    from plant.__main__ import build_parser as plant_parser

    def serve_parser(parser, *path):
        for name in path:
            sub = next(a for a in parser._actions if a.__class__.__name__ == "_SubParsersAction")
            parser = sub.choices[name]
        return parser

    ours = serve_parser(plant_parser(), "serve")
    theirs = serve_parser(calibrate_parser(), "plant", "serve")
    assert _opts(ours) == _opts(theirs)
    assert "--model" in _opts(ours) and "--json" in _opts(ours)


def test_python_m_plant_serve_runs_and_stops_by_itself():
    out = subprocess.run(
        [sys.executable, "-m", "plant", "serve", "--udp", "127.0.0.1:0", "--clock", "fast", *ARGS],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 0, out.stderr
    lines = out.stdout.strip().splitlines()
    assert lines[0].startswith("listening udp://127.0.0.1:")
    stats = json.loads(lines[-1])["statistics"]
    assert stats["steps"] > 0 and stats["pacing"]["mode"] == "fast"


def test_bad_input_exits_2_naming_it():
    out = subprocess.run(
        [sys.executable, "-m", "plant", "serve", "--udp", "127.0.0.1:0", "--watchdog-ms", "1"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 2
    assert "watchdog" in out.stderr and "100..5000" in out.stderr
