"""The CLI boundary of t2s-train / t2s-eval: typed errors in red with exit 2, Ctrl-C with 130."""

from __future__ import annotations

import functools
import logging


def guarded(fn):
    """t2s_data.ui.cli_boundary for training commands, with warning-level logging."""
    from t2s_data.ui import cli_boundary

    inner = cli_boundary("checkpoints are kept")(fn)

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        logging.basicConfig(level=logging.WARNING, format="%(message)s")
        return inner(*args, **kwargs)

    return wrapper
