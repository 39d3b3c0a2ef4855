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


LAZY_CLUSTER_S = 10.0
"""with ``inline``: start the local cluster only once it is expected to save more than this many seconds"""


def cluster_saving(task_wall_s: float, task_cpu_s: float, tasks_left: int, cores: int) -> float:
    """Seconds a local cluster is expected to save over running ``tasks_left`` more tasks in the driver.

    A task in the driver that kept ``task_cpu_s / task_wall_s`` of the ``cores`` busy (its kernels'
    threads included) leaves the rest idle; single-threaded workers on every core fill them. So the
    cluster would take the fraction ``busy / cores`` of the driver's time, and saves the remainder.
    Where the driver's kernels already use every core, it saves nothing (and costs its start-up).
    """
    if task_wall_s <= 0 or tasks_left <= 0:
        return 0.0
    busy = min(float(cores), max(1.0, task_cpu_s / task_wall_s))
    return task_wall_s * tasks_left * (1.0 - busy / cores)


def _start_local_cluster(execution: ExecConfig, n_tasks: int):
    from dask.distributed import Client, LocalCluster

    cluster = LocalCluster(
        n_workers=min(execution.n_workers(), n_tasks),
        threads_per_worker=1,
        processes=True,
        host="127.0.0.1",
        dashboard_address="127.0.0.1:0",
        silence_logs=logging.WARNING,
    )
    return cluster, Client(cluster)


def _run_inline_then_cluster(fn, inline, tasks, execution, on_result) -> tuple | None:
    """Run tasks in the driver; once a cluster is expected to save LAZY_CLUSTER_S or more
    (``cluster_saving``), start it in a background thread and go on in the driver until it is up.

    Returns (cluster, client, remaining tasks), or None when the driver did every task.
    """
    import statistics
    import threading
    import time

    box: dict[str, Any] = {}
    up = threading.Event()

    def start() -> None:
        try:
            box["cc"] = _start_local_cluster(execution, len(tasks))
        except BaseException as exc:  # noqa: BLE001 - re-raised in the driver
            box["error"] = exc
        finally:
            up.set()

    starter = None
    seconds: list[float] = []
    cpu: list[float] = []
    cores = os.cpu_count() or 1
    i = 0
    while i < len(tasks):
        if starter is not None and up.is_set():
            break
        t0, c0 = time.perf_counter(), time.process_time()
        on_result(inline(tasks[i]))
        seconds.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)  # every thread of the driver: the kernels' too
        i += 1
        # the first tasks pay for imports and the JIT cache: judge by the later ones
        recent = slice(1, None) if len(seconds) > 1 else slice(None)
        wall, busy = statistics.median(seconds[recent][-8:]), statistics.median(cpu[recent][-8:])
        if starter is None and cluster_saving(wall, busy, len(tasks) - i, cores) >= LAZY_CLUSTER_S:
            log.debug("starting the local cluster after %d in-process tasks", i)
            starter = threading.Thread(target=start, name="t2s-cluster-start", daemon=True)
            starter.start()
    if starter is None:
        return None
    up.wait()
    if "error" in box:
        raise box["error"]
    cluster, client = box["cc"]
    if i == len(tasks):
        client.close()
        cluster.close()
        return None
    return cluster, client, tasks[i:]


def run_tasks(
    fn: Callable[..., dict[str, Any]],
    tasks: Iterable[tuple],
    execution: ExecConfig,
    on_result: Callable[[dict[str, Any]], None],
    inline: Callable[[tuple], dict[str, Any]] | None = None,
) -> None:
    """Run ``fn(*task)`` for every task; call ``on_result`` in the driver as each finishes.

    ``inline(task)``, if given, runs a task in the driver (e.g. with every core for its
    kernels). With a local cluster (workers > 1, no scheduler) the tasks then start in the
    driver, and the cluster is started, in the background, only when it is expected to save
    LAZY_CLUSTER_S or more over the driver (``cluster_saving``: the driver's tasks leave cores
    idle, and enough of them are left); it takes over the rest once it is up. A small run, or one
    whose kernels already use every core, never pays for the cluster's start-up. Tasks must be idempotent (they are: each writes its
    own chunks), so where a task ran does not change the result.
    """
    tasks = list(tasks)
    if not tasks:
        return
    if execution.scheduler is None and execution.n_workers() == 1:
        for t in tasks:
            on_result(fn(*t))
        return
    cluster = None
    if execution.scheduler is None and inline is not None:
        started = _run_inline_then_cluster(fn, inline, tasks, execution, on_result)
        if started is None:
            return
        cluster, client, tasks = started
    from dask.distributed import (  # not imported by a run done in the driver
        Client,
        as_completed,
    )

    if cluster is not None:  # started by _run_inline_then_cluster
        client = started[1]
    elif execution.scheduler is not None:
        try:
            client = Client(execution.scheduler, timeout="10s")
        except (OSError, TimeoutError, ValueError) as exc:
            from .errors import ConfigError

            raise ConfigError(
                f"cannot reach the Dask scheduler at {execution.scheduler!r} ({type(exc).__name__}: {exc}); "
                "start one (`dask scheduler`, then `dask worker ADDRESS --nthreads 1`) or drop --scheduler"
            ) from None
    else:
        cluster, client = _start_local_cluster(execution, len(tasks))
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
