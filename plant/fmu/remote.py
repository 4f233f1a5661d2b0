"""``python -m plant.fmu.remote KIND NAME PARAMS_JSON``: one block in its own process.

The parent (:class:`plant.fmu.speedloop.RemoteBlock`) talks to it over the child's stdin and
stdout, one msgpack message per exchange: ``["start", t0, h, inputs]``, ``["step", inputs]``
or ``["close"]``; each answer is ``["ok", outputs]`` or ``["error", message]``. Nothing else
is written to stdout.
"""

from __future__ import annotations

import json
import os
import sys
from collections.abc import Iterator
from typing import Any

import msgpack


def messages(fd: int) -> Iterator[Any]:
    """Messages read from the file descriptor ``fd`` as they arrive (no read-ahead blocking)."""
    unpacker = msgpack.Unpacker(raw=False)
    while True:
        data = os.read(fd, 65536)
        if not data:
            return
        unpacker.feed(data)
        yield from unpacker


def serve(kind: str, name: str, params: dict[str, float], rx: int, tx: Any) -> None:
    """Answer requests from the descriptor ``rx`` on ``tx`` until ``close`` or end of input."""
    from plant.errors import ToolkitError
    from plant.fmu.blocks import make_block

    block = make_block(kind, name, **params)
    packer = msgpack.Packer()
    for msg in messages(rx):
        op = msg[0]
        try:
            if op == "start":
                block.start(float(msg[1]), float(msg[2]), msg[3])
            elif op == "step":
                block.set(msg[1])
                block.do_step()
            elif op == "close":
                tx.write(packer.pack(["ok", {}]))
                tx.flush()
                return
            else:
                raise ValueError(f"unknown request {op!r}")
            reply = ["ok", block.y]
        except (ToolkitError, ValueError) as exc:
            reply = ["error", str(exc)]
        tx.write(packer.pack(reply))
        tx.flush()


def main(argv: list[str] | None = None) -> int:
    args = sys.argv[1:] if argv is None else argv
    if len(args) != 3:
        sys.stderr.write("usage: python -m plant.fmu.remote KIND NAME PARAMS_JSON\n")
        return 2
    serve(args[0], args[1], json.loads(args[2]), sys.stdin.fileno(), sys.stdout.buffer)
    return 0


if __name__ == "__main__":
    sys.exit(main())
