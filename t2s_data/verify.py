"""`t2s-data verify`: read every chunk of a store, list the damaged objects and mark them for recomputing.

The checks themselves (checksums, missing chunks, unreadable metadata) are ``t2s_data.integrity``.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from .integrity import Damage, _path_stage, _status, damaged_objects, metadata_damage
from .status_codes import OK


def verify_store(location, mark: bool = True) -> dict[str, Any]:
    """Read every chunk of a store (`t2s-data verify`): the damaged objects per stage. With ``mark``,
    a damaged object's status becomes failed with the reason ("damaged: …"), and a node whose
    zarr.json does not parse is removed (local stores), so the stage's next run recomputes them."""
    import shutil
    from pathlib import Path

    from .errors import StoreError
    from .store import FAILED, as_location, is_url, open_store

    location = as_location(location)
    meta = metadata_damage(location)
    removed: list[str] = []
    if meta and mark and not is_url(location):
        for rel, _ in meta:
            shutil.rmtree(Path(location) / rel)
            removed.append(rel)
    if meta and not removed:
        where = ", ".join(f"{rel} ({why})" for rel, why in meta)
        raise StoreError(f"store {location} has unreadable metadata: {where}; run `t2s-data verify {location}` "
                         "(without --check-only) to remove those nodes, then rerun their stages")
    g = open_store(location, "r+" if mark else "r", check=False)
    n = int(g.attrs["objects"])
    ids = [str(x) for x in g["ids"][:]] if n else []
    try:
        dmg = damaged_objects(g, read=True)
    except Exception as exc:
        raise StoreError(f"store {location} is damaged beyond per-object repair ({type(exc).__name__}: {exc}); "
                         "rebuild it with --force") from None
    stages = dict(g.attrs.get("stages", {}))
    for rel, why in meta:  # the node is gone: every object its stage had finished must be redone
        s = _path_stage(rel)
        if s in stages:
            if f"status/{s}" in g:
                st, _ = _status(g, s, n)
                dmg += [Damage(s, int(i), rel, why) for i in np.flatnonzero(st == OK)]
            else:
                dmg += [Damage(s, i, rel, why) for i in range(n)]
    objects: dict[str, list[dict[str, Any]]] = {}
    for d in dmg:
        objects.setdefault(d.stage, []).append({"id": ids[d.index] if d.index < len(ids) else str(d.index),
                                                "index": d.index, "array": d.array, "reason": d.reason})
    marked = 0
    if mark:
        from .layout import put
        from .store import ensure_stage_arrays

        for s, items in objects.items():
            ensure_stage_arrays(g, s, n)
            for i in sorted({it["index"] for it in items}):
                why = next(it for it in items if it["index"] == i)
                put(g, f"errors/{s}", i, f"damaged: {why['array']}: {why['reason']}; rerun the stage to recompute it")
                put(g, f"status/{s}", i, FAILED)
                marked += 1
    if mark and (marked or removed):
        from .layout import consolidate

        consolidate(g)  # the consolidated copy (for other tools) must not list removed nodes
    return {"store": str(location), "objects": n, "damaged": objects,
            "metadata": [{"node": rel, "reason": why} for rel, why in meta], "removed": removed, "marked": marked,
            "ok": not objects and not meta}
