"""The pipeline runner: whole-file checks with line numbers, a small real pipeline, skip, status, --set, resume."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from typer.testing import CliRunner

from t2s_data import pipeline
from t2s_data.cli import app
from t2s_data.pipeline import PipelineError, load, parse_set
from t2s_data.runner import ExecConfig

SMALL = """\
description = "4 demo meshes: T-SDFs and views"

[vars]
workdir = "out"
limit = 4

[[step]]
stage = "sdf"
dataset = "demo"
limit = "${limit}"
store = "small.zarr"

[[step]]
stage = "render-view"
store = "small.zarr"
size = 32
"""


def write(tmp_path: Path, text: str, name: str = "p.toml") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


def error_of(path: Path, overrides=None) -> str:
    with pytest.raises(PipelineError) as e:
        load(path, overrides)
    return str(e.value)


# --- checks before anything runs --------------------------------------------------------------------

def test_unknown_stage_named_with_its_line(tmp_path):
    p = write(tmp_path, SMALL.replace('stage = "render-view"', 'stage = "render-veiw"'))
    msg = error_of(p)
    assert "p.toml:14" in msg and "unknown stage 'render-veiw'" in msg and "did you mean 'render-view'" in msg
    assert "nothing was run" in msg
    assert not (tmp_path / "out").exists()


def test_unknown_option_named_with_its_line(tmp_path):
    p = write(tmp_path, SMALL.replace("size = 32", "sise = 32"))
    msg = error_of(p)
    assert "p.toml:16" in msg and "unknown option 'sise'" in msg and "'size'" in msg


def test_every_problem_is_reported_at_once(tmp_path):
    p = write(tmp_path, SMALL.replace("size = 32", "size = 'big'").replace('dataset = "demo"', 'dataset = "demo"\nlimt = 3'))
    msg = error_of(p)
    assert "2 problems" in msg and "'limt'" in msg and "option 'size': an integer expected" in msg


def test_missing_variable_names_the_set_fix(tmp_path):
    p = write(tmp_path, SMALL.replace('dataset = "demo"', 'dataset = "folder"\nroot = "${root}"'))
    msg = error_of(p)
    assert "${root}" in msg and "--set root=VALUE" in msg and "p.toml:10" in msg


def test_missing_input_names_the_step_and_the_fix(tmp_path):
    text = SMALL.split("[[step]]")
    p = write(tmp_path, text[0] + "[[step]]" + text[2])  # render-view without the sdf step
    msg = error_of(p)
    assert "step 1 (render-view, line 7)" in msg and "stage 'sdf'" in msg and "stage = 'sdf'" in msg
    p = write(tmp_path, text[0] + '[[step]]\nstage = "encode"\nstore = "small.zarr"\ncheckpoint = "runs/none"\n'
              + "[[step]]" + text[1], "enc.toml")
    msg = error_of(p)
    assert "step 1 (encode" in msg and "train-vqvae" in msg


def test_stage_config_errors_name_the_step(tmp_path):
    msg = error_of(write(tmp_path, SMALL.replace("size = 32", "size = 4")))
    assert "step 2 (render-view)" in msg and "--size must be in [16, 2048]" in msg
    msg = error_of(write(tmp_path, SMALL.replace('"demo"', '"demoo"')))
    assert "unknown data set 'demoo'" in msg


def test_set_overrides_and_paths(tmp_path):
    p = write(tmp_path, SMALL)
    pipe = load(p, parse_set(["limit=2", "workdir=elsewhere"]))
    sdf = pipe.steps[0].config
    assert sdf.data.limit == 2 and isinstance(sdf.data.limit, int)
    assert pipe.base == tmp_path / "elsewhere" and sdf.store == tmp_path / "elsewhere" / "small.zarr"
    assert "no variable 'limt'" in error_of(p, parse_set(["limt=2"]))
    with pytest.raises(PipelineError, match="NAME=VALUE"):
        parse_set(["limit"])


def test_shipped_pipelines_load(tmp_path):
    root = Path(__file__).parent.parent / "pipelines"
    demo = load(root / "demo.toml", {"workdir": str(tmp_path)})
    assert [s.kind.name for s in demo.steps][:3] == ["sdf", "render-touch", "render-view"]
    assert "--set root=" in error_of(root / "abc.toml")
    msg = error_of(root / "shapenet-touchsdf.toml", {"root": str(tmp_path / "nope"), "workdir": str(tmp_path)})
    assert "does not exist" in msg and "nope" in msg


# --- a small real pipeline --------------------------------------------------------------------------

class Interrupt(Exception):
    pass


def interrupting_progress(after: int):
    """A progress factory whose advance raises after `after` objects (an interruption mid-stage)."""
    from contextlib import contextmanager

    seen = {"n": 0}

    def factory(label):
        @contextmanager
        def progress(total):
            def advance(k=1):
                seen["n"] += k
                if seen["n"] >= after:
                    raise KeyboardInterrupt

            yield advance

        return progress

    return factory


def test_small_pipeline_runs_skips_resumes_and_reports(tmp_path, monkeypatch):
    p = write(tmp_path, SMALL)
    pipe = load(p)
    ex = ExecConfig(workers=1)
    # interrupted after two of the four T-SDFs
    with pytest.raises(KeyboardInterrupt):
        pipeline.run(pipe, ex, progress=interrupting_progress(2))
    states = [st.state for _, st in pipeline.status(load(p))]
    assert states == ["running?", "pending"]
    first = pipeline.status(load(p))[0][1]
    assert (first.ok, first.pending) == (2, 2)

    res = pipeline.run(load(p), ex)
    assert [o.action for o in res.outcomes] == ["ran", "ran"] and res.exit_code == 0
    assert res.outcomes[0].result.skipped == 2 and res.outcomes[0].result.ok == 2  # resumed, not redone
    assert res.outcomes[1].result.ok == 4

    res = pipeline.run(load(p), ex)
    assert [o.action for o in res.outcomes] == ["skipped", "skipped"]

    r = CliRunner().invoke(app, ["pipeline", "status", str(p)])
    assert r.exit_code == 0, r.output
    assert r.output.count("done") == 2 and "render-view" in r.output
    r = CliRunner().invoke(app, ["pipeline", "run", str(p), "--workers", "1"])
    assert r.exit_code == 0, r.output
    assert "skipped" in r.output and "pipeline done" in r.output

    # a changed option is refused before anything runs, naming the step and its line
    r = CliRunner().invoke(app, ["pipeline", "run", str(p), "--set", "limit=3"])
    assert r.exit_code == 2 and "step 1 (sdf, line 7)" in r.output and "another object list" in r.output
    changed = write(tmp_path, SMALL.replace("size = 32", "size = 48"), "changed.toml")
    msg = error_of(changed)
    assert "step 2 (render-view, line 13)" in msg and "another config" in msg
    r = CliRunner().invoke(app, ["pipeline", "status", str(changed)])
    assert r.exit_code == 0 and "conflict" in r.output, r.output

    # an object that failed does not fail the pipeline, unless the step says fail_on_object_errors
    import zarr

    g = zarr.open_group(str(tmp_path / "out" / "small.zarr"), mode="r+")
    g["status/view"][0] = 2
    g["errors/view"][0] = "test failure"
    res = pipeline.run(load(p), ex)
    assert res.exit_code == 0 and res.outcomes[1].action == "skipped" and res.outcomes[1].state.failed == 1
    strict = write(tmp_path, SMALL.replace("size = 32", "size = 32\nfail_on_object_errors = true"), "strict.toml")
    res = pipeline.run(load(strict), ex)  # reruns the step, which retries object 0 and succeeds
    assert res.exit_code == 0 and res.outcomes[1].action == "ran" and res.outcomes[1].state.failed == 0
    from t2s_data.errors import MeshError

    def fail(*a, **k):
        raise MeshError("cannot render")

    monkeypatch.setattr("t2s_data.stages.view.render_view", fail)
    g["status/view"][1] = 0
    res = pipeline.run(load(strict), ex)
    assert res.exit_code == 1 and "1 objects failed" in res.failed.error and "fail_on_object_errors" in res.failed.error
    assert pipeline.run(load(p), ex).exit_code == 0  # the lenient file: done, one failed object


def test_a_failing_step_stops_the_pipeline(tmp_path, monkeypatch):
    from t2s_data.errors import StoreError

    p = write(tmp_path, SMALL)
    kind = pipeline.get_kind("render-view")

    def broken(cfg, ex, progress):
        raise StoreError("disk full")

    monkeypatch.setitem(pipeline.registry._REGISTRY, "render-view", pipeline.StepKind(
        kind.name, kind.summary, kind.options, kind.build, broken, kind.needs, kind.produces, kind.state))
    pipe = load(p)
    monkeypatch.setattr(pipe.steps[0], "kind", pipeline.StepKind(
        "sdf", "", {}, None, lambda c, e, pr: type("R", (), {"failed": 0})(), lambda c: [], lambda c: [],
        lambda c: pipeline.StepState("pending")))
    res = pipeline.run(pipe, ExecConfig(workers=1))
    assert res.exit_code == 1 and "step 2 (render-view, line 13) failed: disk full" in res.failed.error
    assert [st.state for _, st in pipeline.status(pipe)][1] == "failed"
    assert json.loads(pipe.state_path.read_text())["failed"]["step"] == 2


def test_registering_a_step_kind(tmp_path, monkeypatch):
    from dataclasses import dataclass

    calls = []

    @dataclass(frozen=True)
    class HelloConfig:
        out: Path
        greeting: str = "hello"

    monkeypatch.setitem(pipeline.registry._REGISTRY, "hello", pipeline.StepKind(
        "hello", "writes a file", lambda: pipeline.options_from_dataclass(HelloConfig),
        lambda opts: HelloConfig(**opts), lambda cfg, ex, pr: (calls.append(cfg), cfg.out.write_text(cfg.greeting)),
        lambda cfg: [], lambda cfg: [pipeline.Resource("file", cfg.out)],
        lambda cfg: pipeline.StepState("done" if cfg.out.is_file() else "pending"), data=False))
    p = write(tmp_path, '[[step]]\nstage = "hello"\nout = "hi.txt"\ngreeting = "${g}"\n[vars]\ng = "hi"\n')
    pipeline.run(load(p))
    pipeline.run(load(p))
    assert (tmp_path / "hi.txt").read_text() == "hi" and len(calls) == 1
    assert "out" in pipeline.options_from_dataclass(HelloConfig) and pipeline.options_from_dataclass(HelloConfig)["out"].required


def test_sigkilled_run_resumes(tmp_path):
    """`pipeline run` killed by SIGKILL mid-stage: status says running? (no live runner), a rerun resumes."""
    import os
    import signal
    import subprocess
    import sys
    import time

    import numpy as np
    import zarr

    p = write(tmp_path, SMALL.replace("limit = 4", "limit = 5"))
    proc = subprocess.Popen([sys.executable, "-m", "t2s_data.cli", "pipeline", "run", str(p), "--workers", "1"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    status = tmp_path / "out" / "small.zarr" / "status" / "sdf"
    killed = False
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and proc.poll() is None:
            if status.is_dir():
                done = int((zarr.open_array(str(status), mode="r")[:] != 0).sum())
                if 1 <= done < 5:
                    os.kill(proc.pid, signal.SIGKILL)
                    killed = True
                    break
            time.sleep(0.05)
    finally:
        if proc.poll() is None and not killed:
            proc.kill()
        proc.wait()
    pipe = load(p)
    if killed:
        first = pipeline.status(pipe)[0][1]
        assert first.state == "running?" and first.pending >= 1
    res = pipeline.run(pipe, ExecConfig(workers=1))
    assert res.exit_code == 0 and [st.state for _, st in pipeline.status(load(p))] == ["done", "done"]
    if killed:
        assert res.outcomes[0].result.skipped >= 1  # the objects finished before the kill were kept
    g = zarr.open_group(str(tmp_path / "out" / "small.zarr"), mode="r")
    assert np.all(g["status/sdf"][:] == 1) and np.all(g["status/view"][:] == 1)
