"""Execution of a stage's per-object tasks: in-process, on a local Dask cluster, or on a remote one.

Parallelism belongs to Dask: ``workers > 1`` starts a ``LocalCluster`` of single-threaded worker
processes on loopback, ``scheduler`` connects to an existing cluster. Tasks write their own
chunks to the store and return a small result dict; a task lost with its worker is rerun by the
scheduler and, being idempotent, writes the same bytes again.
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass
from typing import Any, Callable, Iterable

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ExecConfig:
    """How to run a stage (not part of its result: any choice gives identical bytes)."""

    workers: int | None = None  # None: all cores
    scheduler: str | None = None  # address of a Dask scheduler, e.g. tcp://host:8786
    force: bool = False
    progress: bool = True

    def __post_init__(self) -> None:
        if self.workers is not None and self.workers < 1:
            from .errors import ConfigError

            raise ConfigError(f"--workers must be at least 1 (or left out: all cores), got {self.workers}")

    def n_workers(self) -> int:
        return max(1, self.workers if self.workers is not None else (os.cpu_count() or 1))


def kernel_threads_for(execution: ExecConfig) -> int:
    """Compiled-kernel threads per task, so that tasks x threads does not exceed the cores.

    In-process: all cores. Local cluster: cores // workers. Remote cluster: 1 (run one
    single-threaded worker process per core, see docs/cli.md).
    """
    cores = os.cpu_count() or 1
    if execution.scheduler is not None:
        return 1
    return max(1, cores // execution.n_workers())


def run_tasks(
    fn: Callable[..., dict[str, Any]],
    tasks: Iterable[tuple],
    execution: ExecConfig,
    on_result: Callable[[dict[str, Any]], None],
) -> None:
    """Run ``fn(*task)`` for every task; call ``on_result`` in the driver as each finishes."""
    tasks = list(tasks)
    if not tasks:
        return
    if execution.scheduler is None and execution.n_workers() == 1:
        for t in tasks:
            on_result(fn(*t))
        return
    from dask.distributed import Client, LocalCluster, as_completed

    cluster = None
    if execution.scheduler is not None:
        try:
            client = Client(execution.scheduler, timeout="10s")
        except (OSError, TimeoutError, ValueError) as exc:
            from .errors import ConfigError

            raise ConfigError(
                f"cannot reach the Dask scheduler at {execution.scheduler!r} ({type(exc).__name__}: {exc}); "
                "start one (`dask scheduler`, then `dask worker ADDRESS --nthreads 1`) or drop --scheduler"
            ) from None
    else:
        cluster = LocalCluster(
            n_workers=min(execution.n_workers(), len(tasks)),
            threads_per_worker=1,
            processes=True,
            host="127.0.0.1",
            dashboard_address="127.0.0.1:0",
            silence_logs=logging.WARNING,
        )
        client = Client(cluster)
    try:
        futures = [client.submit(fn, *t, pure=False) for t in tasks]
        for fut in as_completed(futures):
            on_result(fut.result())
            fut.release()
    except BaseException:
        client.cancel(futures if "futures" in locals() else [])
        raise
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
