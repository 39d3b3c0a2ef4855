"""Declarative pipelines: an ordered list of registered steps read from a TOML file, checked whole, run in order.

A pipeline file (``pipelines/*.toml``, docs/cli.md "t2s-data pipeline") holds ``[vars]`` with
defaults and ``[[step]]`` tables, each ``stage = "<registered step kind>"`` plus that kind's
options. ``load`` reads it, substitutes ``${var}`` (``--set`` overrides), resolves relative paths
against the ``workdir`` var (itself relative to the file's folder) or, without one, the file's
folder, builds every step's frozen config and checks the whole file (unknown stage or option,
missing variable, missing input, a store holding another config) before anything runs. ``run``
runs the steps in order, skips finished ones and stops at the first failing step.

The modules, one concept each: ``vocabulary`` (Resource, StepState, Opt, StepKind), ``registry``
(step kinds: built-in and from the ``t2s.steps`` entry points), ``reader`` (``load``), ``runner``
(``run``, ``status``) and ``builtin`` (the data floor's own kinds). docs/extending.md shows a plugin.
"""

from __future__ import annotations

from .builtin import register_builtins
from .reader import Pipeline, Step, load, parse_set
from .registry import (COMMON_OPTIONS, available, data_stage_kind, describe_kinds, get_kind, has_kind, kinds_writing,
                       register, register_data_stage)
from .runner import PipelineResult, StepOutcome, run, status
from .vocabulary import (Opt, PipelineError, Resource, StepKind, StepState, build_from_dataclass, data_stage_state,
                         normalise, opt_type, options_from_dataclass, resolve, safe_state, store_attrs, store_loc)

register_builtins()

__all__ = ["COMMON_OPTIONS", "Opt", "Pipeline", "PipelineError", "PipelineResult", "Resource", "Step", "StepKind",
           "StepOutcome", "StepState", "available", "build_from_dataclass", "data_stage_kind", "data_stage_state", "describe_kinds",
           "get_kind", "has_kind", "kinds_writing", "load", "normalise", "opt_type", "options_from_dataclass", "parse_set",
           "register", "register_data_stage", "resolve", "run", "safe_state", "status", "store_attrs", "store_loc"]
