"""Shared test fixtures: leak checks for threads and sockets."""

from __future__ import annotations

import os

# Many small matrix products (DoE exchange, GP fits) run 5-15x slower with threaded BLAS on a
# busy 2-core machine; the suite runs single-threaded BLAS unless told otherwise.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import threading  # noqa: E402
import time  # noqa: E402

import pytest  # noqa: E402


@pytest.fixture
def no_thread_leak():
    """Fail a test that leaves threads running after it ends."""
    before = set(threading.enumerate())
    yield
    # owners join their threads with 5 s timeouts; on a loaded 2-core machine a thread can
    # need a few seconds to see its stop event, so allow more than that before failing
    deadline = time.monotonic() + 10.0
    while time.monotonic() < deadline:
        leaked = [t for t in threading.enumerate() if t not in before and t.is_alive()]
        if not leaked:
            return
        time.sleep(0.05)
    pytest.fail(f"test leaked threads: {[t.name for t in leaked]}")
