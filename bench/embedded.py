"""The ``embedded`` plant: a ``python -m plant serve`` subprocess on a free loopback port.

The default plant address of a campaign is ``embedded``: the bench starts the plant server as
a child process (``python -m plant serve --udp 127.0.0.1:0 --clock fast ...``),
reads the ``listening udp://127.0.0.1:PORT`` line it prints when ready, talks to it over the
real UDP link, and stops it at the end (SIGINT, then SIGTERM, then SIGKILL, each bounded).
If the bench itself is killed, the server's watchdog puts the plant in its safe state and
on Linux the server is also sent SIGTERM by the kernel when the bench process dies
(``PR_SET_PDEATHSIG``), so even a SIGKILLed bench leaves no plant behind;
:class:`EmbeddedPlant` is a context manager so normal exits and errors always stop it.
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import logging
import os
import re
import selectors
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import IO

from plant.errors import ConfigError, PlantError

log = logging.getLogger(__name__)

_LISTEN = re.compile(r"listening (udp://[0-9.]+:\d+)")
_LISTEN_CAN = re.compile(r"listening (can://\S+)")
_LISTEN_XCP = re.compile(r"listening xcp://(\S+)")


def _die_with_parent(parent_pid: int) -> Callable[[], None] | None:
    """``preexec_fn`` that makes the server get SIGTERM when the bench process dies (even
    by SIGKILL), so a killed bench never leaves a free-running plant behind (Linux
    ``prctl(PR_SET_PDEATHSIG)``; elsewhere None)."""
    if not sys.platform.startswith("linux"):
        return None
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
    except OSError:
        return None

    def preexec() -> None:  # runs in the child between fork and exec
        libc.prctl(1, signal.SIGTERM, 0, 0, 0)  # PR_SET_PDEATHSIG
        if os.getppid() != parent_pid:  # the parent died before prctl took effect
            os._exit(1)

    return preexec


class EmbeddedPlant:
    """Start and stop a plant server subprocess.

    Parameters
    ----------
    model : str
        Plant model preset.
    clock : {"fast", "realtime", "lockstep"}
        Clock of the server.
    seed : int
        Noise seed of the plant.
    max_speedup : float
        Fast clock: cap on the speed-up over real time (0 = uncapped).
    stream_hz : float
        Stream rate in sim time.
    watchdog_ms : float
        Watchdog timeout (sim time in the fast clock).
    cal : str, optional
        ECU calibration file for the server.
    can : str, optional
        Also serve on this CAN ``INTERFACE/CHANNEL`` (e.g. ``udp_multicast/ff11::1:2``).
    xcp : str, optional
        Also serve the ECU's XCP on Ethernet at this ``HOST:PORT`` (port 0: a free one).
    extra_args : sequence of str
        More ``python -m plant serve`` arguments.
    start_timeout_s : float
        How long to wait for the ``listening`` line.

    Attributes
    ----------
    address : str
        ``udp://127.0.0.1:PORT`` once started.
    xcp_address : str
        ``HOST:PORT`` of the XCP slave once started (with ``xcp``).
    """

    def __init__(
        self,
        *,
        model: str = "pc-2.0",
        clock: str = "fast",
        seed: int = 0,
        max_speedup: float = 40.0,
        stream_hz: float = 50.0,
        watchdog_ms: float = 2000.0,
        cal: str | None = None,
        can: str | None = None,
        xcp: str | None = None,
        extra_args: Sequence[str] = (),
        start_timeout_s: float = 60.0,
    ) -> None:
        if clock not in ("fast", "realtime", "lockstep"):
            raise ConfigError(
                f"clock {clock!r} is not one of fast, realtime, lockstep", key="clock"
            )
        self.args = [
            sys.executable,
            "-m",
            "plant",
            "serve",
            "--udp",
            "127.0.0.1:0",
            "--clock",
            clock,
            "--model",
            model,
            "--seed",
            str(seed),
            "--stream-hz",
            f"{stream_hz:g}",
            "--watchdog-ms",
            f"{watchdog_ms:g}",
        ]
        if clock == "fast":
            self.args += ["--max-speedup", f"{max_speedup:g}"]
        if cal:
            self.args += ["--cal", str(cal)]
        if can:
            self.args += ["--can", can]
        if xcp:
            self.args += ["--xcp", xcp]
        self.can = can
        self.xcp = xcp
        self.xcp_address: str | None = None
        #: ``can://INTERFACE/CHANNEL`` when also served on CAN
        self.can_address: str | None = None
        self.args += list(extra_args)
        self.clock = clock
        self.start_timeout_s = float(start_timeout_s)
        self.proc: subprocess.Popen[bytes] | None = None
        self.address: str | None = None
        self._stderr: IO[str] | None = None
        self.output = ""

    def start(self) -> str:
        """Start the server; returns its address.

        Raises
        ------
        PlantError
            If it exits or does not report its port within ``start_timeout_s``; the message
            includes the end of its error output.
        """
        # closed in stop(); a file (not a pipe) so a chatty server can never block on it
        self._stderr = tempfile.TemporaryFile(  # noqa: SIM115
            mode="w+", prefix="plant-serve-", suffix=".log"
        )
        env = dict(os.environ)
        env.setdefault("PYTHONUNBUFFERED", "1")
        log.info("starting embedded plant: %s", " ".join(self.args))
        self.proc = subprocess.Popen(
            self.args,
            stdout=subprocess.PIPE,
            stderr=self._stderr,
            stdin=subprocess.DEVNULL,
            env=env,
            cwd=str(Path.cwd()),
            preexec_fn=_die_with_parent(os.getpid()),
        )
        if self.proc.stdout is None:  # pragma: no cover - stdout=PIPE was given
            raise PlantError("embedded plant has no stdout pipe")
        fd = self.proc.stdout.fileno()
        sel = selectors.DefaultSelector()
        sel.register(fd, selectors.EVENT_READ)
        deadline = time.monotonic() + self.start_timeout_s
        buf = b""
        lines: list[str] = []
        try:
            while True:
                left = deadline - time.monotonic()
                if left <= 0:
                    self.stop()
                    raise PlantError(
                        f"embedded plant did not report its port within "
                        f"{self.start_timeout_s:g} s{self._tail()}"
                    )
                if not sel.select(timeout=min(left, 0.5)):
                    if self.proc.poll() is not None:
                        break
                    continue
                chunk = os.read(fd, 4096)  # raw reads: no buffered line hiding from select
                if not chunk:
                    break
                buf += chunk
                *complete, buf = buf.split(b"\n")
                for raw in complete:
                    line = raw.decode(errors="replace")
                    lines.append(line + "\n")
                    mx = _LISTEN_XCP.search(line)
                    if mx:
                        self.xcp_address = mx.group(1)
                    mc = _LISTEN_CAN.search(line)
                    if mc:
                        self.can_address = mc.group(1)
                    m = _LISTEN.search(line)
                    if m:
                        self.address = m.group(1)
                if (
                    self.address
                    and (not self.can or self.can_address)
                    and (not self.xcp or self.xcp_address)
                ):
                    log.info("embedded plant listening on %s (pid %d)", self.address, self.proc.pid)
                    return self.address
        finally:
            sel.close()
        rc = self.proc.wait(timeout=5)
        self.output = "".join(lines)
        raise PlantError(f"embedded plant exited with code {rc} before listening{self._tail()}")

    def _tail(self, n: int = 800) -> str:
        if self._stderr is None:
            return ""
        try:
            self._stderr.flush()
            self._stderr.seek(0)
            text = self._stderr.read()
        except (OSError, ValueError):
            return ""
        text = text.strip()
        return f": {text[-n:]}" if text else ""

    @property
    def running(self) -> bool:
        """True while the subprocess runs."""
        return self.proc is not None and self.proc.poll() is None

    def stop(self, timeout_s: float = 10.0) -> int | None:
        """Stop the server (SIGINT, then SIGTERM, then SIGKILL); returns its exit code."""
        proc, self.proc = self.proc, None
        if proc is None:
            return None
        rc: int | None = proc.poll()
        if rc is None:
            for sig, wait in (
                (signal.SIGINT, timeout_s),
                (signal.SIGTERM, 5.0),
                (signal.SIGKILL, 5.0),
            ):
                try:
                    proc.send_signal(sig)
                except ProcessLookupError:
                    break
                try:
                    rc = proc.wait(timeout=wait)
                    break
                except subprocess.TimeoutExpired:
                    log.warning("embedded plant did not stop on %s", signal.Signals(sig).name)
        if proc.stdout is not None:
            with contextlib.suppress(OSError, ValueError):
                self.output += proc.stdout.read().decode(errors="replace")
            proc.stdout.close()
        if self._stderr is not None:
            tail = self._tail(2000)
            if tail:
                log.debug("embedded plant stderr%s", tail)
            self._stderr.close()
            self._stderr = None
        log.info("embedded plant stopped (exit code %s)", rc)
        return rc

    def __enter__(self) -> EmbeddedPlant:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()
