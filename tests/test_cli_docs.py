"""The command lines as users meet them (issue 20, items 6 and 8): every command written in README.md
and docs/*.md exists with the options shown; enumerated options offer and check their choices;
``--version`` and shell completion on every entry point; render-view takes its config's fields."""

from __future__ import annotations

import re
import shlex
from importlib.metadata import version
from pathlib import Path

import pytest
import typer
from typer.testing import CliRunner

ROOT = Path(__file__).resolve().parents[1]
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md")), ROOT / "pipelines" / "README.md"]
PROGRAMS = ("t2s-data", "t2s-train", "t2s-eval", "t2s-reconstruct")


def _apps() -> dict[str, typer.Typer]:
    from t2s_data.cli import app as data
    from t2s_train.cli import app as train
    from t2s_train.eval_cli import app as evaluate
    from t2s_train.reconstruct import app as reconstruct

    return {"t2s-data": data, "t2s-train": train, "t2s-eval": evaluate, "t2s-reconstruct": reconstruct}


def _commands() -> dict[str, object]:
    """{program: its click command (a group for the multi-command ones)}."""
    return {name: typer.main.get_command(app) for name, app in _apps().items()}


def _options(cmd) -> set[str]:
    return {"--help"} | {o for p in cmd.params for o in (*p.opts, *p.secondary_opts) if o.startswith("-")}


def _resolve(root, words: list[str]):
    """(the click command a command line names, the words after its path, the path as text)."""
    cmd, path = root, []
    while words and hasattr(cmd, "commands") and words[0] in cmd.commands:
        path.append(words[0])
        cmd = cmd.commands[words[0]]
        words = words[1:]
    return cmd, words, path


def _command_lines(text: str) -> list[str]:
    """Command lines of a Markdown text: lines of code blocks and inline code spans that start with a
    t2s program (comments after `#` dropped, bracketed optional parts kept as words)."""
    lines = []
    blocks = re.findall(r"```[^\n]*\n(.*?)```", text, flags=re.S)
    for block in blocks:
        lines += [ln.strip() for ln in block.splitlines()]
    lines += re.findall(r"`([^`\n]+)`", re.sub(r"```.*?```", "", text, flags=re.S))
    out = []
    for ln in lines:
        ln = re.sub(r"\s#.*$", "", ln).strip()
        m = re.search(r"(?:^|[\s(=])((?:%s)(?:\s.*)?)$" % "|".join(map(re.escape, PROGRAMS)), ln)
        if m and (m.start(1) == 0 or ln[: m.start(1)].strip() in ("", "$", "time", "uv run", ".venv/bin/")):
            out.append(m.group(1))
    return out


def _words(line: str) -> list[str]:
    line = line.replace("[", " ").replace("]", " ").replace("|", " ").replace("…", " ")
    try:
        return shlex.split(line)
    except ValueError:
        return line.split()


def _documented() -> list[tuple[str, str, str]]:
    """(file, command line, program) of every t2s command line in the docs, but those of a plugin that
    the same page declares as an example (``name = "module:function"`` entry points: docs/extending.md,
    whose example tests/test_layering.py installs and runs)."""
    found = []
    for doc in DOCS:
        text = doc.read_text()
        examples = set(re.findall(r'^([a-z][a-z0-9-]*) = "[\w.]+:\w+"', text, flags=re.M))
        for line in _command_lines(text):
            words = _words(line)
            if words and words[0] in PROGRAMS and not examples & set(words[1:3]):
                found.append((doc.relative_to(ROOT).as_posix(), line, words[0]))
    return found


def test_docs_show_many_command_lines():
    found = _documented()
    assert len(found) > 80, len(found)  # the parser finds the docs' command lines (not a vacuous check)
    files = {f for f, _, _ in found}
    assert {"README.md", "docs/cli.md"} <= files


def test_every_documented_command_and_option_exists():
    commands = _commands()
    problems = []
    for doc, line, program in _documented():
        words = _words(line)[1:]
        cmd, rest, path = _resolve(commands[program], words)
        if hasattr(cmd, "commands") and rest and not rest[0].startswith("-") and re.fullmatch(r"[a-z][a-z0-9-]*",
                                                                                                rest[0]):
            if rest[0] not in cmd.commands and rest[0] not in ("COMMAND", "recipe"):
                problems.append(f"{doc}: `{line}`: no command {program} {' '.join(path + [rest[0]])}")
            continue
        known = _options(cmd)
        for w in rest:
            if not w.startswith("--") or w == "--":
                continue
            opt = re.split(r"[=,.;:)`'\"]", w)[0]
            if opt in ("--", "---") or not re.fullmatch(r"--[a-z][a-z0-9-]*", opt):
                continue
            if opt not in known:
                problems.append(f"{doc}: `{line}`: {program} {' '.join(path)} has no option {opt}")
    assert not problems, "\n".join(problems)


def _option_tables(text: str) -> list[tuple[str, str]]:
    """(heading command, option) of the option tables in docs/cli.md: rows `| \\`--opt…\\` |` under a
    heading `## \\`t2s-… cmd …\\``."""
    rows, heading = [], None
    for ln in text.splitlines():
        m = re.match(r"#+ `((?:%s)[^`]*)`" % "|".join(map(re.escape, PROGRAMS)), ln)
        if ln.startswith("#"):
            heading = m.group(1) if m else None
            continue
        cell = re.match(r"\|\s*`(--[a-z][a-z0-9-]*)", ln)
        if heading and cell:
            rows.append((heading, cell.group(1)))
    return rows


def test_option_tables_of_cli_md_name_real_options():
    commands = _commands()
    rows = _option_tables((ROOT / "docs" / "cli.md").read_text())
    assert len(rows) > 30, len(rows)
    problems = []
    for heading, opt in rows:
        words = [w for w in _words(heading) if not w.startswith("-")]
        cmd, _, path = _resolve(commands[words[0]], words[1:])
        known = _options(cmd).union(*(_options(c) for c in getattr(cmd, "commands", {}).values()))
        if opt not in known:  # a group's section (`t2s-data pipeline`) documents its subcommands' options
            problems.append(f"docs/cli.md, section `{heading}`: {words[0]} {' '.join(path)} has no option {opt}")
    assert not problems, "\n".join(problems)


@pytest.mark.parametrize("program", PROGRAMS)
def test_version_and_completion(program: str, monkeypatch):
    app = _apps()[program]
    out = CliRunner().invoke(app, ["--version"])
    assert out.exit_code == 0, out.output
    assert out.stdout.strip() == f"t2s {version('t2s')}"
    cmd = typer.main.get_command(app)
    assert {"--install-completion", "--show-completion"} <= _options(cmd)
    # the shell is named, not detected from the process tree (under make it is sh, which has no completion)
    monkeypatch.setenv("_TYPER_COMPLETE_TEST_DISABLE_SHELL_DETECTION", "1")
    out = CliRunner().invoke(app, ["--show-completion", "bash"], prog_name=program)
    assert out.exit_code == 0 and "complete" in out.stdout and program.replace("-", "_") in out.stdout, out.output


def _choices_of(cmd, name: str) -> list[str] | None:
    """The values an option's Literal annotation allows (None: not an enumerated option)."""
    import typing

    for p in cmd.params:
        if name in p.opts:
            hint = p.type_descriptor.annotation
            args = [a for a in typing.get_args(hint) if a is not type(None)] if typing.get_origin(hint) in (
                typing.Union, getattr(__import__("types"), "UnionType")) else [hint]
            lit = [a for a in args if typing.get_origin(a) is typing.Literal]
            return list(typing.get_args(lit[0])) if lit else None
    raise AssertionError(f"{cmd.name} has no {name}")


def test_enumerated_options_offer_their_choices():
    from t2s_data.choices import FRAMES, MESH_FORMATS, NORMALISATIONS, TOUCH_MODES
    from t2s_data.normalize import PRESETS
    from t2s_data.stages.sdf import DTYPES
    from t2s_data.stages.touch import MODES
    from t2s_train.choices import STARTS, TOUCH_POINTS
    from t2s_train.models.latent_diffusion import CONDITIONING
    from t2s_train.trainer import PRECISIONS

    assert tuple(PRESETS) == NORMALISATIONS and MODES == TOUCH_MODES
    c = _commands()
    data, train, evaluate = c["t2s-data"], c["t2s-train"], c["t2s-eval"]
    expected = [
        (data.commands["render-touch"], "--mode", TOUCH_MODES),
        (data.commands["show"], "--mode", TOUCH_MODES),
        (data.commands["charts"], "--mode", TOUCH_MODES),
        (data.commands["sdf"], "--normalisation", NORMALISATIONS),
        (data.commands["sdf"], "--dtype", DTYPES),
        (data.commands["export"], "--format", MESH_FORMATS),
        (data.commands["export"], "--frame", FRAMES),
        (train.commands["diffusion"], "--conditioning", CONDITIONING),
        (train.commands["diffusion"], "--mode", ("T", "V", "TV")),
        (train.commands["vqvae"], "--precision", PRECISIONS),
        (train.commands["fusion"], "--touch-points", TOUCH_POINTS),
        (train.commands["policy"], "--reward", ("ldiff", "cd")),
        (evaluate.commands["policy"], "--start", STARTS),
        (evaluate, "--metric", ("cd", "emd")),
        (c["t2s-reconstruct"], "--touch-points", TOUCH_POINTS),
    ]
    for cmd, name, values in expected:
        assert _choices_of(cmd, name) == list(values), (cmd.name, name)
    # shown in the help and checked before anything runs
    out = CliRunner().invoke(_apps()["t2s-data"], ["render-touch", "--help"], env={"COLUMNS": "200"})
    assert "<grasp|poke>" in out.output
    out = CliRunner().invoke(_apps()["t2s-data"], ["render-touch", "--store", "nowhere.zarr", "--mode", "pinch"],
                             env={"COLUMNS": "200"})
    assert out.exit_code == 2 and "'pinch' is not one of 'grasp', 'poke'" in out.output, out.output
    out = CliRunner().invoke(_apps()["t2s-train"], ["diffusion", "--store", "x", "--vqvae", "y", "--out", "z",
                                                    "--precision", "fp8"], env={"COLUMNS": "200"})
    assert out.exit_code == 2 and "'fp8' is not one of 'fp32', 'bf16', 'fp16'" in out.output, out.output


def test_render_view_takes_the_options_of_its_config():
    """Every ViewConfig field but the store is a render-view option (the pipeline step takes them all)."""
    import dataclasses

    from t2s_data.stages.view import ViewConfig

    cmd = _commands()["t2s-data"].commands["render-view"]
    flags = {"fov_deg": "--fov"}
    for f in dataclasses.fields(ViewConfig):
        if f.name != "store":
            assert flags.get(f.name, "--" + f.name.replace("_", "-")) in _options(cmd), f.name


def test_render_view_options_reach_the_store(tmp_path: Path):
    import zarr

    from t2s_data.cli import app

    small_store = tmp_path / "one.zarr"
    out = CliRunner().invoke(app, ["sdf", "--dataset", "demo", "--limit", "1", "--resolution", "32",
                                   "--store", str(small_store), "--workers", "1"])
    assert out.exit_code == 0, out.output

    out = CliRunner().invoke(app, ["render-view", "--store", str(small_store), "--workers", "1", "--size", "32",
                                   "--fov", "45", "--eye", "0.25", "0.05", "0.2", "--colour", "0.2", "0.4", "0.9"])
    assert out.exit_code == 0, out.output
    g = zarr.open_group(str(small_store), mode="r")
    rgb = g["view/rgb"][:]
    assert rgb.shape[1:] == (32, 32, 3)
    cfg = g.attrs["stages"]["view"]["config"]
    assert cfg["fov_deg"] == 45 and cfg["eye"] == [0.25, 0.05, 0.2] and cfg["colour"] == [0.2, 0.4, 0.9]
    # the object is drawn in the chosen colour: the non-white pixels are bluish
    obj = rgb[0][rgb[0].min(axis=-1) < 250].astype(float)
    assert len(obj) > 10 and (obj[:, 2] > obj[:, 0]).mean() > 0.9
    bad = CliRunner().invoke(app, ["render-view", "--store", str(small_store), "--near", "2", "--far", "1"],
                             env={"COLUMNS": "200"})
    assert bad.exit_code == 2 and "--near" in bad.output
