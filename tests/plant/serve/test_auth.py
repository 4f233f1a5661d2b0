"""HMAC-SHA256 command authentication: keys, MAC check, replay refusal."""

from __future__ import annotations

import pytest

from plant.errors import ConfigError, FrameError
from plant.link import protocol as P
from plant.link.auth import Signer, Verifier, load_key

pytestmark = pytest.mark.timeout(120)

KEY = b"k" * 32


def test_load_key_formats(tmp_path):
    (tmp_path / "hex").write_text("00112233445566778899aabbccddeeff\n")
    assert load_key(tmp_path / "hex") == bytes.fromhex("00112233445566778899aabbccddeeff")
    (tmp_path / "raw").write_bytes(bytes(range(200, 232)))
    assert load_key(tmp_path / "raw") == bytes(range(200, 232))
    (tmp_path / "short").write_text("abcd")
    with pytest.raises(ConfigError, match="at least 16"):
        load_key(tmp_path / "short")
    with pytest.raises(ConfigError, match="does not exist"):
        load_key(tmp_path / "missing")


def _signed(counter, key=KEY, session=None, msg=None, v=None):
    session = session or v.new_session()
    return P.decode_frame(P.encode(msg or P.Arm(), counter, signer=Signer(key, session)))


def test_valid_then_replay_refused():
    v = Verifier(KEY)
    s = v.new_session()
    f1 = _signed(10, session=s, v=v)
    v.verify(f1)
    with pytest.raises(FrameError) as ei:
        v.verify(f1)
    assert ei.value.reason == "replay"
    with pytest.raises(FrameError, match="not newer"):
        v.verify(_signed(9, session=s, v=v))
    v.verify(_signed(11, session=s, v=v))


@pytest.mark.parametrize("tamper", ["key", "payload", "counter", "session", "unsigned"])
def test_bad_mac_refused(tamper):
    v = Verifier(KEY)
    s = v.new_session()
    if tamper == "key":
        f = _signed(1, key=b"x" * 32, session=s, v=v)
    elif tamper == "unsigned":
        f = P.decode_frame(P.encode(P.Arm(), 1))
    else:
        f = _signed(1, session=s, v=v, msg=P.SetPoint(pedal_pct=1.0))
        if tamper == "payload":
            f = P.Frame(f.data_id, f.flags, f.counter, f.payload[:-1] + b"\x01", f.session, f.mac)
        elif tamper == "counter":
            f = P.Frame(f.data_id, f.flags, f.counter + 1, f.payload, f.session, f.mac)
        else:
            f = P.Frame(f.data_id, f.flags, f.counter, f.payload, v.new_session(), f.mac)
    with pytest.raises(FrameError) as ei:
        v.verify(f)
    assert ei.value.reason == "auth"


def test_unknown_session_after_restart():
    old = Verifier(KEY)
    f = _signed(1, v=old)
    with pytest.raises(FrameError, match="unknown session"):
        Verifier(KEY).verify(f)
