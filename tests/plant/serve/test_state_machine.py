"""Stateful property test: the server's state machine against a model of PROTOCOL.md."""

from __future__ import annotations

import pytest
from hypothesis import settings
from hypothesis import strategies as st
from hypothesis.stateful import RuleBasedStateMachine, invariant, rule

from plant.errors import RemoteError
from plant.link import protocol as P
from plant.link.client import PlantClient
from tests.plant.serve.fakeplant import FakePlant

pytestmark = pytest.mark.timeout(120)


class ServerModel(RuleBasedStateMachine):
    """Random command sequences on a lockstep in-process server (300 ms watchdog)."""

    def __init__(self) -> None:
        super().__init__()
        self.plant = FakePlant()
        self.c = PlantClient.connect(
            "inproc", plant=self.plant, clock="lockstep", auto_heartbeat=False
        )
        self.state = "disarmed"
        self.revision = 0

    def teardown(self) -> None:
        self.c.close()

    def _expect(self, fn, code):
        if code is None:
            return fn()
        with pytest.raises(RemoteError) as ei:
            fn()
        assert ei.value.code == code
        return None

    @rule()
    def arm(self):
        self._expect(self.c.arm, P.Code.TRIPPED if self.state == "tripped" else None)
        if self.state != "tripped":
            self.state = "armed"

    @rule()
    def disarm(self):
        self.c.disarm()
        if self.state == "armed":
            self.state = "disarmed"

    @rule(simulation=st.booleans())
    def reset(self, simulation):
        self._expect(
            lambda: self.c.reset(simulation=simulation),
            P.Code.BAD_REQUEST if self.state == "armed" else None,
        )
        if self.state != "armed":
            self.state = "disarmed"

    @rule(torque=st.floats(0, 300))
    def set(self, torque):
        code = {"armed": None, "disarmed": P.Code.NOT_ARMED, "tripped": P.Code.TRIPPED}
        r = self._expect(lambda: self.c.set(torque_demand_nm=torque), code[self.state])
        if r is not None:
            self.revision += 1
            assert r["revision"] == self.revision

    @rule()
    def heartbeat(self):
        self.c.heartbeat()

    @rule(n=st.integers(1, 400))
    def raw_step(self, n):  # one step command (the client would split long ones)
        reply = self.c.transport.request(P.Step(n), 5.0)
        assert reply.ok
        if self.state == "armed" and n > 300:  # fed at the start, expires after 300 ms
            self.state = "tripped"
        assert reply.measurement.state.name.lower() == self.state

    @invariant()
    def matches(self):
        st_ = self.c.status()
        assert st_["state"] == self.state
        if self.state == "armed":
            assert not st_["safe"]
        elif self.state == "tripped":
            assert st_["safe"]
        assert st_["revision"] == self.revision


ServerModel.TestCase.settings = settings(max_examples=25, stateful_step_count=25, deadline=None)
test_state_machine = ServerModel.TestCase
