"""The CLI framework: help lists subcommands, exit codes follow the contract."""

from __future__ import annotations

import subprocess
import sys

import pytest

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


def _broken(monkeypatch, module: str) -> None:
    import calibrate.cli as cli

    real = cli._import_command

    def fake(name: str):
        if name == module:
            raise ImportError(f"No module named 'missing_dependency_of_{module}'")
        return real(name)

    monkeypatch.setattr(cli, "_import_command", fake)


def test_a_broken_command_module_is_reported_for_that_command_only(
    monkeypatch, capsys, tmp_path
) -> None:
    from calibrate.campaign import example_path

    _broken(monkeypatch, "fit_cmd")
    # the broken command answers with its own failure, exit 1, no traceback
    assert main(["fit", "--store", str(tmp_path / "s.db")]) == 1
    err = capsys.readouterr().err
    assert err.startswith("calibrate fit: error: this command is unavailable")
    assert "missing_dependency_of_fit_cmd" in err and "Traceback" not in err
    # the other commands still work
    plan = tmp_path / "plan.csv"
    assert main(["plan", str(example_path("small")), "-o", str(plan)]) == 0
    assert plan.is_file()
    capsys.readouterr()
    # and --help lists the broken one as unavailable
    try:
        main(["--help"])
    except SystemExit as exc:
        assert exc.code == 0
    out = capsys.readouterr().out
    assert "unavailable: ImportError" in out and "optimise" in out


def test_a_module_with_two_commands_breaks_both_and_nothing_else(monkeypatch, capsys) -> None:
    _broken(monkeypatch, "run_cmd")
    for cmd in ("run", "demo"):
        assert main([cmd, "x"]) == 1
        assert f"calibrate {cmd}: error: this command is unavailable" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        main(["plan", "--help"])
    assert exc.value.code == 0
    assert "--augment" in capsys.readouterr().out


def test_import_error_in_a_real_interpreter_leaves_the_rest_working(tmp_path) -> None:
    """A real ImportError (the module blocked in sys.modules), in a fresh interpreter."""
    code = (
        "import sys; sys.modules['calibrate.cli.optimise_cmd'] = None\n"
        "from calibrate.cli import main\n"
        "rc1 = main(['optimise', '--store', 'x.db', 'c.toml'])\n"
        "rc2 = main(['plan', sys.argv[1], '--json'])\n"
        "sys.exit(10 * rc1 + rc2)\n"
    )
    from calibrate.campaign import example_path

    proc = subprocess.run(
        [sys.executable, "-c", code, str(example_path("small"))],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=tmp_path,
    )
    assert proc.returncode == 10, proc.stderr
    assert "calibrate optimise: error: this command is unavailable" in proc.stderr
    assert '"n_points"' in proc.stdout
