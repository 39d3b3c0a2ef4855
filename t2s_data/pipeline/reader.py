"""Reading a pipeline file: TOML → variables substituted → paths resolved → every step's config built
and the whole file checked (unknown kind or option, missing variable or input, a store holding
another config), each problem with its line and fix, before anything runs.
"""

from __future__ import annotations

import difflib
import os
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ..errors import T2SError
from .registry import COMMON_OPTIONS, available, get_kind, has_kind, kinds_writing
from .vocabulary import Opt, PipelineError, StepKind, safe_state

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    try:
        import tomli as tomllib  # type: ignore[no-redef]
    except ModuleNotFoundError:
        tomllib = None  # type: ignore[assignment]


# ---------------------------------------------------------------------------------------------------
# Reading a pipeline file


@dataclass
class Step:
    index: int  # 1-based
    kind: StepKind
    config: Any
    label: str
    line: int
    fail_on_object_errors: bool = False
    workers: int | None = None

    @property
    def title(self) -> str:
        return f"step {self.index} ({self.label}, line {self.line})"


@dataclass
class Pipeline:
    path: Path
    base: Path  # relative paths of the file are relative to this folder
    vars: dict[str, Any]
    steps: list[Step]
    description: str = ""

    @property
    def state_path(self) -> Path:
        return self.base / f".t2s-pipeline-{self.path.stem}.json"


_VAR_RE = re.compile(r"\$\{([A-Za-z_][A-Za-z0-9_]*)\}")
_KEY_RE = re.compile(r"""^\s*(?:"([^"]+)"|'([^']+)'|([A-Za-z0-9_-]+))\s*=""")
_HEADER_RE = re.compile(r"^\s*\[(\[)?\s*([A-Za-z0-9_.\-\"' ]+?)\s*\]")


@dataclass
class _Lines:
    """Line numbers (1-based) of tables and keys, found in the TOML text."""

    steps: list[int] = field(default_factory=list)
    step_keys: list[dict[str, int]] = field(default_factory=list)
    vars: dict[str, int] = field(default_factory=dict)
    top: dict[str, int] = field(default_factory=dict)

    @classmethod
    def scan(cls, text: str) -> "_Lines":
        out, section = cls(), "top"
        for no, line in enumerate(text.splitlines(), 1):
            if line.lstrip().startswith("#"):
                continue
            h = _HEADER_RE.match(line)
            if h:
                name = h.group(2).strip()
                if h.group(1) and name == "step":
                    out.steps.append(no)
                    out.step_keys.append({})
                    section = "step"
                else:
                    section = "vars" if name == "vars" else "other"
                    out.top.setdefault(name.split(".")[0], no)
                continue
            k = _KEY_RE.match(line)
            if k:
                key = next(g for g in k.groups() if g)
                if section == "step":
                    out.step_keys[-1].setdefault(key, no)
                elif section == "vars":
                    out.vars.setdefault(key, no)
                elif section == "top":
                    out.top.setdefault(key, no)
        return out

    def step_line(self, i: int, key: str | None = None) -> int:
        if i >= len(self.steps):
            return 0
        return self.step_keys[i].get(key, self.steps[i]) if key else self.steps[i]


def parse_set(items: list[str] | tuple[str, ...]) -> dict[str, Any]:
    """``["root=/data", "limit=4"]`` -> ``{"root": "/data", "limit": 4}`` (TOML scalars typed, else strings)."""
    out: dict[str, Any] = {}
    for item in items:
        key, sep, value = item.partition("=")
        key = key.strip()
        if not sep or not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*", key):
            raise PipelineError(f"--set {item!r}: expected NAME=VALUE, e.g. --set root=/data/ActiveDataset")
        out[key] = _scalar(value.strip())
    return out


def _scalar(text: str) -> Any:
    try:
        v = tomllib.loads(f"v = {text}")["v"]
    except Exception:
        return text
    return v if isinstance(v, (bool, int, float)) else text


def _substitute(value: Any, variables: dict[str, Any], missing: set[str]) -> Any:
    if isinstance(value, str):
        m = _VAR_RE.fullmatch(value)
        if m:  # the whole string is one variable: keep its type (an int stays an int)
            name = m.group(1)
            if name not in variables:
                missing.add(name)
                return value
            return variables[name]

        def repl(m: re.Match) -> str:
            if m.group(1) not in variables:
                missing.add(m.group(1))
                return m.group(0)
            return str(variables[m.group(1)])

        return _VAR_RE.sub(repl, value)
    if isinstance(value, list):
        return [_substitute(v, variables, missing) for v in value]
    if isinstance(value, dict):
        return {k: _substitute(v, variables, missing) for k, v in value.items()}
    return value


def _resolve_vars(raw: dict[str, Any], overrides: dict[str, Any]) -> tuple[dict[str, Any], dict[str, set[str]]]:
    """Variables with overrides, each ``${other}`` inside substituted; the missing names per variable."""
    values = {**raw, **overrides}
    missing: dict[str, set[str]] = {}
    for _ in range(len(values) + 1):
        changed = False
        for k, v in values.items():
            miss: set[str] = set()
            new = _substitute(v, {n: x for n, x in values.items() if n != k}, miss)
            if new != v:
                values[k], changed = new, True
            if miss:
                missing[k] = miss
        if not changed:
            break
    for k, v in values.items():
        if isinstance(v, str) and _VAR_RE.search(v) and k not in missing:
            missing[k] = set(_VAR_RE.findall(v))  # a cycle
    return values, missing


def _coerce(value: Any, opt: Opt, base: Path) -> Any:
    t = opt.type
    if t == "path":
        if not isinstance(value, str):
            raise ValueError(f"a path (string) expected, got {value!r}")
        if "://" in value:  # an fsspec URL (a store location, docs/stores.md): kept as given
            return value.rstrip("/") if not value.endswith("://") else value
        p = Path(value).expanduser()
        return Path(os.path.normpath(p if p.is_absolute() else base / p))
    if t == "bool":
        if isinstance(value, str) and value.lower() in ("true", "false"):
            return value.lower() == "true"
        if not isinstance(value, bool):
            raise ValueError(f"true or false expected, got {value!r}")
        return value
    if t == "int":
        if isinstance(value, str) and re.fullmatch(r"[+-]?\d+", value.strip()):
            return int(value)
        if isinstance(value, bool) or not isinstance(value, int):
            raise ValueError(f"an integer expected, got {value!r}")
        return value
    if t == "float":
        if isinstance(value, str):
            try:
                return float(value)
            except ValueError:
                pass
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ValueError(f"a number expected, got {value!r}")
        return float(value)
    if t in ("list", "paths"):
        if isinstance(value, str):
            value = [v.strip() for v in value.split(",") if v.strip()]
        if not isinstance(value, list):
            raise ValueError(f"a list expected, got {value!r}")
        return [_coerce(v, Opt("path"), base) for v in value] if t == "paths" else value
    if not isinstance(value, str):
        raise ValueError(f"a string expected, got {value!r}")
    return value


def _close(name: str, choices) -> str:
    m = difflib.get_close_matches(name, list(choices), n=1)
    return f" (did you mean {m[0]!r}?)" if m else ""


def load(path: Path, overrides: dict[str, Any] | None = None, check_conflicts: bool = True) -> Pipeline:
    """Read and check a whole pipeline file; PipelineError lists every problem, each with its line and fix.

    ``check_conflicts=False`` (``pipeline status``) leaves a store holding another config to the
    step's state ("conflict") instead of refusing the file.
    """
    path = Path(path).expanduser().absolute()
    if tomllib is None:
        raise PipelineError("reading pipeline files on Python 3.10 needs tomli: `pip install tomli`")
    try:
        text = path.read_text()
    except OSError as exc:
        raise PipelineError(f"cannot read pipeline file {path} ({exc.strerror or exc})") from None
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise PipelineError(f"{path} is not valid TOML: {exc}") from None
    lines = _Lines.scan(text)
    overrides = dict(overrides or {})
    errors: list[str] = []
    where = lambda no: f"{path.name}:{no}" if no else path.name  # noqa: E731

    for key in doc:
        if key not in ("vars", "step", "description"):
            errors.append(f"{where(lines.top.get(key, 0))}: unknown top-level key {key!r}{_close(key, ['vars', 'step'])}; "
                          "a pipeline holds `description`, a vars table and step tables")
    raw_vars = doc.get("vars", {})
    if not isinstance(raw_vars, dict):
        raise PipelineError(f"{where(lines.top.get('vars', 0))}: `vars` must be a table")
    referenced = set(_VAR_RE.findall(text))
    for k in overrides:
        if k not in raw_vars and k not in referenced:
            errors.append(f"--set {k}=…: the pipeline has no variable {k!r}{_close(k, list(raw_vars) + list(referenced))}; "
                          f"its variables: {', '.join(sorted(set(raw_vars) | referenced)) or 'none'}")
    variables, var_missing = _resolve_vars(raw_vars, overrides)
    for k, miss in var_missing.items():
        for m in sorted(miss):
            errors.append(f"{where(lines.vars.get(k, 0))}: variable {k!r} uses ${{{m}}}, which is not defined; "
                          f"add `{m} = ...` to the vars table or run with --set {m}=VALUE")
    base = path.parent
    if "workdir" in variables and not var_missing.get("workdir"):
        wd = Path(str(variables["workdir"])).expanduser()
        base = Path(os.path.normpath(wd if wd.is_absolute() else path.parent / wd))

    raw_steps = doc.get("step", [])
    if not isinstance(raw_steps, list) or not raw_steps:
        errors.append(f"{path.name}: no steps; add step tables (double-bracketed `step`) with `stage = \"...\"` "
                      f"(available: {', '.join(available())})")
        raw_steps = []
    steps: list[Step] = []
    for i, raw in enumerate(raw_steps):
        no = lines.step_line(i)
        stage = raw.get("stage")
        if not isinstance(stage, str):
            errors.append(f"{where(no)}: step {i + 1} has no `stage = \"...\"` (available: {', '.join(available())})")
            continue
        if not has_kind(stage):
            errors.append(f"{where(lines.step_line(i, 'stage'))}: step {i + 1}: unknown stage {stage!r}"
                          f"{_close(stage, available())}; available: {', '.join(available())}")
            continue
        try:
            kind = get_kind(stage)
        except T2SError as exc:
            errors.append(f"{where(lines.step_line(i, 'stage'))}: step {i + 1}: {exc}")
            continue
        specs = kind.option_specs()
        allowed = {**specs, **COMMON_OPTIONS}
        label = raw.get("name") if isinstance(raw.get("name"), str) else stage
        title = f"step {i + 1} ({label})"
        opts: dict[str, Any] = {}
        bad = False
        for key, value in raw.items():
            kno = lines.step_line(i, key)
            if key not in allowed:
                errors.append(f"{where(kno)}: {title}: unknown option {key!r}{_close(key, allowed)}; "
                              f"{stage} accepts {', '.join(sorted(specs))}")
                bad = True
                continue
            miss: set[str] = set()
            value = _substitute(value, variables, miss)
            for m in sorted(miss):
                errors.append(f"{where(kno)}: {title}: option {key!r} uses ${{{m}}}, which is not defined; "
                              f"run with --set {m}=VALUE (or add `{m} = ...` to the vars table)")
            if miss:
                bad = True
                continue
            try:
                opts[key] = _coerce(value, allowed[key], base)
            except ValueError as exc:
                errors.append(f"{where(kno)}: {title}: option {key!r}: {exc}")
                bad = True
        for key, spec in specs.items():
            if spec.required and key not in opts and key not in raw:
                errors.append(f"{where(no)}: {title}: option {key!r} is required")
                bad = True
        if not kind.data and "fail_on_object_errors" in raw:
            errors.append(f"{where(lines.step_line(i, 'fail_on_object_errors'))}: {title}: fail_on_object_errors "
                          f"applies to per-object data stages, not to {stage}")
        if bad:
            continue
        common = {k: opts.pop(k) for k in list(opts) if k in COMMON_OPTIONS}
        try:
            cfg = kind.build(dict(opts))
        except T2SError as exc:
            errors.append(f"{where(no)}: {title}: {exc}")
            continue
        except (TypeError, ValueError) as exc:
            errors.append(f"{where(no)}: {title}: cannot build its config: {exc}")
            continue
        steps.append(Step(i + 1, kind, cfg, label, no, bool(common.get("fail_on_object_errors", False)),
                          common.get("workers")))

    if not errors:
        errors += _check_inputs(steps, path.name, check_conflicts)
    if errors:
        raise PipelineError(f"pipeline {path} cannot run ({len(errors)} problem{'s' * (len(errors) > 1)}, "
                            "nothing was run):\n  " + "\n  ".join(errors))
    return Pipeline(path, base, variables, steps, str(doc.get("description", "")))


def _check_inputs(steps: list[Step], fname: str, check_conflicts: bool = True) -> list[str]:
    """Every need exists or is produced by an earlier step; no store holds another config."""
    errors: list[str] = []
    produced: dict[tuple, Step] = {}
    unfinished: set[tuple] = set()  # produced by an earlier step that is not done yet
    for s in steps:
        needs = s.kind.needs(s.config)
        for r in needs:
            if any(k in produced for k in r.keys()) or r.exists():
                continue
            kinds = " or ".join(repr(k) for n in r.name.split("|") for k in (kinds_writing(n) or [n]))
            hint = {"stage": f"add a step with stage = {kinds} writing store = \"{r.path}\" before it, "
                             "or point this step's store at a store that has it",
                    "run": f"add the training step ({', '.join(k for k in available() if k.startswith('train-'))}) "
                           "with out = that folder before it, or point this option at an existing run",
                    "dir": "fix the path or set the variable that holds it, e.g. --set root=/data/...",
                    }.get(r.kind, "create it, or add a step that writes it before this one")
            errors.append(f"{fname}:{s.line}: {s.title}: needs {r.describe()}, which does not exist and no earlier "
                          f"step produces; {hint}")
        depends_on_unfinished = any(k in unfinished for r in needs for k in r.keys())
        st = None
        if not depends_on_unfinished:
            st = safe_state(s)
            if st.state == "conflict" and check_conflicts:
                errors.append(f"{fname}:{s.line}: {s.title}: {st.detail}; change this step's options back, or use "
                              "another store / out folder (e.g. --set workdir=...)")
        for r in s.kind.produces(s.config):
            key = (r.kind, str(r.path), r.name)
            produced[key] = s
            if depends_on_unfinished or st is None or st.state != "done":
                unfinished.add(key)
    return errors
