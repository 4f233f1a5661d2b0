"""Fuzz the CAN receivers with raw frames: no exception but FrameError escapes, bad frames
change nothing, and well-formed random commands decode to protocol messages."""

from __future__ import annotations

import can as pycan
from hypothesis import given, settings
from hypothesis import strategies as st

from plant.errors import FrameError
from plant.link import can as codec
from plant.link import protocol as P
from plant.link.transport import Inbound
from plant.link.transport_can import CanClientTransport, CanServerTransport

IDS = [m.frame_id for m in codec.layout()]


def _msg(fid: int, data: bytes, extended: bool = False) -> pycan.Message:
    return pycan.Message(arbitration_id=fid, data=data, is_extended_id=extended, dlc=len(data))


@st.composite
def frames(draw):
    fid = draw(st.one_of(st.sampled_from(IDS), st.integers(0, 0x7FF)))
    if draw(st.booleans()):  # a frame with a valid CRC and counter: exercises the decoders
        body = bytearray(draw(st.binary(min_size=7, max_size=7)))
        body[0] = (body[0] & 0xF0) | draw(st.integers(0, 14))
        data = bytes([codec.e2e_crc(fid, bytes(body))]) + bytes(body)
    else:
        data = draw(st.binary(min_size=0, max_size=8))
    return fid, data, draw(st.booleans()) and draw(st.booleans())


@settings(max_examples=150, deadline=None)
@given(st.lists(frames(), min_size=1, max_size=20))
def test_server_decoder_never_raises_anything_but_frame_errors(batch):
    t = CanServerTransport("virtual", "fuzz-unused")  # not started: replies count tx_error
    for fid, data, ext in batch:
        staged_before = dict(t._staged)
        try:
            out = t._decode_internal(_msg(fid, data, ext), None)
        except FrameError as exc:
            assert exc.reason
            if exc.reason in ("dlc", "crc", "counter", "unknown_id"):
                assert t._staged == staged_before  # a frame failing a check changes nothing
            continue
        assert out is None or isinstance(out, Inbound)
        if out is not None:
            assert isinstance(out.message, P.COMMANDS)


@settings(max_examples=100, deadline=None)
@given(st.lists(frames(), min_size=1, max_size=30))
def test_client_decoder_never_raises_anything_but_frame_errors(batch):
    t = CanClientTransport("virtual", "fuzz-unused")
    for fid, data, ext in batch:
        try:
            out = t._decode_internal(_msg(fid, data, ext))
        except FrameError as exc:
            assert exc.reason
            continue
        assert out is None or isinstance(out, P.Reply | P.Measurement)
