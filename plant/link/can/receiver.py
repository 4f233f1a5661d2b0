"""The receiving side of the E2E protection: per-message counter sequence checks and counts."""

from __future__ import annotations

import logging
from collections import Counter
from typing import Any

from plant.errors import ConfigError, FrameError
from plant.link.can.codec import Frame, decode
from plant.link.can.e2e import check_frame
from plant.link.can.layout import COUNTER_MODULO, Sender, _by_id

log = logging.getLogger(__name__)

# ---------------------------------------------------------------------------------------
# Receiver: sequence checks and counts
# ---------------------------------------------------------------------------------------


class E2EReceiver:
    """Check frames from one sender and count results by reason.

    Parameters
    ----------
    sender : {"PLANT", "BENCH"}
        Accept only messages this node sends; frames of the other direction (for instance
        one's own frames echoed by the bus) are ignored and counted as ``other_direction``.
    max_delta : int
        Largest counter step accepted (1 accepts only consecutive frames; 2, the default,
        tolerates one lost frame, which is counted in ``lost``).

    Attributes
    ----------
    counts : collections.Counter
        ``ok``, ``initial``, ``resync``, ``lost`` (frames missing, from counter gaps),
        and the rejections ``unknown_id``, ``dlc``, ``crc``, ``counter``, ``repeated``,
        ``wrong_sequence``; ``other_direction`` for ignored frames.
    """

    REJECTIONS = ("unknown_id", "dlc", "crc", "counter", "repeated", "wrong_sequence")

    def __init__(self, sender: Sender, *, max_delta: int = 2, codec: Any = None) -> None:
        if not 1 <= max_delta <= COUNTER_MODULO - 1:
            raise ConfigError(
                f"max_delta must be 1..{COUNTER_MODULO - 1}, got {max_delta}", key="max_delta"
            )
        self.sender = sender
        self.max_delta = max_delta
        #: The database: ``message_by_id``, ``check_frame``, ``decode`` (default the car
        #: diesel's; a family plant's :class:`plant.link.can.family.FamilyCodec`).
        self._codec = codec
        self.counts: Counter[str] = Counter()
        self._last: dict[int, int] = {}
        self._candidate: dict[int, int] = {}

    @property
    def rejected(self) -> int:
        """Total rejected frames."""
        return sum(self.counts[r] for r in self.REJECTIONS)

    def reset(self) -> None:
        """Forget the counter history (counts are kept)."""
        self._last.clear()
        self._candidate.clear()

    def forget(self, frame_id: int) -> None:
        """Forget the counter history of one message (its sender restarted)."""
        self._last.pop(frame_id, None)
        self._candidate.pop(frame_id, None)

    def accept(self, frame_id: int, data: bytes) -> Frame | None:
        """Check one frame; return it decoded, or ``None`` when rejected or ignored."""
        try:
            return self.check(frame_id, data)
        except FrameError as exc:
            log.debug("rejected CAN frame: %s", exc)
            return None

    def check(self, frame_id: int, data: bytes) -> Frame | None:
        """Check one frame; return it decoded, ``None`` for the other direction.

        Raises
        ------
        FrameError
            When rejected; ``reason`` is the count key.
        """
        lookup = _by_id().get if self._codec is None else self._codec.message_by_id
        m = lookup(frame_id)
        if m is not None and m.sender != self.sender:
            self.counts["other_direction"] += 1
            return None
        try:
            m = (check_frame if self._codec is None else self._codec.check_frame)(frame_id, data)
        except FrameError as exc:
            self.counts[exc.reason] += 1
            raise
        counter = data[1] & 0x0F
        last = self._last.get(frame_id)
        lost = 0
        if last is None:
            self.counts["initial"] += 1
        else:
            delta = (counter - last) % COUNTER_MODULO
            if delta == 0:
                self.counts["repeated"] += 1
                raise FrameError("repeated", f"CAN {m.name}: counter {counter} repeated")
            if delta > self.max_delta:
                cand = self._candidate.get(frame_id)
                if cand is not None and (counter - cand) % COUNTER_MODULO == 1:
                    self.counts["resync"] += 1
                    self._candidate.pop(frame_id, None)
                else:
                    self.counts["wrong_sequence"] += 1
                    self._candidate[frame_id] = counter
                    raise FrameError(
                        "wrong_sequence", f"CAN {m.name}: counter {counter} after {last}"
                    )
            else:
                lost = delta - 1
                self.counts["ok"] += 1
                self.counts["lost"] += lost
        frame = (decode if self._codec is None else self._codec.decode)(frame_id, data)
        self._last[frame_id] = counter
        self._candidate.pop(frame_id, None)
        if lost:
            frame = Frame(frame.name, frame.frame_id, frame.counter, frame.txn, frame.values, lost)
        return frame
