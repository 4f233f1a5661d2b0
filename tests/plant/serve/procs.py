"""Helpers of the cross-process tests: server subprocesses that always get cleaned up."""

from __future__ import annotations

import contextlib
import os
import selectors
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

ROOT = Path(__file__).resolve().parents[3]


def _env() -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    return env


def read_line(proc: subprocess.Popen, prefix: str, timeout_s: float) -> str:
    """Read stdout lines until one starts with ``prefix`` (or fail after ``timeout_s``)."""
    sel = selectors.DefaultSelector()
    sel.register(proc.stdout, selectors.EVENT_READ)
    end = time.monotonic() + timeout_s
    try:
        while time.monotonic() < end:
            if not sel.select(timeout=max(0.0, end - time.monotonic())):
                continue
            line = proc.stdout.readline()
            if not line:
                raise RuntimeError(
                    f"process exited (rc={proc.poll()}): "
                    f"{proc.stderr.read() if proc.stderr else ''}"
                )
            if line.startswith(prefix):
                return line.strip()
    finally:
        sel.close()
    raise TimeoutError(f"no {prefix!r} line within {timeout_s} s")


def stop(proc: subprocess.Popen, sig: int = signal.SIGTERM, timeout_s: float = 10.0) -> int:
    """Signal ``proc`` and wait; SIGKILL if it does not exit in time."""
    if proc.poll() is None:
        with contextlib.suppress(ProcessLookupError):
            proc.send_signal(signal.SIGCONT)
            proc.send_signal(sig)
        try:
            proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)
    return proc.returncode


@contextlib.contextmanager
def serve(*args: str, ready_s: float = 180.0) -> Iterator[tuple[str, subprocess.Popen]]:
    """``python -m calibrate plant serve --udp 127.0.0.1:0 ARGS``; yields (address, process)."""
    cmd = [sys.executable, "-m", "calibrate", "plant", "serve", "--udp", "127.0.0.1:0", *args]
    proc = subprocess.Popen(
        cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=_env(), cwd=ROOT
    )
    try:
        line = read_line(proc, "listening udp://", ready_s)
        yield line.split()[1], proc
    finally:
        stop(proc)
        for f in (proc.stdout, proc.stderr):
            if f is not None:
                f.close()


@contextlib.contextmanager
def python(module: str, *args: str) -> Iterator[subprocess.Popen]:
    """``python -m MODULE ARGS`` with stdout piped; killed on exit."""
    proc = subprocess.Popen(
        [sys.executable, "-m", module, *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=_env(),
        cwd=ROOT,
    )
    try:
        yield proc
    finally:
        stop(proc, signal.SIGKILL)
        for f in (proc.stdout, proc.stderr):
            if f is not None:
                f.close()
