"""Checkpoints of a training run: `step-000001000.ckpt` files next to `config.json` in the run folder."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import torch

from t2s_data.runfolder import (CKPT_RE, checkpoint_name, latest_checkpoint, list_checkpoints, sha256_file,
                                write_text_atomic)

from .errors import CheckpointError, ConfigError

__all__ = ["CKPT_RE", "checkpoint_name", "latest_checkpoint", "list_checkpoints", "sha256_file", "resolve_checkpoint",
           "save_checkpoint", "load_checkpoint", "resolve_device", "metrics_io", "open_run_folder"]


def resolve_checkpoint(path: Path) -> Path:
    """A .ckpt file as given, or the latest checkpoint of a run folder; CheckpointError otherwise."""
    path = Path(path).expanduser()
    if path.is_file():
        return path
    if path.is_dir():
        latest = latest_checkpoint(path)
        if latest is None:
            raise CheckpointError(f"run folder {path} holds no step-*.ckpt checkpoint; train first with "
                                  f"`t2s-train vqvae --out {path} ...`")
        return latest
    raise CheckpointError(f"checkpoint {path} does not exist (give a step-*.ckpt file or a run folder)")


def save_checkpoint(path: Path, payload: dict[str, Any]) -> None:
    """Write atomically (temporary file, then rename), so a killed run never leaves half a checkpoint."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    torch.save(payload, tmp)
    os.replace(tmp, path)


def load_checkpoint(path: Path, map_location: str | torch.device = "cpu") -> dict[str, Any]:
    path = resolve_checkpoint(path)
    try:
        payload = torch.load(path, map_location=map_location, weights_only=True)  # never runs code from the file
    except Exception as exc:
        raise CheckpointError(f"cannot read checkpoint {path}: {type(exc).__name__}: {exc}") from None
    if not isinstance(payload, dict) or "model" not in payload or "model_config" not in payload:
        raise CheckpointError(f"{path} is not a t2s checkpoint (no model / model_config)")
    return payload


def resolve_device(device: str) -> torch.device:
    """'auto' = cuda if available else cpu; otherwise as given (checked)."""
    if device == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        dev = torch.device(device)
    except RuntimeError:
        raise ConfigError(f"--device must be auto, cpu, cuda or cuda:N, got {device!r}") from None
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ConfigError(f"--device {device}: CUDA is not available on this machine; use --device cpu or auto")
    return dev


def metrics_io(path: Path, columns: list[str], rows=None, upto: int | None = None):
    """A run's metrics.csv: without ``rows``, its rows up to step ``upto`` (a resumed run keeps those);
    with ``rows``, write them (atomically, through a .tmp file) under ``columns``."""
    import csv

    if rows is None:
        if not path.is_file():
            return []
        with open(path, newline="") as f:
            return [r for r in csv.DictReader(f) if int(r["step"]) <= upto]
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=columns)
        w.writeheader()
        for r in rows:
            w.writerow({k: r.get(k, "") for k in columns})
    tmp.replace(path)


def open_run_folder(cfg: Any, write: bool = True) -> Path:
    """Create the run folder ``cfg.out`` and write ``config.json`` (when ``write``: rank 0 of a DDP run).

    A folder that already holds a run is resumed only if its stored config has the same
    ``identity()`` (the options that change the result); otherwise ConfigError names the
    differing options. ``cfg``'s class provides ``load(path)``, ``identity()`` and ``to_dict()``.
    """
    out = Path(cfg.out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ConfigError(f"--out {out} cannot be created ({exc.strerror or exc}); choose another folder") from None
    cfg_path = out / "config.json"
    if cfg_path.is_file():
        old, new = type(cfg).load(cfg_path).identity(), cfg.identity()
        if old != new:
            diff = {k: (old.get(k), v) for k, v in new.items() if old.get(k) != v}
            raise ConfigError(f"--out {out} holds a run with another config {json.dumps(diff, default=str)} "
                              "(stored, asked); rerun with the stored options or choose a new --out")
    if write:
        write_text_atomic(cfg_path, json.dumps(cfg.to_dict(), indent=2) + "\n")
    return out
