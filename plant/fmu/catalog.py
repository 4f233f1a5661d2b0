"""Every built-in block by kind: :func:`make_block` (the generic blocks and the seed loop's)."""

from __future__ import annotations

from typing import Any

import plant.fmu.seed  # noqa: F401  (registers the seed loop's blocks)
from plant.errors import UnknownNameError
from plant.fmu.blocks import BLOCKS, Block


def make_block(kind: str, name: str | None = None, **params: Any) -> Block:
    """A block by its registered kind (:data:`plant.fmu.blocks.BLOCKS`)."""
    try:
        cls = BLOCKS[kind]
    except KeyError:
        raise UnknownNameError("block", kind, BLOCKS) from None
    return cls(name, **params)
