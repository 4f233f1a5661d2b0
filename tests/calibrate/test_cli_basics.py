"""The CLI framework: help lists subcommands, exit codes follow the contract."""

from __future__ import annotations

import subprocess
import sys

from calibrate.cli import main


def test_help_lists_plant_group(capsys) -> None:
    try:
        main(["--help"])
    except SystemExit as exc:
        assert exc.code == 0
    out = capsys.readouterr().out
    assert "plant" in out


def test_unknown_subcommand_exits_2() -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "calibrate", "no-such-command"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 2
    assert "invalid choice" in proc.stderr
