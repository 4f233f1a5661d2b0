"""Fixtures of the server tests: an in-thread server around the test-double plant."""

from __future__ import annotations

import contextlib
from collections.abc import Iterator

import pytest

from plant.link.server import PlantServer, ServerConfig
from plant.link.transport_udp import UdpServerTransport
from tests.plant.serve.fakeplant import FakePlant


@contextlib.contextmanager
def served(
    clock: str = "fast", *, key: bytes | None = None, plant=None, **cfg
) -> Iterator[tuple[PlantServer, FakePlant, str]]:
    """A PlantServer on a free loopback UDP port, run in a thread; stopped on exit."""
    plant = plant or FakePlant()
    t = UdpServerTransport("127.0.0.1", 0, key=key)
    srv = PlantServer(plant, [t], ServerConfig(clock=clock, **cfg))
    srv.start()
    try:
        yield srv, plant, t.address
    finally:
        srv.stop()


@pytest.fixture
def fast_server(no_thread_leak):
    with served("fast") as s:
        yield s


@pytest.fixture
def lockstep_server(no_thread_leak):
    with served("lockstep") as s:
        yield s
