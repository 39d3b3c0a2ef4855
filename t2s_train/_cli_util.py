"""The CLI boundary of t2s-train / t2s-eval: typed errors in red with exit 2, Ctrl-C with 130."""

from __future__ import annotations

import functools
import logging


SIMULATE_HELP = ("objects without stored grasps/charts get their 50 grasps simulated in pybullet on first use "
                 "(render-touch + charts run in memory, nothing written to the store); default: refused")
TOUCH_CNN_HELP = "TouchCNN run predicting the charts of on-the-fly grasps (default: the store's charts checkpoint)"
TOUCH_POINTS_HELP = ("touch points voxelised by the fusion decoder (and fitted by refinement): charts = sampled on "
                     "the TouchCNN's predicted charts, what a robot has at test time; oracle = the ground-truth "
                     "contact patches, an upper bound (t2s_train.data.TOUCH_POINTS)")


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
# The options every `t2s-train` command shares, derived from the Trainer's config dataclass


class CliExtras:
    """What ``recipe_options`` hands a command: the Trainer options given on the command line, the
    values of a ``--config FILE.toml``, and ``--print-config``. ``finish(cfg)`` applies them."""

    def __init__(self, training: dict, file_values: dict, explicit: set, print_config: bool, file=None):
        self.training, self.file_values, self.explicit = training, file_values, explicit
        self.print_config, self.file = print_config, file

    def finish(self, cfg):
        """``cfg`` with the file's values (where the option was not given on the command line) and the
        Trainer options applied, validated; with --print-config, printed as TOML and the command ends."""
        import dataclasses

        import typer

        from .errors import ConfigError

        names = {f.name for f in dataclasses.fields(cfg)}
        unknown = sorted(set(self.file_values) - names)
        if unknown:
            raise ConfigError(f"--config {self.file}: unknown option(s) {', '.join(unknown)}; "
                              f"{type(cfg).__name__} has {', '.join(sorted(names))}")
        now = cfg.to_dict()
        upd = {k: ({**now[k], **v} if isinstance(v, dict) and isinstance(now.get(k), dict) else v)
               for k, v in self.file_values.items() if k not in self.explicit}
        upd.update(self.training)
        if upd:
            cfg = type(cfg).from_dict({**now, **upd})
        cfg.validate()
        if self.print_config:
            import sys

            sys.stdout.write(to_toml(cfg.to_dict()))
            raise typer.Exit(0)
        return cfg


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


def recipe_options(fn):
    """Give a `t2s-train` command the Trainer's options (``--precision``, ``--ema``, ``--grad-clip``,
    ``--grad-accum``, ``--warmup-steps``, ``--lr-decay``, ``--lr-min-ratio``, ``--keep-last``,
    ``--loader-workers``, ``--tensorboard/--no-tensorboard``: one per field of
    ``t2s_train.trainer.TrainingOptions``, whose defaults and help are the only copy) and
    ``--print-config``; its ``--config`` takes a preset name or a TOML file (keys = the recipe
    config's fields, ``preset`` = the preset; options given on the command line win). The command
    receives them as ``cli`` (``CliExtras``)."""
    import dataclasses
    import inspect
    from typing import Optional

    import typer

    from .trainer import TrainingOptions

    sig = inspect.signature(fn)
    own = [p for p in sig.parameters.values() if p.name != "cli"]
    fields = dataclasses.fields(TrainingOptions)
    added = []
    for f in fields:
        flag = "--" + f.name.replace("_", "-")
        decls = [f"{flag}/--no-{flag[2:]}"] if isinstance(f.default, bool) else [flag]
        added.append(inspect.Parameter(
            f.name, inspect.Parameter.KEYWORD_ONLY, annotation=Optional[type(f.default)],
            default=typer.Option(None, *decls, help=f"{f.metadata['help']} (default: the preset's, else {f.default})",
                                 rich_help_panel="Training (every recipe)")))
    added.append(inspect.Parameter("print_config", inspect.Parameter.KEYWORD_ONLY, annotation=bool,
                                   default=typer.Option(False, "--print-config",
                                                        help="print the run's full config as TOML and exit",
                                                        rich_help_panel="Training (every recipe)")))
    kinds = [p.replace(kind=inspect.Parameter.KEYWORD_ONLY) for p in own]
    defaults = {p.name: getattr(p.default, "default", p.default) for p in own}

    @functools.wraps(fn)
    def wrapper(**kw):
        refuse_urls(kw)
        training = {f.name: kw.pop(f.name) for f in fields if f.name in kw}
        training = {k: v for k, v in training.items() if v is not None}
        print_config = bool(kw.pop("print_config", False))
        # given on the command line = not the option's default (a default typed out loses to the file)
        explicit = {n for n, v in kw.items() if n in defaults and v != defaults[n]}
        file_values, file = {}, None
        preset = kw.get("config")
        if isinstance(preset, str) and preset.endswith(".toml"):
            from pathlib import Path

            from t2s_data.pipeline.reader import tomllib

            from .errors import ConfigError

            file = Path(preset).expanduser()
            try:
                file_values = tomllib.loads(file.read_text())
            except (OSError, ValueError) as exc:
                raise ConfigError(f"--config {file}: cannot read it as TOML ({exc})") from None
            default = sig.parameters["config"].default
            kw["config"] = file_values.pop("preset", getattr(default, "default", "tiny"))
        return fn(cli=CliExtras(training, file_values, explicit, print_config, file), **kw)

    wrapper.__signature__ = sig.replace(parameters=[*kinds, *added])
    return wrapper
