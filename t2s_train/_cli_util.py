"""The CLI boundary of t2s-train / t2s-eval: typed errors in red with exit 2, Ctrl-C with 130."""

from __future__ import annotations

import functools
import logging
import signal

import typer


def _raise_interrupt(signum, frame):
    raise KeyboardInterrupt


def guarded(fn):
    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        from t2s_data.errors import T2SError
        from t2s_data.ui import console

        logging.basicConfig(level=logging.WARNING, format="%(message)s")
        signal.signal(signal.SIGTERM, _raise_interrupt)
        try:
            return fn(*args, **kwargs)
        except KeyboardInterrupt:
            console.print("[yellow]interrupted[/]: checkpoints are kept; rerun the same command to resume")
            raise typer.Exit(130)
        except T2SError as exc:
            console.print(f"[bold red]error:[/] {exc}")
            raise typer.Exit(2)

    return wrapper
