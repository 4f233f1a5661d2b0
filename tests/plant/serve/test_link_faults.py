"""Loss, duplication and reordering of the stream, injected by a UDP proxy, are classified."""

from __future__ import annotations

import select
import socket
import struct
import threading
import time

import pytest

from plant.link.client import PlantClient
from tests.plant.serve.conftest import served

pytestmark = [pytest.mark.network, pytest.mark.timeout(60)]


class FaultProxy:
    """Forwards client <-> server; corrupts the server->client stream by counter position."""

    def __init__(self, server: tuple[str, int]) -> None:
        self.front = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.front.bind(("127.0.0.1", 0))
        self.back = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.back.connect(server)
        self.client = None
        self.stop = threading.Event()
        self.frozen = threading.Event()  # drop everything from now on, count nothing
        self.dropped = self.duplicated = self.swapped = self.stream = 0
        #: drops after the last frame the client got: it cannot know of them (a loss is
        #: seen when a later frame arrives), so they are not in its lost count
        self.trailing_dropped = 0
        self._held = None
        self.thread = threading.Thread(target=self._run, name="fault-proxy")

    @property
    def address(self) -> str:
        return f"udp://127.0.0.1:{self.front.getsockname()[1]}"

    def _to_client(self, data: bytes) -> None:  # a stream frame
        self.front.sendto(data, self.client)
        self.trailing_dropped = 0

    def _stream(self, data: bytes) -> None:
        i = struct.unpack_from("!I", data, 4)[0]  # the frame counter
        self.stream += 1
        if self._held is not None:  # second of a swapped pair: send it, then the held one
            self._to_client(data)
            self._to_client(self._held)
            self._held = None
            self.swapped += 1
            return
        if i % 10 == 3:
            self.dropped += 1
            self.trailing_dropped += 1
        elif i % 10 == 6:
            self._to_client(data)
            self._to_client(data)
            self.duplicated += 1
        elif i % 20 == 8:
            self._held = data
        else:
            self._to_client(data)

    def _run(self) -> None:
        while not self.stop.is_set():
            r, _, _ = select.select([self.front, self.back], [], [], 0.05)
            for s in r:
                data, addr = s.recvfrom(9000)
                if self.frozen.is_set():
                    continue
                if s is self.front:
                    self.client = addr
                    self.back.send(data)
                elif data[:2] == b"\x02\x02":
                    self._stream(data)
                else:  # a reply: carries no stream counter
                    self.front.sendto(data, self.client)

    def __enter__(self) -> FaultProxy:
        self.thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop.set()
        self.thread.join()
        self.front.close()
        self.back.close()


def test_loss_duplication_reordering_classified(no_thread_leak):
    with served("fast") as (_srv, _plant, addr):
        host, port = addr.removeprefix("udp://").rsplit(":", 1)
        with FaultProxy((host, int(port))) as proxy, PlantClient.connect(proxy.address) as c:
            c.arm()
            time.sleep(0.8)
            proxy.frozen.set()
            time.sleep(0.2)  # everything forwarded so far has reached the client
            stats = c.stats()
    seq = stats["stream_sequence"]
    assert proxy.stream > 300 and proxy.dropped > 20 and proxy.swapped > 10
    # a swapped pair: the later frame arrives first (one lost), then the earlier one
    # (wrong sequence, rejected)
    assert seq["repeated"] == proxy.duplicated
    assert seq["wrong_sequence"] == proxy.swapped
    assert stats["stream_lost"] == proxy.dropped + proxy.swapped - proxy.trailing_dropped
    assert stats["rejected.repeated"] == proxy.duplicated
    assert stats["rejected.wrong_sequence"] == proxy.swapped
    accepted = seq["ok"] + seq["lost_some"] + seq["initial"]
    held = 1 if proxy._held is not None else 0  # a pair cut by the end of the run
    assert accepted == proxy.stream - proxy.dropped - proxy.swapped - held
