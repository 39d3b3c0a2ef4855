"""What every per-object stage shares: failure records, objects without a T-SDF, the run loop."""

from __future__ import annotations

import logging
import time
from contextlib import nullcontext
from typing import Any, Callable

import numpy as np

from ..errors import MeshError
from ..layout import put
from ..runner import ExecConfig, run_tasks
from ..store import FAILED, OK


def record_failure(g, stage: str, index: int, exc: Exception, t0: float, log: logging.Logger) -> dict[str, Any]:
    """Write an object's one-line failure reason and status; the result dict of a failed task.

    A MeshError is the input's fault (its message is the reason); anything else is logged with its
    traceback and recorded as an internal error.
    """
    reason = str(exc) if isinstance(exc, MeshError) else f"internal error: {type(exc).__name__}: {exc}"
    reason = " ".join(reason.split())[:500]
    if not isinstance(exc, MeshError):
        log.exception("object %d failed", index)
    put(g, f"errors/{stage}", index, reason)
    put(g, f"status/{stage}", index, FAILED)
    return {"index": index, "status": FAILED, "error": reason, "seconds": time.perf_counter() - t0}


def objects_to_do(g, stage: str, sdf_status: np.ndarray) -> list[int]:
    """Indices with an ok T-SDF that the stage has not finished; objects without a T-SDF are
    recorded as failed with the T-SDF stage's reason ("skipped: no T-SDF (…)"). Objects computed
    from another T-SDF than the current one (stale, t2s_data.lineage) are redone."""
    from ..integrity import reset_damaged
    from ..lineage import sync_inputs

    reset_damaged(g, stage)  # finished objects whose chunks were lost are redone
    sync_inputs(g, stage, ["sdf"])
    n = len(sdf_status)
    status = g[f"status/{stage}"][:] if n else np.zeros(0, np.uint8)
    for i in np.flatnonzero((sdf_status != OK) & (status != OK)):
        why = str(g["errors/sdf"][int(i)]) or "not computed yet"
        put(g, f"errors/{stage}", int(i), f"skipped: no T-SDF ({why})")
        put(g, f"status/{stage}", int(i), FAILED)
    return [int(i) for i in range(n) if sdf_status[i] == OK and status[i] != OK]


def run_objects(fn: Callable[..., dict[str, Any]], tasks: list[tuple], execution: ExecConfig, progress=None) -> int:
    """Run one task per object with a progress callback; returns how many finished ok."""
    done = {"ok": 0}
    with (progress(len(tasks)) if progress is not None else nullcontext(lambda k=1: None)) as advance:

        def on_result(res: dict[str, Any]) -> None:
            done["ok"] += res["status"] == OK
            advance(1)

        run_tasks(fn, tasks, execution, on_result)
    return done["ok"]
