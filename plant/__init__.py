"""Real-time diesel engine + driveline + ECU plant, served over UDP and CAN.

Public entry points are imported lazily so ``import plant`` stays cheap.
"""

from __future__ import annotations

__version__ = "0.1.0"

__all__ = ["__version__", "steady_state"]


def __getattr__(name: str):
    if name == "steady_state":
        from plant.models.steady import steady_state

        return steady_state
    raise AttributeError(f"module 'plant' has no attribute {name!r}")
