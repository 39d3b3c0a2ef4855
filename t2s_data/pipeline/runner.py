"""Running a checked pipeline: steps in order, finished ones skipped, the first failure stops it; and
each step's state for `pipeline status` (with the run's state file, so a live run is told apart).
"""

from __future__ import annotations

import dataclasses
import json
import os
import socket
import time
from dataclasses import dataclass
from typing import Any, Callable

from ..errors import T2SError
from ..runfolder import write_text_atomic
from .reader import Pipeline, Step
from .vocabulary import StepState, safe_state


# ---------------------------------------------------------------------------------------------------
# Running


@dataclass(frozen=True)
class StepOutcome:
    step: Step
    action: str  # "skipped" (done before), "ran", "failed"
    state: StepState
    result: Any = None
    error: str = ""
    seconds: float = 0.0


@dataclass(frozen=True)
class PipelineResult:
    outcomes: list[StepOutcome]

    @property
    def failed(self) -> StepOutcome | None:
        return next((o for o in self.outcomes if o.action == "failed"), None)

    @property
    def exit_code(self) -> int:
        return 1 if self.failed else 0


def _read_state_file(p: Pipeline) -> dict[str, Any]:
    try:
        return json.loads(p.state_path.read_text())
    except (OSError, ValueError):
        return {}


def _write_state_file(p: Pipeline, **updates: Any) -> None:
    d = {**_read_state_file(p), **updates}
    p.base.mkdir(parents=True, exist_ok=True)
    write_text_atomic(p.state_path, json.dumps(d, indent=2, default=str) + "\n")


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def run(pipeline: Pipeline, execution: Any = None, progress: Callable[[str], Any] | None = None,
        echo: Callable[[str], None] = lambda msg: None,
        on_step: Callable[[StepOutcome], None] = lambda outcome: None) -> PipelineResult:
    """Run the steps in order; skip finished ones; stop at the first failing one.

    ``execution`` (ExecConfig) applies to every data step (a step's ``workers`` is the default when
    it gives none); ``progress(label)`` returns a stage progress callback (``t2s_data.ui.progress_bar``);
    ``on_step(outcome)`` is called after each step that ran.
    A step is skipped when its state is done and no step producing its inputs ran in this call (a
    done data step with failed objects and ``fail_on_object_errors`` reruns, retrying them).
    """
    from ..runner import ExecConfig

    execution = execution or ExecConfig()
    outcomes: list[StepOutcome] = []
    changed: set[tuple] = set()  # resources rewritten in this call
    for s in pipeline.steps:
        needs = {k for r in s.kind.needs(s.config) for k in r.keys()}
        produces = [(r.kind, str(r.path), r.name) for r in s.kind.produces(s.config)]
        before = safe_state(s)
        strict_retry = s.kind.data and s.fail_on_object_errors and bool(before.failed)  # retry the failed ones
        if before.state == "done" and not (needs & changed) and not strict_retry:
            echo(f"{s.title}: done before ({_counts(before)}), skipped")
            outcomes.append(StepOutcome(s, "skipped", before))
            continue
        ex = execution
        if execution.workers is None and (s.workers or s.kind.default_workers):
            ex = dataclasses.replace(execution, workers=s.workers or s.kind.default_workers)
        echo(f"{s.title}: running {s.kind.name}")
        _write_state_file(pipeline, pid=os.getpid(), host=socket.gethostname(), step=s.index,
                          started=time.time(), failed=None)
        t0 = time.perf_counter()
        try:
            result = s.kind.run(s.config, ex, progress(s.label) if progress else None)
        except T2SError as exc:
            msg = f"{s.title} failed: {exc}"
            _write_state_file(pipeline, pid=None, failed={"step": s.index, "error": str(exc), "at": time.time()})
            outcomes.append(StepOutcome(s, "failed", safe_state(s), error=msg, seconds=time.perf_counter() - t0))
            return PipelineResult(outcomes)
        except BaseException as exc:
            if not isinstance(exc, KeyboardInterrupt):
                _write_state_file(pipeline, failed={"step": s.index, "error": f"{type(exc).__name__}: {exc}",
                                                    "at": time.time()})
            _write_state_file(pipeline, pid=None)
            raise
        changed.update(produces)
        after = safe_state(s)
        failed = int(getattr(result, "failed", 0) or 0)
        if s.kind.data and s.fail_on_object_errors and failed:
            msg = (f"{s.title} failed: {failed} objects failed and the step says fail_on_object_errors = true; "
                   f"see `t2s-data info {getattr(s.config, 'store', '')}` for the reasons")
            _write_state_file(pipeline, pid=None, failed={"step": s.index, "error": msg, "at": time.time()})
            outcomes.append(StepOutcome(s, "failed", after, result, msg, time.perf_counter() - t0))
            return PipelineResult(outcomes)
        _write_state_file(pipeline, pid=None)
        outcomes.append(StepOutcome(s, "ran", after, result, seconds=time.perf_counter() - t0))
        on_step(outcomes[-1])
    return PipelineResult(outcomes)


def _counts(st: StepState) -> str:
    if st.ok is None:
        return st.detail or st.state
    return f"{st.ok} ok, {st.failed} failed" + (f", {st.pending} pending" if st.pending else "")


def status(pipeline: Pipeline) -> list[tuple[Step, StepState]]:
    """Each step's state: done, running (a live `pipeline run` is on it), running? (started, not
    finished: interrupted, or running elsewhere), pending, failed (the last run stopped there), conflict."""
    rec = _read_state_file(pipeline)
    live = rec.get("pid") and rec.get("host") == socket.gethostname() and _alive(int(rec["pid"]))
    out = []
    for s in pipeline.steps:
        st = safe_state(s)
        if st.state == "done" and s.kind.data and s.fail_on_object_errors and st.failed:
            st = dataclasses.replace(st, state="failed", detail="objects failed and fail_on_object_errors = true")
        elif st.state != "done":
            if live and rec.get("step") == s.index:
                st = dataclasses.replace(st, state="running")
            elif (rec.get("failed") or {}).get("step") == s.index:
                st = dataclasses.replace(st, state="failed", detail=rec["failed"]["error"])
            elif st.state == "partial":
                st = dataclasses.replace(st, state="running?", detail=st.detail or "started, not finished "
                                         "(interrupted, or running elsewhere): `pipeline run` resumes it")
        out.append((s, st))
    return out


