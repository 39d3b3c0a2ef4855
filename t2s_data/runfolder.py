"""The run-folder format, without torch: `config.json` beside `step-000001000.ckpt` checkpoints.

A training run (``t2s-train …``) writes its config and numbered checkpoints into one folder; the
pipeline runner, the stages that read a model and the trainers all find them through these
functions, so the format is defined once. Checkpoint contents are read by ``t2s_train.checkpoint``.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
from pathlib import Path
from typing import Any

CKPT_RE = re.compile(r"^step-(\d{9})\.ckpt$")
CONFIG = "config.json"


def write_text_atomic(path: Path, text: str) -> None:
    """Write a text file atomically: a temporary file beside it, then a rename. A reader (another
    rank of a DDP run, a resumed run after a kill) sees the old content or the whole new one, never
    a truncated file; a failed write leaves no temporary file."""
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")  # beside it, so the rename is atomic
    try:
        tmp.write_text(text, encoding="utf-8")
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def checkpoint_name(step: int) -> str:
    """``step-000001000.ckpt`` of step 1000."""
    return f"step-{step:09d}.ckpt"


def list_checkpoints(run_dir: Path) -> list[tuple[int, Path]]:
    """(step, path) of every checkpoint in ``run_dir``, by step; [] for a missing folder."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        return []
    return sorted((int(m.group(1)), p) for p in run_dir.iterdir() if (m := CKPT_RE.match(p.name)))


def latest_checkpoint(path: Path) -> Path | None:
    """A checkpoint file as given, or a run folder's latest ``step-*.ckpt`` (None: there is none)."""
    path = Path(path)
    if path.is_file():
        return path
    cks = list_checkpoints(path)
    return cks[-1][1] if cks else None


def checkpoint_files(runs: dict[str, Path | None]) -> dict[str, str | None]:
    """Name → the absolute checkpoint file each run (a folder: its latest ``step-*.ckpt``, or a file) stands for."""
    out: dict[str, str | None] = {}
    for name, p in runs.items():
        c = latest_checkpoint(Path(p)) if p is not None else None
        out[name] = str(Path(c).absolute()) if c is not None else None
    return out


def sha256_file(path: Path) -> str:
    """Hex SHA-256 of a file (the identity of a checkpoint recorded by the stages that use it)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def read_config(run_dir: Path) -> dict[str, Any] | None:
    """A run folder's ``config.json`` as a dict, or None when it is missing or unreadable."""
    try:
        return json.loads((Path(run_dir) / CONFIG).read_text())
    except (OSError, ValueError):
        return None
