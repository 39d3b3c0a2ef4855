"""Numba import with its on-disk cache outside the installed package (user cache dir)."""

from __future__ import annotations

import os

if "NUMBA_CACHE_DIR" not in os.environ:
    import platformdirs

    os.environ["NUMBA_CACHE_DIR"] = str(platformdirs.user_cache_path("t2s") / "numba")

import numba  # noqa: E402

njit = numba.njit
prange = numba.prange

__all__ = ["njit", "prange", "numba"]
