"""Models, optimisation, map export, validation, reports and the ``calibrate`` CLI."""

from plant import __version__

__all__ = ["__version__"]
