"""The one JSON helper of calibrate: numpy, paths and non-finite floats made JSON-safe.

Every JSON document calibrate writes (result.json, model manifests, ``--json`` output) goes
through :func:`to_jsonable` (or :func:`dumps`, which applies it): numpy scalars and arrays
become Python numbers and lists, tuples become lists, mapping keys become strings, paths
become strings, and NaN / infinity become ``null`` (strict JSON has no NaN; a reader of
``result.json`` must not meet ``NaN``).
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping
from typing import Any

import numpy as np

__all__ = ["dumps", "to_jsonable"]


def to_jsonable(obj: Any) -> Any:
    """``obj`` with every value JSON-safe (recursively; see the module docstring).

    Raises
    ------
    TypeError
        A value of a type JSON cannot carry (named).
    """
    if obj is None or isinstance(obj, (bool, str, int)):
        return obj
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, np.generic):
        return to_jsonable(obj.item())
    if isinstance(obj, Mapping):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return [to_jsonable(v) for v in obj.tolist()]
    if isinstance(obj, os.PathLike):
        return os.fspath(obj)
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")


def dumps(obj: Any, **kwargs: Any) -> str:
    """``json.dumps`` of :func:`to_jsonable` ``(obj)`` (strict: no NaN in the output)."""
    return json.dumps(to_jsonable(obj), allow_nan=False, **kwargs)
