"""Options that set one key of a dict-valued recipe config field, declared once per recipe.

A recipe config class lists them in its ``SUBS`` class variable (option name → ``Sub``);
``t2s-train``'s options (``t2s_train._cli_util.recipe_options``) and the pipeline's step kinds
(``t2s_train.steps.training_kind``) both read them with ``subs_of``. No torch here: the command lines
import this module at start-up.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True)
class Sub:
    """``--<name>`` sets ``config.<field>[<key>]`` (``--ch`` sets ``model["ch"]``), merged over the preset's
    dict; unset, the key keeps the preset's value. ``type``: int, float or str."""

    field: str
    key: str
    type: type
    help: str


def subs_of(config: type) -> dict[str, Sub]:
    """The ``SUBS`` of a recipe config class (none: {})."""
    return dict(getattr(config, "SUBS", None) or {})


def apply_subs(subs: dict[str, Sub], kw: dict[str, Any]) -> dict[str, Any]:
    """``kw`` (config keyword arguments) with each sub option given in it (not None) moved into its dict
    field: ``{"ch": 32}`` → ``{"model": {"ch": 32}}``, over any ``model`` dict already in ``kw``."""
    out = {k: v for k, v in kw.items() if k not in subs}
    for name, sub in subs.items():
        v = kw.get(name)
        if v is not None:
            out[sub.field] = {**(out.get(sub.field) or {}), sub.key: v}
    return out
