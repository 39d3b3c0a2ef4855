"""The CLI boundary of t2s-train / t2s-eval: typed errors in red with exit 2, Ctrl-C with 130."""

from __future__ import annotations

import functools
import logging


SIMULATE_HELP = ("objects without stored grasps/charts get their 50 grasps simulated in pybullet on first use "
                 "(render-touch + charts run in memory, nothing written to the store); default: refused")
TOUCH_CNN_HELP = "TouchCNN run predicting the charts of on-the-fly grasps (default: the store's charts checkpoint)"


def simulate_config(simulate_missing: bool, touch_cnn, ground_truth: bool) -> dict | None:
    """The SimulateConfig dict of the --simulate-missing / --touch-cnn / --ground-truth-charts options (None: off)."""
    if not simulate_missing:
        if touch_cnn is not None or ground_truth:
            from .errors import ConfigError

            raise ConfigError("--touch-cnn / --ground-truth-charts apply to --simulate-missing; add it")
        return None
    return {"touch_cnn": None if touch_cnn is None else str(touch_cnn.expanduser().absolute()),
            "ground_truth": bool(ground_truth)}


def guarded(fn):
    """t2s_data.ui.cli_boundary for training commands, with warning-level logging."""
    from t2s_data.ui import cli_boundary

    inner = cli_boundary("checkpoints are kept")(fn)

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        logging.basicConfig(level=logging.WARNING, format="%(message)s")
        return inner(*args, **kwargs)

    return wrapper
