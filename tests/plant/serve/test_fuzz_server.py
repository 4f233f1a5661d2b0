"""Raw-bytes fuzz of the server: no exception escapes, nothing rejected changes any state."""

from __future__ import annotations

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from plant.errors import FrameError
from plant.link import protocol as P
from plant.link.server import PlantServer, ServerConfig
from plant.link.transport import InprocServerTransport
from tests.plant.serve.fakeplant import FakePlant

pytestmark = pytest.mark.timeout(120)


def _server():
    plant = FakePlant()
    t = InprocServerTransport()
    srv = PlantServer(plant, [t], ServerConfig(clock="lockstep"))
    srv._open()  # transports only; the test drives the runner's idle step itself
    t._deliver(P.encode(P.Hello(b"fuzzfuzz"), 1), 1)
    t._clients[1] = _Sink()
    srv._idle(0.0)
    t._deliver(P.encode(P.Arm(), 2), 1)
    srv._idle(0.0)
    return srv, plant, t


class _Sink:
    """Stands in for a client: collects what the server sends."""

    closed = False

    def __init__(self):
        import queue

        self._inbox = queue.Queue()


def _snapshot(srv, plant):
    return (
        srv.state,
        srv.revision,
        srv.steps,
        len(plant.calls),
        dict(plant.inputs),
        dict(plant.overrides),
        plant.safe,
        srv.watchdog.last_feed,
    )


frames = st.binary(max_size=400) | st.builds(
    lambda mid, payload, counter: P.encode_frame(mid, payload, counter),
    st.sampled_from(list(P.MsgId)),
    st.binary(max_size=300),
    st.integers(0, 2**32 - 1),
)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(batch=st.lists(frames, min_size=1, max_size=20))
def test_rejected_frames_change_nothing(batch):
    srv, plant, t = _server()
    try:
        before = _snapshot(srv, plant)
        fed = 0
        for data in batch:
            try:
                P.decode(data)
            except FrameError:
                pass
            else:
                continue  # a well-formed command is not garbage
            t._deliver(data, 1)
            fed += 1
        srv._idle(0.0)
        assert _snapshot(srv, plant) == before
        rejected = sum(v for k, v in t.stats().items() if k.startswith("rejected."))
        assert rejected == fed
    finally:
        srv._close_transports()
