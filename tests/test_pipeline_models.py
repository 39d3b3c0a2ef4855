"""Pipeline step kinds of the model side (issue 8): training steps, eval-metric, report; demo.toml checked whole."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from t2s_data.pipeline import PipelineError, load, run, status
from test_diffusion import _make_store


pytestmark = pytest.mark.usefixtures("one_thread")


def test_demo_pipeline_declares_every_stage(tmp_path):
    p = load(Path(__file__).parent.parent / "pipelines" / "demo.toml", {"workdir": str(tmp_path)})
    kinds = [s.kind.name for s in p.steps]
    for k in ("sdf", "render-touch", "charts", "train-touch-cnn", "train-vqvae", "encode", "train-fusion", "train-diffusion",
              "reconstruct", "eval-metric", "report"):
        assert k in kinds, k
    # 0…5 grasps with the fusion decoder, 0 / 1 / 3 / 5 through the paper pipeline (no fusion)
    assert kinds.count("reconstruct") == kinds.count("eval-metric") == 6 + 4
    assert kinds[-1] == "report" and len(p.steps[-1].config.curve) == 6 and len(p.steps[-1].config.curve_paper) == 4
    recon = [s.config for s in p.steps if s.kind.name == "reconstruct"]
    assert sum(c.fusion is None for c in recon) == 4
    # the settings learnt on the CPU protocol (issue 15, item 4): parametric objects beside the built-in
    # meshes, the touch grid, lr 1e-3 with warm-up, EMA weights, guidance 2 for every reconstruction
    sdf = p.steps[0].config
    assert "parametric" in sdf.data.categories and sdf.data.limit >= 200
    diff = next(s.config for s in p.steps if s.kind.name == "train-diffusion")
    assert (diff.conditioning, diff.lr, diff.warmup_steps, diff.ema, diff.ema_warmup) == ("hybrid", 1e-3, 100, 0.999, True)
    assert {c.guidance for c in recon} == {2.0} and {c.precision for c in recon} == {"bf16"}
    assert {st.state for _, st in status(p)} == {"pending"}
    assert not (tmp_path / "demo.zarr").exists()  # checking runs nothing


def test_cpu_protocol_pipeline_declares_the_protocol(tmp_path):
    """pipelines/cpu-protocol.toml (issue 15): ≥ 1,000 objects with the parametric families, predicted charts,
    T and TV diffusion, fusion, paper-pipeline curves, policies, report."""
    p = load(Path(__file__).parent.parent / "pipelines" / "cpu-protocol.toml", {"workdir": str(tmp_path)})
    kinds = [s.kind.name for s in p.steps]
    for k in ("sdf", "render-touch", "render-view", "train-touch-cnn", "charts", "train-vqvae", "encode",
              "train-contrastive", "train-fusion", "reconstruct", "eval-metric", "train-policy", "eval-policy", "report"):
        assert k in kinds, k
    sdf = p.steps[0].config
    assert "parametric" in sdf.data.categories and sdf.data.limit >= 1000
    diff = {s.config.mode: s.config for s in p.steps if s.kind.name == "train-diffusion"
            and "ablation" not in str(s.config.out)}
    assert sorted(diff) == ["T", "TV"]
    # the settings measured on this protocol (docs/models.md, "On the CPU protocol"): the touch grid, lr 1e-3
    assert {(c.conditioning, c.lr, c.warmup_steps) for c in diff.values()} == {("hybrid", 1e-3, 100)}
    assert (diff["T"].steps, diff["TV"].steps) == (5000, 2000)
    assert {(c.ema, c.ema_warmup, c.precision) for c in diff.values()} == {(0.999, True, "bf16")}
    # TV is the paper's full model: both condition encoders start from the contrastive runs (Eq. 3)
    assert (diff["TV"].touch_encoder.name, diff["TV"].view_encoder.name) == ("contrastive", "contrastive-view")
    assert diff["T"].touch_encoder is None and diff["T"].view_encoder is None
    recon = [s.config for s in p.steps if s.kind.name == "reconstruct"]
    main = [c for c in recon if "abl-" not in c.out.name]
    assert sum(c.fusion is None for c in main) == 4  # T after 0 / 1 / 5 grasps and TV after 0 (its bar), no fusion
    assert [c.touches for c in main if c.fusion is not None] == [5]  # the fusion decoder's bar: a lower CD(5)
    assert {c.actions for c in recon} == {"random"} and {c.touches for c in recon} == {0, 1, 5}
    assert {c.guidance for c in recon} == {2.0}  # measured: CD(5) 19.9 -> 16.7 (T) with s = 2
    # bf16 forward passes for every reconstruction and the policy evaluation (docs/models.md, "Inference")
    assert {c.precision for c in recon} == {"bf16"}
    pol = next(s.config for s in p.steps if s.kind.name == "eval-policy")
    assert pol.recon["precision"] == "bf16"
    cond = [s.config.eval for s in p.steps if s.kind.name == "eval-condition"]  # held-out loss vs null, T and TV
    assert [c.diffusion.name for c in cond] == ["diffusion-T"]
    assert all(c.split == "val,test" and 5 in c.grasps for c in cond)
    assert len(p.steps[-1].config.condition) == 1
    # the paper's ablation rows, each a trained model at one budget; the T row is diffusion-T's checkpoint at it
    abl = [s.config for s in p.steps if s.kind.name == "train-diffusion" and "ablation" in str(s.config.out)]
    assert sorted((c.mode, c.touch_encoder is not None, c.view_encoder is not None) for c in abl) == \
        [("T", True, False), ("V", False, False), ("V", False, True)]
    assert {c.steps for c in abl} == {p.vars["ablation_steps"]}
    # every row trains as the T row's run did (its checkpoint at ablation_steps stands for that row)
    assert {(c.lr, c.warmup_steps, c.ema, c.ema_warmup, c.precision) for c in abl} == \
        {(diff["T"].lr, diff["T"].warmup_steps, diff["T"].ema, diff["T"].ema_warmup, diff["T"].precision)}
    assert p.vars["ablation_ckpt"] == f"step-{p.vars['ablation_steps']:09d}.ckpt"
    table = next(s.config for s in p.steps if s.kind.name == "eval-ablation")
    assert table.rows == ("T", "T + CL", "T + CL + F", "V", "V + CL", "TV")
    by_out = {str(s.config.out): s.config for s in p.steps if s.kind.name == "reconstruct"}
    t_row = next(c for o, c in by_out.items() if o.endswith("abl-T.zarr"))
    assert t_row.diffusion.name == p.vars["ablation_ckpt"] and t_row.diffusion.parent.name == "diffusion-T"
    tv_row = next(c for o, c in by_out.items() if o.endswith("abl-TV.zarr"))  # T + V + CL + F: diffusion-TV's
    assert tv_row.diffusion.name == p.vars["ablation_ckpt"] and tv_row.diffusion.parent.name == "diffusion-TV"
    assert tv_row.fusion is not None and tv_row.touches == 5
    # a checkpoint of their cadence stands for the T and TV rows (kept: keep_last 0)
    assert all(p.vars["ablation_steps"] % c.ckpt_every == 0 and c.keep_last == 0 for c in diff.values())
    assert {c.touches for o, c in by_out.items() if "abl-V" in o} == {0}
    assert p.steps[-1].config.ablation == table.out
    assert {st.state for _, st in status(p)} == {"pending"}


TRAIN = """\
[vars]
workdir = "w"
lr = 0.002

[[step]]
stage = "train-diffusion"
store = "{store}"
vqvae = "{vq}"
out = "runs/diff"
mode = "T"
steps = 2
batch_size = 2
max_grasps = 3
lr = "${{lr}}"
device = "cpu"
threads = 1
"""


def test_training_step_runs_skips_and_refuses_another_config(tmp_path):
    import zarr

    store = _make_store(tmp_path / "s.zarr")
    g = zarr.open_group(str(store), mode="r+")
    g.attrs["stages"] = {"encode": {"config": {}}, "charts": {"config": {}}}  # as the stages record themselves
    vq = tmp_path / "vq"
    vq.mkdir()
    (vq / "step-000000001.ckpt").write_bytes(b"")  # the synthetic latents name no checkpoint
    f = tmp_path / "p.toml"
    f.write_text(TRAIN.format(store=store, vq=vq))
    res = run(load(f))
    assert [o.action for o in res.outcomes] == ["ran"]
    out = tmp_path / "w" / "runs" / "diff"
    assert (out / "step-000000002.ckpt").is_file()
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["preset"] == "tiny" and cfg["lr"] == 0.002 and cfg["mode"] == "T" and cfg["steps"] == 2
    assert [o.action for o in run(load(f)).outcomes] == ["skipped"]
    with pytest.raises(PipelineError, match="another config"):
        load(f, {"lr": "0.001"})
    f.write_text(TRAIN.format(store=store, vq=vq).replace("threads = 1", "thredas = 1"))
    with pytest.raises(PipelineError, match=r"p.toml:\d+.*unknown option 'thredas'.*did you mean 'threads'"):
        load(f)


REPORT = """\
[vars]
workdir = "w"

[[step]]
name = "cd-0"
stage = "eval-metric"
metric = "cd"
pred = "{r0}"
gt = "{store}"
points = 2000
draws = 1
out = "eval/cd-0"

[[step]]
name = "cd-1"
stage = "eval-metric"
metric = "cd"
pred = "{r1}"
gt = "{store}"
points = 2000
draws = 1
out = "eval/cd-1"

[[step]]
stage = "report"
store = "{store}"
out = "report"
curve = ["eval/cd-1", "eval/cd-0"]
gallery = 2
"""


def _recon(path: Path, gt: Path, touches: int, offset: float, **attrs) -> Path:
    """A reconstruction store holding the ground truth's T-SDF shifted by ``offset`` (0: exact)."""
    import zarr

    g = zarr.open_group(str(gt), mode="r")
    ids = [str(x) for x in g["ids"][:]]
    r = zarr.open_group(str(path), mode="w")
    r.attrs.update({"t2s_schema_version": 1, "kind": "reconstruction", "settings": {"touches": touches}, **attrs})
    r.create_array("ids", shape=(len(ids),), dtype=str, chunks=(len(ids),), fill_value="")[:] = \
        np.asarray(ids, dtype=object)
    sdf = np.asarray(g["sdf"][:], np.float32) + offset
    a = r.create_array("sdf", data=sdf, chunks=(1,) + sdf.shape[1:])
    a.attrs.update(dict(g["sdf"].attrs))
    r.create_array("status/reconstruct", data=np.ones(len(ids), np.uint8))
    return path


def test_eval_and_report_steps(tmp_path):
    from t2s_data.datasets import DatasetConfig
    from t2s_data.stages.sdf import SdfConfig, run as run_sdf

    store = tmp_path / "demo.zarr"
    run_sdf(SdfConfig(data=DatasetConfig(limit=3), dataset="demo", store=store, resolution=32))
    r0 = _recon(tmp_path / "g0.zarr", store, 0, 0.04, method="touch2shape-T+fusion", touch_points="charts")
    r1 = _recon(tmp_path / "g1.zarr", store, 1, 0.0, method="touch2shape-T+fusion+oracle-contacts",
                touch_points="oracle")
    f = tmp_path / "r.toml"
    f.write_text(REPORT.format(store=store, r0=r0, r1=r1))
    res = run(load(f))
    assert [o.action for o in res.outcomes] == ["ran", "ran", "ran"]
    w = tmp_path / "w"
    s0 = json.loads((w / "eval/cd-0/cd_summary.json").read_text())["summary"]
    s1 = json.loads((w / "eval/cd-1/cd_summary.json").read_text())["summary"]
    assert s1["all"]["mean"] < 0.6 * s0["all"]["mean"]  # the exact T-SDF scores better than the shrunk one
    text = (w / "report" / "index.md").read_text()
    rows = [ln for ln in text.splitlines() if ln.startswith("| 0 |") or ln.startswith("| 1 |")]
    assert rows[0].split("|")[4].strip() == f"{s0['all']['mean']:.4g}"  # sorted by grasps, numbers from the JSON
    assert rows[1].split("|")[4].strip() == f"{s1['all']['mean']:.4g}"
    assert "| sdf | 3 | 0 | 0 |" in text
    # the touch input of each row is named; an oracle row makes the report say what it is
    assert rows[0].rstrip(" |").endswith("predicted charts") and "**ORACLE**" in rows[1]
    assert "**Oracle figures:**" in text
    for png in ("cd-vs-grasps.png", "gallery.png"):
        assert (w / "report" / png).stat().st_size > 5000 and f"]({png})" in text
    assert [o.action for o in run(load(f)).outcomes] == ["skipped"] * 3
    _recon(r1, store, 1, 0.01)  # a changed prediction: its score and the report are redone
    (w / "eval/cd-1/cd_summary.json").unlink()
    assert [o.action for o in run(load(f)).outcomes] == ["skipped", "ran", "ran"]


ABLATION = """\
[vars]
workdir = "w"

[[step]]
name = "cd-T"
stage = "eval-metric"
metric = "cd"
pred = "{rt}"
gt = "{store}"
points = 2000
draws = 1
out = "eval/cd-T"

[[step]]
name = "cd-T-CL-F"
stage = "eval-metric"
metric = "cd"
pred = "{rf}"
gt = "{store}"
points = 2000
draws = 1
out = "eval/cd-T-CL-F"

[[step]]
stage = "eval-ablation"
rows = ["T", "T + CL + F"]
cd = ["eval/cd-T", "eval/cd-T-CL-F"]
out = "ablation"

[[step]]
stage = "report"
store = "{store}"
out = "report"
ablation = "ablation"
previews = 0
"""


def test_ablation_table_step_reads_the_rows_of_earlier_steps(tmp_path):
    """eval-ablation (issue 15): the table of rows reconstructed and scored by the pipeline's own steps, with the
    paper's CD beside each paper row, the checkpoint step and CL read from the run; rows that score other grasp
    draws are refused; a changed score redoes the table and the report."""
    from t2s_data.datasets import DatasetConfig
    from t2s_data.stages.sdf import SdfConfig, run as run_sdf
    from t2s_train.ablation import AblationTableConfig, table
    from t2s_train.errors import ConfigError

    store = tmp_path / "demo.zarr"
    run_sdf(SdfConfig(data=DatasetConfig(limit=3), dataset="demo", store=store, resolution=32))
    runs = {}
    for name, enc in (("diff-t", None), ("diff-t-cl", "runs/cl")):
        d = runs[name] = tmp_path / name
        d.mkdir()
        (d / "config.json").write_text(json.dumps({"mode": "T", "steps": 300, "touch_encoder": enc}))
        for step in (100, 200, 300):
            (d / f"step-{step:09d}.ckpt").write_bytes(b"")
    common = {"split": "test", "limit": 3, "actions": "random", "seed": 0, "mode": "T", "touches": 5, "guidance": 2.0}
    rt = _recon(tmp_path / "t.zarr", store, 5, 0.04,
                settings={**common, "diffusion": str(runs["diff-t"] / "step-000000200.ckpt"), "fusion": None})
    rf = _recon(tmp_path / "f.zarr", store, 5, 0.0, touch_points="charts",
                settings={**common, "diffusion": str(runs["diff-t-cl"]), "fusion": str(tmp_path / "fusion")})
    f = tmp_path / "a.toml"
    f.write_text(ABLATION.format(store=store, rt=rt, rf=rf))
    assert [o.action for o in run(load(f)).outcomes] == ["ran"] * 4
    w = tmp_path / "w"
    doc = json.loads((w / "ablation" / "ablation.json").read_text())
    by = {r["row"]: r for r in doc["rows"]}
    for row, cd in (("T", "cd-T"), ("T + CL + F", "cd-T-CL-F")):
        s = json.loads((w / "eval" / cd / "cd_summary.json").read_text())["summary"]
        assert by[row]["cd_mean"] == s["all"]["mean"] and by[row]["objects"] == 3
    assert by["T"]["cd_mean"] > 2 * by["T + CL + F"]["cd_mean"]  # the shifted T-SDF against the exact one
    assert (by["T"]["cl"], by["T"]["fusion"], by["T"]["diffusion_step"], by["T"]["paper_cd"]) == (False, False, 200, 4.430)
    assert (by["T + CL + F"]["cl"], by["T + CL + F"]["fusion"], by["T + CL + F"]["diffusion_step"],
            by["T + CL + F"]["touch_points"], by["T + CL + F"]["paper_cd"]) == (True, True, 300, "charts", 3.134)
    assert (w / "ablation" / "ablation.csv").read_text().count("\n") == 3
    text = (w / "report" / "index.md").read_text()
    line = next(ln for ln in text.splitlines() if ln.startswith("| T + CL + F |"))
    assert f"| {by['T + CL + F']['cd_mean']:.4g} |" in line and line.rstrip(" |").endswith("3.134")
    assert [o.action for o in run(load(f)).outcomes] == ["skipped"] * 4
    _recon(rt, store, 5, 0.08, settings={**common, "diffusion": str(runs["diff-t"]), "fusion": None})
    (w / "eval/cd-T/cd_summary.json").unlink()
    assert [o.action for o in run(load(f)).outcomes] == ["ran", "skipped", "ran", "ran"]
    assert json.loads((w / "ablation" / "ablation.json").read_text())["rows"][0]["diffusion_step"] == 300
    # another object set or other grasp draws: not one table
    bad = _recon(tmp_path / "bad.zarr", store, 5, 0.0, settings={**common, "seed": 1, "diffusion": str(runs["diff-t-cl"])})
    d = tmp_path / "cd-bad"
    d.mkdir()
    doc = json.loads((w / "eval/cd-T-CL-F/cd_summary.json").read_text())
    doc["summary"]["pred"] = str(bad)
    (d / "cd_summary.json").write_text(json.dumps(doc))
    with pytest.raises(ConfigError, match="other objects or grasp draws"):
        table(AblationTableConfig(("T", "T + CL + F"), (w / "eval/cd-T", d), tmp_path / "x"))
    with pytest.raises(ConfigError, match="one cd folder per row"):
        AblationTableConfig(("T",), (), tmp_path / "x").validate()


URL = """\
[[step]]
stage = "sdf"
dataset = "demo"
limit = 2
resolution = 32
store = "{store}"

[[step]]
stage = "render-view"
store = "{store}"
size = 32
"""


@pytest.mark.parametrize("scheme", ["file", "memory"])
def test_pipeline_on_a_store_url(tmp_path, scheme):
    """A pipeline whose store is an fsspec URL: the checks, the run and the skip read the store through fsspec."""
    import zarr

    url = f"file://{tmp_path}/u.zarr" if scheme == "file" else f"memory://t2s-pipeline-{tmp_path.name}/u.zarr"
    f = tmp_path / "u.toml"
    f.write_text(URL.format(store=url))
    p = load(f)
    assert p.steps[0].config.store == url  # kept as given, not made a path of the pipeline's folder
    assert [o.action for o in run(p).outcomes] == ["ran", "ran"]
    assert [o.action for o in run(load(f)).outcomes] == ["skipped", "skipped"]
    g = zarr.open_group(url, mode="r")
    assert g["status/sdf"][:].tolist() == [1, 1] and g["view/rgb"].shape == (2, 32, 32, 3)
