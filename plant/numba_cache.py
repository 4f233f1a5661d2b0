"""Numba disk caches kept coherent across modules.

numba invalidates a cached function only when *its own* source file changes, but a kernel that
calls numba functions of other modules compiles them in: an edit there would leave the
caller's cache stale. :func:`drop_stale_caches` drops the cache of every kernel function whose
cache index is older than its own module or one of the modules it compiles in.
"""

from __future__ import annotations

import importlib
import importlib.util
import os
from collections.abc import Mapping


def drop_stale_caches(deps: Mapping[str, tuple[str, ...]]) -> int:
    """Flush the stale numba caches of the modules in ``deps``; the number flushed.

    ``deps`` maps a module of numba kernel functions to the modules whose numba functions it
    compiles in. A module that cannot be found is skipped.
    """

    def mtime(name: str) -> float:
        f = getattr(importlib.import_module(name), "__file__", None)
        return os.path.getmtime(f) if f else 0.0

    dropped = 0
    for name, mods in deps.items():
        if importlib.util.find_spec(name) is None:  # pragma: no cover - module moved
            continue
        m = importlib.import_module(name)
        newest = max(mtime(d) for d in (name, *mods))
        for obj in list(vars(m).values()):
            cache = getattr(obj, "_cache", None)
            if (
                cache is None
                or not hasattr(cache, "flush")
                or getattr(obj, "__module__", None) != m.__name__
            ):
                continue
            try:
                index = cache._cache_file._index_path
            except AttributeError:  # pragma: no cover - numba internals changed
                continue
            if os.path.exists(index) and os.path.getmtime(index) < newest:
                cache.flush()
                dropped += 1
    return dropped
