"""Store locks: a stage refuses to run beside another run of it with another config.

A running stage holds a lock record ``<store>/.t2s-locks/<stage>@<host>-<pid>-<token>.json`` (``{"stage",
"config", "force", "host", "pid", "started"}``) from before it touches the store until it returns.
A new run first writes its own record, then reads the others: it is refused (``StoreError`` naming
the other run, its config and how to clear a stale record) when a live run of the same stage has
another config, or either of them runs with ``--force`` (which resets every object), or when
either is ``sdf --force`` (which rewrites what every other stage reads). Runs of the same stage
and config may share a store (they write the same bytes). A record of a process that no longer
exists on this host is stale and removed; a record from another host is taken as live.
docs/stores.md, "Locking".
"""

from __future__ import annotations

import functools
import json
import logging
import os
import socket
import time
from contextlib import contextmanager
from dataclasses import asdict, is_dataclass
from pathlib import Path
from typing import Any, Callable, Iterator

from .errors import StoreError

log = logging.getLogger(__name__)

LOCK_DIR = ".t2s-locks"


def _fs(location):
    """(filesystem, root path) of a store location (fsspec's local filesystem for a Path)."""
    from .store import _url_fs, is_url

    if is_url(location):
        fs, root = _url_fs(location)
        return fs, root.rstrip("/")
    from fsspec.implementations.local import LocalFileSystem

    return LocalFileSystem(auto_mkdir=True), str(Path(location))


def _alive(rec: dict[str, Any]) -> bool:
    if rec.get("host") != socket.gethostname():
        return True
    try:
        os.kill(int(rec["pid"]), 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OSError, ValueError, KeyError):
        return True
    return True


def _conflict(mine: dict[str, Any], other: dict[str, Any]) -> str | None:
    if "sdf" in (mine["stage"], other["stage"]) and (
            (mine["stage"] == "sdf" and mine["force"]) or (other["stage"] == "sdf" and other["force"])) \
            and mine["stage"] != other["stage"]:
        return "`sdf --force` rewrites the T-SDFs that every other stage reads"
    if mine["stage"] != other["stage"]:
        return None
    if mine["config"] != other["config"]:
        diff = {k: (other["config"].get(k), v) for k, v in mine["config"].items() if other["config"].get(k) != v} \
            if isinstance(mine["config"], dict) and isinstance(other["config"], dict) else {}
        return f"it runs with another config {json.dumps(diff, default=str)} (running, asked)"
    if mine["force"] or other["force"]:
        return "--force resets every object of the stage while the other run writes them"
    return None


def config_identity(cfg) -> Any:
    if hasattr(cfg, "identity"):
        return json.loads(json.dumps(cfg.identity(), default=str))
    d = asdict(cfg) if is_dataclass(cfg) else dict(vars(cfg))
    for k in ("store", "device", "batch_size", "threads"):
        d.pop(k, None)
    return json.loads(json.dumps(d, default=str))


@contextmanager
def stage_lock(location, stage: str, config: Any, force: bool) -> Iterator[None]:
    """Hold the stage's lock record on the store for the duration of the block (see the module doc)."""
    from .store import as_location, has_store

    location = as_location(location)
    fs = mine = None
    try:
        from .store import in_process_only

        exists = has_store(location)
        if exists or (stage == "sdf" and not in_process_only(location)):  # else nothing to protect yet
            fs, root = _fs(location)
            ldir = f"{root}/{LOCK_DIR}"
            me = {"stage": stage, "config": config, "force": bool(force), "host": socket.gethostname(),
                  "pid": os.getpid(), "started": time.time()}
            import uuid

            mine = f"{ldir}/{stage}@{me['host']}-{me['pid']}-{uuid.uuid4().hex[:8]}.json"
            fs.makedirs(ldir, exist_ok=True)
            fs.pipe_file(mine, json.dumps(me).encode())
    except StoreError:
        raise
    except Exception as exc:  # an unwritable or odd location: the stage reports it with its own words
        log.debug("no lock taken on %s: %s", location, exc)
        mine = None
    if mine is None:
        yield
        return
    try:
        for path in fs.ls(ldir, detail=False):
            path = str(path)
            if path.rstrip("/").endswith(mine.rsplit("/", 1)[1]) or not path.endswith(".json"):
                continue
            try:
                other = json.loads(fs.cat_file(path))
            except Exception:
                continue  # being written or removed right now
            if not _alive(other):
                log.info("removing the stale lock %s (process %s is gone)", path, other.get("pid"))
                fs.rm_file(path)
                continue
            why = _conflict(me, other)
            if why:
                started = time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(other.get("started", 0)))
                raise StoreError(
                    f"store {location} is in use by `{other['stage']}` (process {other.get('pid')} on "
                    f"{other.get('host')}, since {started}): {why}; wait for it to finish, or, if that run is dead, "
                    f"delete its lock record {path}")
        yield
    finally:
        try:
            fs.rm_file(mine)
        except Exception:  # the folder was rebuilt (--force) or removed: nothing to release
            pass
        if not exists:  # a run refused before it made the store leaves no folder behind
            try:
                if not fs.ls(ldir, detail=False):
                    fs.rmdir(ldir)
                if not fs.ls(root, detail=False):
                    fs.rmdir(root)
            except Exception:
                pass


def finish(location) -> None:
    """After a stage: object coordinates, units and consolidated metadata for other tools (t2s_data.layout)."""
    from .layout import finish_store
    from .store import open_group

    finish_store(open_group(location, "r+"))


def holds_store_lock(stage_of: Callable[[Any], str]):
    """Decorator of a stage's ``run(cfg, execution, progress)``: the run holds ``stage_lock``, and a run that
    returns leaves the store's metadata consolidated (``finish``; an interrupted one: its next run does)."""

    def decorate(run):
        @functools.wraps(run)
        def wrapper(cfg, execution=None, progress=None):
            from .runner import ExecConfig

            execution = ExecConfig() if execution is None else execution
            with stage_lock(cfg.store, stage_of(cfg), config_identity(cfg), execution.force):
                result = run(cfg, execution, progress)
                finish(result.store if getattr(result, "store", None) is not None else cfg.store)
                return result

        return wrapper

    return decorate
