"""Fixtures of the calibrate tests: one end-to-end ``calibrate run`` of the small campaign.

``small_run`` runs the shipped small campaign (2 operating points x 12 points, embedded plant
over UDP) ONCE per test session, as the user would: ``calibrate run small.toml -o DIR --json``
in a subprocess. It does so in two invocations of the same command, the first one interrupted
after a few points with ``--limit-points`` and the second one resuming it, so the fixture also
exercises the resume path; tests get the run directory and both parsed ``--json`` summaries.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any, NamedTuple

import pytest

#: Points measured by the first, interrupted invocation.
FIRST_POINTS = 10
#: Wall-clock bound of one invocation (the whole small run takes about a minute).
RUN_TIMEOUT_S = 540.0


class SmallRun(NamedTuple):
    """The output of the session's small campaign run."""

    directory: Path
    """The run directory (``-o DIR``)."""
    summary: dict[str, Any]
    """Parsed ``--json`` summary of the completing invocation."""
    interrupted: dict[str, Any]
    """Parsed ``--json`` summary of the first invocation (``--limit-points``)."""
    campaign: Path
    """The campaign file that was run."""
    first_points: int
    """Points measured by the first invocation."""


def small_campaign() -> Path:
    """Path of the shipped small example campaign."""
    from calibrate.campaign import example_path

    return example_path("small")


def run_cli(
    args: list[str], *, cwd: Path | None = None, timeout: float = RUN_TIMEOUT_S
) -> subprocess.CompletedProcess[str]:
    """Run ``python -m calibrate ARGS`` in a subprocess (text output, bounded in time)."""
    env = dict(os.environ)
    env.setdefault("PYTHONUNBUFFERED", "1")
    return subprocess.run(
        [sys.executable, "-m", "calibrate", *args],
        cwd=cwd,
        env=env,
        capture_output=True,
        text=True,
        timeout=timeout,
        check=False,
    )


def run_json(args: list[str], *, cwd: Path | None = None) -> dict[str, Any]:
    """Run a ``calibrate`` command with ``--json``; fail the test unless it exits 0."""
    proc = run_cli([*args, "--json"], cwd=cwd)
    if proc.returncode != 0:
        pytest.fail(f"calibrate {' '.join(args)} exited {proc.returncode}:\n{proc.stderr[-4000:]}")
    lines = proc.stdout.strip().splitlines()
    if not lines:
        pytest.fail(f"calibrate {' '.join(args)} printed no JSON; stderr:\n{proc.stderr[-2000:]}")
    return json.loads(lines[-1])


@pytest.fixture(scope="session")
def small_run(tmp_path_factory: pytest.TempPathFactory) -> SmallRun:
    """Run ``calibrate run small.toml -o DIR`` once per session (interrupted, then resumed)."""
    campaign = small_campaign()
    base = tmp_path_factory.mktemp("small_run")
    out = base / "run"
    argv = ["run", str(campaign), "-o", str(out)]
    first = run_json([*argv, "--limit-points", str(FIRST_POINTS)], cwd=base)
    summary = run_json(argv, cwd=base)
    return SmallRun(out, summary, first, campaign, FIRST_POINTS)


@pytest.fixture(scope="session")
def calibrate_cli():
    """``calibrate_cli(args, cwd=None)``: run ``python -m calibrate ARGS`` in a subprocess."""
    return run_cli


@pytest.fixture(scope="session")
def calibrate_json():
    """``calibrate_json(args, cwd=None)``: run a command with ``--json``, return its object."""
    return run_json
