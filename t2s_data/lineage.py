"""What each stage's objects were computed from, so an upstream change makes them stale.

Every per-object stage S records, per object, the digest of its inputs in ``inputs/<S>`` (str, one
object per chunk) and the names of the stages it reads in ``attrs["stages"][S]["upstream"]``. The
digest of an upstream stage U's object i is ``sha256(json(config of U) + "\\n" + inputs of U's
object i)`` while U's object i is ok, else ``""``; the inputs of ``sdf`` are the SHA-256 of the mesh
file (``source_sha256``). So a change of any upstream stage's config (``sdf --force
--resolution 32``), a recomputed or failed upstream object, or another mesh file changes the
digests of everything downstream, transitively.

A stage calls ``sync_inputs`` after ``begin_stage``: its ok objects whose recorded inputs differ from
the current ones are reset to pending (and so recomputed by this run), and every object not ok gets
the current digests recorded before it is computed (the object's status, written last, then says
the data matches them). ``stale_mask`` is what ``t2s-data info`` reports.
"""

from __future__ import annotations

import hashlib
import json
import logging
from typing import Any

import numpy as np

from .status_codes import OK, PENDING

log = logging.getLogger(__name__)


def _inputs_name(stage: str) -> str:
    return "source_sha256" if stage == "sdf" else f"inputs/{stage}"


def _read_str(g, name: str, n: int) -> np.ndarray:
    if not n or name not in g:
        return np.full(n, "", dtype=object)
    return np.asarray([str(x) for x in g[name][:]], dtype=object)


def output_digests(g, stage: str) -> np.ndarray:
    """Per object: the digest of stage's result (``""`` where the object is not ok)."""
    n = int(g.attrs["objects"])
    conf = dict(g.attrs.get("stages", {})).get(stage)
    if conf is None or f"status/{stage}" not in g or not n:
        return np.full(n, "", dtype=object)
    head = json.dumps(conf.get("config"), sort_keys=True, default=str) + "\n"
    ups = current_inputs(g, conf.get("upstream", [])) if stage != "sdf" else None
    ins = _read_str(g, _inputs_name(stage), n)
    st = g[f"status/{stage}"][:]
    out = np.full(n, "", dtype=object)
    for i in range(n):
        if st[i] == OK and (ups is None or ins[i] == ups[i]):  # a stale object's result is no input
            out[i] = hashlib.sha256((head + ins[i]).encode()).hexdigest()
    return out


def current_inputs(g, upstream: list[str]) -> np.ndarray:
    """Per object: what a stage reading ``upstream`` computes from now (one string per object)."""
    n = int(g.attrs["objects"])
    parts = [output_digests(g, u) for u in upstream]
    return np.asarray([";".join(f"{u}:{p[i]}" for u, p in zip(upstream, parts)) for i in range(n)], dtype=object)


def stale_mask(g, stage: str) -> np.ndarray | None:
    """Objects ok for ``stage`` whose inputs changed since they were computed (None: not tracked)."""
    n = int(g.attrs["objects"])
    conf = dict(g.attrs.get("stages", {})).get(stage) or {}
    if stage == "sdf" or "upstream" not in conf or f"inputs/{stage}" not in g or f"status/{stage}" not in g:
        return None
    if not n:
        return np.zeros(0, bool)
    cur = current_inputs(g, conf["upstream"])
    rec = _read_str(g, f"inputs/{stage}", n)
    st = g[f"status/{stage}"][:]
    return (st == OK) & (rec != cur)


def sync_inputs(g, stage: str, upstream: list[str]) -> int:
    """Record ``upstream`` as the stage's inputs, reset its stale ok objects to pending and write the
    current input digests of every object not ok. Returns how many ok objects were stale."""
    n = int(g.attrs["objects"])
    stages = dict(g.attrs.get("stages", {}))
    conf = dict(stages.get(stage, {}))
    legacy = f"inputs/{stage}" not in g
    if legacy:
        from .integrity import checksummed

        from .layout import create_object_array

        create_object_array(g, f"inputs/{stage}", (n,), str, fill_value="", dimension_names=["object"],
                            attributes={"units": "none"}, compressors=checksummed())
    if conf.get("upstream") != list(upstream):
        conf["upstream"] = list(upstream)
        stages[stage] = conf
        g.attrs["stages"] = stages
    if not n:
        return 0
    cur = current_inputs(g, upstream)
    rec = _read_str(g, f"inputs/{stage}", n)
    st = g[f"status/{stage}"][:]
    from .layout import put_many

    stale_idx, inputs = [], {}
    for i in range(n):
        if rec[i] == cur[i]:
            continue
        if st[i] == OK and not legacy:  # legacy: a store written before inputs were recorded, taken as current
            stale_idx.append(i)
        inputs[i] = cur[i]
    stale = len(stale_idx)
    put_many(g, f"status/{stage}", {i: PENDING for i in stale_idx})  # per shard, under its lock
    put_many(g, f"errors/{stage}", {i: "" for i in stale_idx})
    put_many(g, f"inputs/{stage}", inputs)
    if legacy and (st == OK).any():
        log.warning("%s: store written before input digests were recorded; its %d ok objects are taken as "
                    "current (rerun with --force to be sure)", stage, int((st == OK).sum()))
    if stale:
        log.warning("%s: %d objects are stale (their %s changed) and are recomputed", stage, stale,
                    " / ".join(upstream))
    return stale


def stage_lineage(g) -> dict[str, Any]:
    """{stage: stale count or None} for every stage of the store."""
    out: dict[str, Any] = {}
    for stage in dict(g.attrs.get("stages", {})):
        m = stale_mask(g, stage)
        out[stage] = None if m is None else int(m.sum())
    return out
