"""The one rich console of the CLIs, and progress reporting that stages accept as a callback."""

from __future__ import annotations

import functools
import signal
from contextlib import contextmanager
from typing import Callable, Iterator

from rich.console import Console
from rich.markup import escape
from rich.progress import (BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn,
                           TimeRemainingColumn)

console = Console(stderr=True, soft_wrap=True)

ProgressCallback = Callable[[int], None]
"""Called with the number of objects just finished (stages call it once per object)."""


@contextmanager
def progress_bar(description: str, total: int, enabled: bool = True, unit: str = "obj") -> Iterator[ProgressCallback]:
    """A rich progress bar with ``unit``/s (objects by default; training passes "steps") and ETA; yields
    the advance callback."""
    if not enabled:
        yield lambda n=1: None
        return
    columns = (
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("{task.fields[rate]}"),
        TimeElapsedColumn(),
        TextColumn("ETA"),
        TimeRemainingColumn(),
    )
    with Progress(*columns, console=console, transient=False) as prog:
        task = prog.add_task(description, total=total, rate="")

        def advance(n: int = 1) -> None:
            prog.advance(task, n)
            speed = prog.tasks[task].speed
            prog.update(task, rate=f"{speed:.2f} {unit}/s" if speed else "")

        yield advance


def _raise_interrupt(signum, frame):
    raise KeyboardInterrupt


def cli_boundary(kept: str) -> Callable:
    """Decorator of CLI commands: typed errors in red with exit 2; Ctrl-C / SIGTERM exit 130.

    ``kept`` says what an interruption keeps (e.g. "finished objects are kept").
    """
    import typer

    from .errors import T2SError

    def decorate(fn):
        @functools.wraps(fn)
        def wrapper(*args, **kwargs):
            signal.signal(signal.SIGTERM, _raise_interrupt)
            try:
                return fn(*args, **kwargs)
            except KeyboardInterrupt:
                import logging

                # zarr's reads still queued on its event loop fail as the interpreter shuts down; asyncio would
                # log each as "Task exception was never retrieved" under the message below
                logging.getLogger("asyncio").setLevel(logging.CRITICAL)
                console.print(f"[yellow]interrupted[/]: {kept}; rerun the same command to resume")
                raise typer.Exit(130)
            except T2SError as exc:
                console.print(f"[bold red]error:[/] {escape(str(exc))}")
                raise typer.Exit(2)
            except (typer.Exit, typer.Abort, SystemExit):
                raise
            except Exception as exc:  # a bug or an unforeseen fault: one line for the user, the traceback in the log
                import logging

                logging.getLogger("t2s").debug("unexpected error", exc_info=True)
                console.print(f"[bold red]internal error:[/] {escape(f'{type(exc).__name__}: {exc}')} "
                              "(rerun with --verbose for the traceback; please report it)")
                raise typer.Exit(3)

        return wrapper

    return decorate
