"""Entry points: the one way packages (t2s_train, a user's plugin) extend t2s.

Groups (declared in a package's pyproject.toml, ``[project.entry-points."<group>"]``):

- ``t2s.datasets``: ``<reader name> = "module:ReaderClass"`` (``t2s-data sdf --dataset <name>``);
- ``t2s.stages``: ``<command name> = "module:function"``, a Typer command function added to ``t2s-data``;
- ``t2s.steps``: ``<kind name> = "module:attribute"``, a pipeline ``StepKind`` (or a function returning one).

Listing reads installed packages' metadata only; nothing is imported until it is used.
"""

from __future__ import annotations

from importlib import metadata
from typing import Any

GROUPS = ("t2s.datasets", "t2s.stages", "t2s.steps")
_CACHE: dict[str, dict[str, Any]] = {}


def entry_points(group: str) -> dict[str, metadata.EntryPoint]:
    """Name → entry point of ``group`` over the installed distributions (read once per process)."""
    if group not in _CACHE:
        eps = metadata.entry_points(group=group)
        _CACHE[group] = {ep.name: ep for ep in sorted(eps, key=lambda e: e.name)}
    return _CACHE[group]


def refresh() -> None:
    """Forget what was read (after installing a package into the running interpreter's environment)."""
    _CACHE.clear()
