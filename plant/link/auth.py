"""Command authentication: HMAC-SHA256 over (session, counter, data id, payload).

The server creates a random 8-byte session for every HELLO and keeps, per session, the last
accepted counter; a command is accepted only if its MAC matches (``hmac.compare_digest``, constant
time) and its counter is newer than the last one (replays and reordered old frames refused).
A server restart makes every old session unknown, so frames recorded earlier cannot be replayed.

Keys are files holding at least 16 bytes (raw, or hex / base64 text on one line).
"""

from __future__ import annotations

import base64
import binascii
import hashlib
import hmac
import logging
import os
from collections import OrderedDict
from pathlib import Path

from plant.errors import ConfigError, FrameError
from plant.link.protocol import MAC_SIZE, SESSION_SIZE, Frame, mac_input

log = logging.getLogger(__name__)
MIN_KEY_BYTES = 16


def load_key(path: str | Path) -> bytes:
    """Read a key file (raw bytes, or one line of hex or base64 text).

    Raises
    ------
    ConfigError
        When the file is missing or the key is shorter than 16 bytes.
    """
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"key file {str(p)!r} does not exist", key="key")
    raw = p.read_bytes()
    text = raw.strip()
    key = raw
    try:
        s = text.decode("ascii")
        try:
            key = bytes.fromhex(s)
        except ValueError:
            try:
                key = base64.b64decode(s, validate=True)
            except (binascii.Error, ValueError):
                key = text
    except UnicodeDecodeError:
        key = raw
    if len(key) < MIN_KEY_BYTES:
        raise ConfigError(
            f"key file {str(p)!r}: key has {len(key)} bytes, at least {MIN_KEY_BYTES} needed",
            key="key",
        )
    return key


def compute_mac(key: bytes, session: bytes, counter: int, data_id: int, payload: bytes) -> bytes:
    """HMAC-SHA256 of :func:`plant.link.protocol.mac_input`."""
    return hmac.new(key, mac_input(session, counter, data_id, payload), hashlib.sha256).digest()


class Signer:
    """Client side: signs frames for one session (pass as ``signer`` to ``protocol.encode``).

    Parameters
    ----------
    key : bytes
        Shared key.
    session : bytes
        The 8-byte session the server returned in its HELLO reply.
    """

    def __init__(self, key: bytes, session: bytes) -> None:
        if len(session) != SESSION_SIZE:
            raise ConfigError(f"session must be {SESSION_SIZE} bytes", key="session")
        self._key = bytes(key)
        self.session = bytes(session)

    def __call__(self, counter: int, data_id: int, payload: bytes) -> tuple[bytes, bytes]:
        return self.session, compute_mac(self._key, self.session, counter, data_id, payload)


class Verifier:
    """Server side: sessions, MAC check and replay refusal.

    Parameters
    ----------
    key : bytes
        Shared key.
    max_sessions : int
        Sessions kept (oldest forgotten first).
    """

    def __init__(self, key: bytes, *, max_sessions: int = 64) -> None:
        self._key = bytes(key)
        self._sessions: OrderedDict[bytes, int | None] = OrderedDict()
        self.max_sessions = max_sessions

    def new_session(self) -> bytes:
        """Create a session (random, 8 bytes) and return it."""
        s = os.urandom(SESSION_SIZE)
        self._sessions[s] = None
        while len(self._sessions) > self.max_sessions:
            self._sessions.popitem(last=False)
        return s

    def verify(self, frame: Frame) -> None:
        """Accept ``frame`` or raise; on success the session's counter moves forward.

        Raises
        ------
        FrameError
            ``auth`` (no MAC, unknown session, bad MAC) or ``replay`` (counter not newer).
        """
        if frame.mac is None or frame.session is None or len(frame.mac) != MAC_SIZE:
            raise FrameError("auth", "command is not authenticated")
        if frame.session not in self._sessions:
            raise FrameError("auth", "unknown session")
        expected = compute_mac(
            self._key, frame.session, frame.counter, int(frame.data_id), frame.payload
        )
        if not hmac.compare_digest(expected, frame.mac):
            raise FrameError("auth", "bad MAC")
        last = self._sessions[frame.session]
        if last is not None and not 0 < ((frame.counter - last) & 0xFFFFFFFF) < (1 << 31):
            raise FrameError("replay", f"counter {frame.counter} is not newer than {last}")
        self._sessions[frame.session] = frame.counter
        self._sessions.move_to_end(frame.session)
