"""The one way the package compiles its per-step loops (docs/performance.md): numba's
``njit`` in nopython mode, with bounds-checked indexing (an index out of range raises
IndexError instead of reading past an array) and without fast-math, so each loop gives the
numpy arithmetic it replaces bit for bit."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, TypeVar

import numba

F = TypeVar("F", bound=Callable[..., Any])


def compiled(func: F) -> F:
    """``func`` compiled on first call and cached on disk, so an install compiles it once.

    Where numba finds no writable cache location (a read-only install and no writable home
    or ``NUMBA_CACHE_DIR``), the function is still compiled, once per process.
    """
    try:
        return numba.njit(cache=True, boundscheck=True)(func)
    except RuntimeError:  # numba's "cannot cache function ...: no locator available"
        return numba.njit(boundscheck=True)(func)
