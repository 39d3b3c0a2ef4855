"""The CLI boundary of t2s-train / t2s-eval: typed errors in red with exit 2, Ctrl-C with 130."""

from __future__ import annotations

import dataclasses
import functools
import logging
import types
import typing
from collections.abc import Callable, Iterable
from pathlib import Path
from typing import Any

from .choices import TOUCH_POINTS_HELP  # noqa: F401  (re-exported: the help of every --touch-points)
from .subs import Sub, apply_subs, subs_of

SIMULATE_HELP = ("objects without stored grasps/charts get their 50 grasps simulated in pybullet on first use "
                 "(render-touch + charts run in memory, nothing written to the store); default: refused")
TOUCH_CNN_HELP = "TouchCNN run predicting the charts of on-the-fly grasps (default: the store's charts checkpoint)"


def simulate_config(simulate_missing: bool, touch_cnn, ground_truth: bool) -> dict | None:
    """The SimulateConfig dict of the --simulate-missing / --touch-cnn / --ground-truth-charts options (None: off)."""
    if not simulate_missing:
        if touch_cnn is not None or ground_truth:
            from .errors import ConfigError

            raise ConfigError("--touch-cnn / --ground-truth-charts apply to --simulate-missing; add it")
        return None
    return {"touch_cnn": None if touch_cnn is None else str(touch_cnn.expanduser().absolute()),
            "ground_truth": bool(ground_truth)}


def guarded(fn):
    """t2s_data.ui.cli_boundary for training commands, with warning-level logging."""
    from t2s_data.ui import cli_boundary

    inner = cli_boundary("checkpoints are kept")(fn)

    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        logging.basicConfig(level=logging.WARNING, format="%(message)s")
        return inner(*args, **kwargs)

    return wrapper


# ---------------------------------------------------------------------------------------------------
# The options of a `t2s-train` command, derived from its recipe config dataclass

SHORT = {"store": "-s", "out": "-o"}  # short flags of every command
TRAINING_PANEL = "Training (every recipe)"
THREADS_HELP = "torch CPU threads (default: torch's; 1 on a busy machine)"


def option_type(hint: Any) -> Any:
    """The command-line type of a config field's annotation: int, float, str, bool, Path or a fixed-size
    tuple of int / float / str (also as ``X | None``); None for the others (dicts: set with ``--config
    FILE.toml``)."""
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        args = [a for a in typing.get_args(hint) if a is not type(None)]
        return option_type(args[0]) if len(args) == 1 else None
    if origin is tuple:
        args = typing.get_args(hint)
        ok = args and Ellipsis not in args and all(a in (int, float, str) for a in args)
        return tuple[args] if ok else None
    return hint if hint in (int, float, str, bool, Path) else None


def _required(f: dataclasses.Field) -> bool:
    return f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING


def _shown(v: Any) -> str:
    if isinstance(v, bool):
        return "on" if v else "off"
    if v is None:
        return "none"
    if isinstance(v, float):
        return f"{v:g}"
    if isinstance(v, (tuple, list)):
        return " ".join(_shown(x) for x in v)
    return str(v)


def default_text(values: dict[str, Any]) -> str:
    """``default: V`` when every preset gives the same value (``values``: {preset: value}), else
    ``default: the preset's: tiny V1, paper V2``."""
    if len({repr(v) for v in values.values()}) == 1:
        return f"default: {_shown(next(iter(values.values())))}"
    return "default: the preset's: " + ", ".join(f"{p} {_shown(v)}" for p, v in values.items())


@dataclasses.dataclass(frozen=True)
class RecipeSpec:
    """A ``t2s-train`` command's recipe config class, its preset names and ``Sub`` options."""

    config: type
    presets: tuple[str, ...]
    subs: dict[str, Sub]

    def fields(self) -> dict[str, dataclasses.Field]:
        return {f.name: f for f in dataclasses.fields(self.config)}

    def options(self) -> dict[str, Any]:
        """{field name: its command-line type} of the fields that are options (all but ``preset`` and
        the dict-valued ones)."""
        hints = typing.get_type_hints(self.config)
        out = {}
        for name in self.fields():
            t = option_type(hints[name])
            if name != "preset" and t is not None:
                out[name] = t
        return out

    def required(self) -> list[str]:
        return [n for n, f in self.fields().items() if _required(f)]

    def coerce(self, name: str, value: Any, where: str) -> Any:
        """A value of field ``name`` read from a TOML file (``where``), as the field's type (a list as a
        tuple, a string as an absolute Path, an int as a float); ConfigError when it has another type."""
        from .errors import ConfigError

        hint = typing.get_type_hints(self.config)[name]
        t = option_type(hint)
        if t is None:
            dict_field = dict in (typing.get_origin(hint), hint) or any(
                dict in (typing.get_origin(a), a) for a in typing.get_args(hint))
            if dict_field and not isinstance(value, dict):
                raise ConfigError(f"{where}: {name} must be a table ([{name}]), got {value!r}")
            return value
        if t is Path and isinstance(value, str):
            return Path(value).expanduser().absolute()
        if typing.get_origin(t) is tuple and isinstance(value, list):
            kinds = typing.get_args(t)
            items = tuple(_as(v, a) for v, a in zip(value, kinds))
            if len(value) == len(kinds) and all(_is(v, a) for v, a in zip(items, kinds)):
                return items
        elif _is(_as(value, t), t):
            return _as(value, t)
        shown = t.__name__ if isinstance(t, type) else " ".join(a.__name__ for a in typing.get_args(t))
        raise ConfigError(f"{where}: {name} must be {shown}, got {value!r}")


def _is(v: Any, t: type) -> bool:
    return isinstance(v, t) and (t is bool or not isinstance(v, bool))  # true is not an int here


def _as(v: Any, t: type) -> Any:
    return float(v) if t is float and _is(v, int) else v  # TOML's 1 for a float field


class CliExtras:
    """What ``recipe_options`` hands a command: the preset, the options given on the command line, the
    values of a ``--config FILE.toml``, ``--threads`` and ``--print-config``; ``config()`` makes the
    recipe config of them."""

    def __init__(self, spec: RecipeSpec, preset: str, values: dict[str, Any], file_values: dict[str, Any],
                 threads: int | None, print_config: bool):
        self.spec, self.preset, self.values, self.file_values = spec, preset, values, file_values
        self.threads, self.print_config = threads, print_config

    def config(self, **extra: Any) -> Any:
        """The recipe config: the preset's (``for_preset``), updated by the file's values, updated by the
        command line's and ``extra`` (the command's own options as config fields; None = not given),
        validated. Tables update a dict-valued field key by key. With --print-config it is printed as
        TOML (a valid ``--config`` file) and the command ends; else ``--threads`` is applied."""
        import typer

        over: dict[str, Any] = dict(self.file_values)
        given = {**self.values, **{k: v for k, v in extra.items() if v is not None}}
        for name, v in apply_subs(self.spec.subs, given).items():  # a sub option as a one-key table of its field
            if isinstance(v, dict) and isinstance(over.get(name), dict):
                over[name] = {**over[name], **v}
            else:
                over[name] = v
        tables = [k for k, v in over.items() if isinstance(v, dict)]
        if tables:  # a table updates the preset's dict key by key, however for_preset treats that dict
            base = self.spec.config.for_preset(self.preset, **{k: v for k, v in over.items() if k not in tables})
            over.update({k: {**(getattr(base, k) or {}), **over[k]} for k in tables})
        cfg = self.spec.config.for_preset(self.preset, **over)
        cfg.validate()
        if self.print_config:
            import sys

            sys.stdout.write(to_toml(cfg.to_dict()))
            raise typer.Exit(0)
        if self.threads:
            import torch

            torch.set_num_threads(self.threads)
        return cfg


def read_config_file(spec: RecipeSpec, file: Path) -> tuple[str | None, dict[str, Any]]:
    """(its ``preset``, its other values as the fields' types) of a ``--config FILE.toml``."""
    from t2s_data.pipeline.reader import tomllib

    from .errors import ConfigError

    try:
        values = tomllib.loads(file.read_text())
    except (OSError, ValueError) as exc:
        raise ConfigError(f"--config {file}: cannot read it as TOML ({exc})") from None
    preset = values.pop("preset", None)
    if preset is not None and not isinstance(preset, str):
        raise ConfigError(f"--config {file}: preset must be a preset name, got {preset!r}")
    names = spec.fields()
    unknown = sorted(set(values) - set(names))
    if unknown:
        raise ConfigError(f"--config {file}: unknown option(s) {', '.join(unknown)}; "
                          f"{spec.config.__name__} has {', '.join(sorted(names))}")
    return preset, {k: spec.coerce(k, v, f"--config {file}") for k, v in values.items()}


def to_toml(d: dict) -> str:
    """A config dict as TOML (None values as comments; nested dicts as tables)."""
    import json

    def value(v):
        if isinstance(v, bool):
            return "true" if v else "false"
        if isinstance(v, (int, float)):
            return repr(v)
        if isinstance(v, (list, tuple)):
            return "[" + ", ".join(value(x) for x in v) + "]"
        return json.dumps(str(v))

    def table(d: dict, prefix: str) -> list[str]:
        lines, subs = [], []
        for k, v in d.items():
            if isinstance(v, dict):
                subs.append((k, v))
            elif v is None:
                lines.append(f"# {k} = (unset)")
            else:
                lines.append(f"{k} = {value(v)}")
        for k, v in subs:
            lines += ["", f"[{prefix}{k}]", *table(v, f"{prefix}{k}.")]
        return lines

    return "\n".join(table(d, "")) + "\n"


def refuse_urls(options: dict) -> None:
    """ConfigError for a path option given as an fsspec URL: training reads local folders (the data stages
    take URLs). Typer has made it a Path already, which folds ``s3://b/x`` into ``s3:/b/x``: restored."""
    import re
    from pathlib import Path

    from .errors import ConfigError

    for name, v in options.items():
        if isinstance(v, Path) and re.match(r"^[A-Za-z][A-Za-z0-9+.-]*:/[^/]", str(v)):
            url = re.sub(r"^([A-Za-z][A-Za-z0-9+.-]*):/", r"\1://", str(v))
            raise ConfigError(f"--{name.replace('_', '-')} {url}: t2s-train reads a local store or run folder, not an "
                              "fsspec URL (the t2s-data stages take URLs); copy it to a local folder first "
                              f"(for S3: `aws s3 sync {url} ./local.zarr`) and give that")


def recipe_options(config: type, presets: Iterable[str], *, subs: dict[str, Sub] | None = None,
                   short: dict[str, str] | None = None) -> Callable:
    """Give a `t2s-train` command the options of its recipe config dataclass ``config``: one per field
    whose type is a scalar, bool, Path or fixed-size tuple (``--batch-size`` for ``batch_size``; bools
    as ``--x/--no-x``), its help the field's ``metadata["help"]`` (``t2s_train.trainer.option``) and its
    default "not given": the config is ``config.for_preset(preset, …)`` of the options given, so a
    default is written once, in the dataclass or the preset table; the help shows each preset's value
    (``presets``: the preset names). Fields without a default are required options; the Trainer's
    fields (``TrainingOptions``) are grouped in their own help panel. Besides: ``--config PRESET`` (the
    ``preset`` field) or ``--config FILE.toml`` (keys = the config's fields, tables update dict-valued
    fields such as ``model`` or ``unet``, ``preset`` = the preset; an option given on the command line
    wins over the file, the file over the preset), ``subs`` (options setting one key of a dict-valued
    field), ``--threads`` (when the config has no such field) and ``--print-config``. ``short``: short
    flags beyond ``SHORT``. The command receives ``cli`` (``CliExtras``) and its own parameters."""
    import inspect

    import typer

    from .trainer import training_fields

    spec = RecipeSpec(config, tuple(presets), {**subs_of(config), **(subs or {})})
    shorts = {**SHORT, **(short or {})}
    kw_only = inspect.Parameter.KEYWORD_ONLY
    fields = spec.fields()
    training = set(training_fields())
    refs = {p: config.for_preset(p, **{n: Path(n.upper()) for n in spec.required()}) for p in spec.presets}

    def param(name: str, t: Any, decls: list[str], help: str, required: bool = False, panel: str | None = None,
              choices: Iterable[str] | None = None):
        tup = typing.get_args(t) if typing.get_origin(t) is tuple else ()
        if choices:  # an enumerated option: typer shows <a|b|c> and refuses other values
            t = typing.Literal[tuple(choices)]
        metavar = None if choices else " ".join(a.__name__.upper() for a in tup) or None
        return inspect.Parameter(name, kw_only, annotation=t if required else t | None,
                                 default=typer.Option(... if required else None, *decls, help=help,
                                                      rich_help_panel=panel, metavar=metavar))

    required, recipe, train = [], [], []
    for name, t in spec.options().items():
        f = fields[name]
        flag = "--" + name.replace("_", "-")
        decls = [f"{flag}/--no-{flag[2:]}"] if t is bool else [flag]
        decls += [shorts[name]] if name in shorts else []
        help = f.metadata.get("help") or f"{config.__name__}.{name}"
        shown = default_text({p: getattr(cfg, name) for p, cfg in refs.items()})
        choices = f.metadata.get("choices")
        if _required(f):
            required.append(param(name, t, decls, help, required=True, choices=choices))
        elif name in training:
            train.append(param(name, t, decls, f"{help} ({shown})", panel=TRAINING_PANEL, choices=choices))
        else:
            recipe.append(param(name, t, decls, f"{help} ({shown})", choices=choices))
    for name, sub in spec.subs.items():
        shown = default_text({p: getattr(cfg, sub.field).get(sub.key) for p, cfg in refs.items()})
        recipe.append(param(name, sub.type, ["--" + name.replace("_", "-")],
                            f"{sub.help} ({sub.field}.{sub.key}; {shown})"))
    preset_default = fields["preset"].default
    choose = inspect.Parameter("config", kw_only, annotation=str, default=typer.Option(
        preset_default, "--config", "-c", help=f"preset ({' or '.join(spec.presets)}), or a FILE.toml of the "
        "config's fields (preset = one of those; an option given here wins over the file)"))
    if "threads" not in fields:
        recipe.append(param("threads", int, ["--threads"], THREADS_HELP))
    train.append(inspect.Parameter("print_config", kw_only, annotation=bool, default=typer.Option(
        False, "--print-config", help="print the run's full config as TOML (a --config file) and exit",
        rich_help_panel=TRAINING_PANEL)))
    derived = [*required, choose, *recipe, *train]

    def decorate(fn: Callable) -> Callable:
        own = [p.replace(kind=kw_only) for p in inspect.signature(fn).parameters.values() if p.name != "cli"]
        clash = {p.name for p in own} & {p.name for p in derived}
        if clash:
            raise TypeError(f"{fn.__name__}: parameters {sorted(clash)} are options of {config.__name__} already")
        own_names = [p.name for p in own]

        @functools.wraps(fn)
        def wrapper(**kw):
            refuse_urls(kw)
            mine = {k: kw.pop(k) for k in own_names}
            print_config = bool(kw.pop("print_config", False))
            threads = kw.pop("threads", None) if "threads" not in fields else None
            preset = kw.pop("config")
            values = {k: v.expanduser().absolute() if isinstance(v, Path) else v
                      for k, v in kw.items() if v is not None}
            file_values = {}
            if preset.endswith(".toml"):
                preset, file_values = read_config_file(spec, Path(preset).expanduser())
                preset = preset or preset_default
            if threads is not None and threads < 0:
                from .errors import ConfigError

                raise ConfigError(f"--threads must be ≥ 0, got {threads}")
            return fn(cli=CliExtras(spec, preset, values, file_values, threads, print_config), **mine)

        wrapper.__signature__ = inspect.Signature([*required, choose, *recipe, *own, *train])
        return wrapper

    return decorate
