"""The Trainer (issue 18) on a toy recipe: EMA against its closed form, precision, accumulation,
learning-rate schedule, checkpoint retention and best, damaged-checkpoint fallback, resume safety."""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import numpy as np
import pytest
import torch

from t2s_train.errors import ConfigError
from t2s_train.trainer import EMA, VOLATILE, Recipe, Trainer, TrainingOptions, scheduled_lr, split_batch

pytestmark = pytest.mark.usefixtures("one_thread")


@dataclass(frozen=True)
class ToyConfig(TrainingOptions):
    out: Path
    store: Path | None = None
    steps: int = 6
    lr: float = 0.05
    batch_size: int = 8
    seed: int = 0
    device: str = "cpu"
    ckpt_every: int = 2
    val_every: int = 2
    log_every: int = 1

    def to_dict(self):
        d = asdict(self)
        d["out"] = str(self.out)
        d["store"] = None if self.store is None else str(self.store)
        return d

    @classmethod
    def load(cls, path):
        d = json.loads((Path(path) / "config.json" if Path(path).is_dir() else Path(path)).read_text())
        d["out"] = Path(d["out"])
        d["store"] = None if d["store"] is None else Path(d["store"])
        return cls(**d)

    def identity(self):
        d = self.to_dict()
        for k in ("steps", "out", "store", *VOLATILE):
            d.pop(k, None)
        return d


class Linear(torch.nn.Linear):
    def model_config(self):
        return {"in": self.in_features, "out": self.out_features}


class ToyRecipe(Recipe):
    """Least squares y = x·w on fixed data; validation = the loss on held-out rows."""

    name = "toy"
    columns = ["step", "loss", "lr", "val_loss", "grad_norm", "seconds"]
    best = ("val_loss", "min")

    def build(self, t, ck):
        torch.manual_seed(self.cfg.seed)
        g = torch.Generator().manual_seed(123)
        self.x = torch.randn(64, 4, generator=g)
        self.y = self.x @ torch.tensor([[1.0], [-2.0], [0.5], [3.0]]) + 0.01 * torch.randn(64, 1, generator=g)
        t.model = Linear(4, 1)
        t.optimizer = torch.optim.SGD(t.model.parameters(), lr=self.cfg.lr)

    def batches(self, t, start):
        for s in range(start, self.cfg.steps):
            i = (torch.arange(self.cfg.batch_size) + s * self.cfg.batch_size) % 48
            yield {"x": self.x[i], "y": self.y[i]}

    def loss(self, t, batch, step):
        loss = ((t.model(batch["x"]) - batch["y"]) ** 2).mean()
        return loss, {"loss": float(loss.detach())}

    def validate(self, t, step):
        with torch.no_grad():
            return {"val_loss": float(((t.model(self.x[48:]) - self.y[48:]) ** 2).mean())}


def fit(cfg, **kw):
    return Trainer(cfg, ToyRecipe(cfg), **kw).fit()


def weights(out: Path, name: str | None = None) -> dict:
    from t2s_data.runfolder import latest_checkpoint

    return torch.load(out / name if name else latest_checkpoint(out), weights_only=True)


def test_ema_is_the_closed_form_average():
    """After k updates with decay d the shadow is d^k·w0 + Σ_i (1−d)·d^(k−i)·w_i."""
    m = torch.nn.Linear(3, 2)
    d = 0.9
    ema = EMA(m, d)
    hist = [m.weight.detach().clone()]
    for i in range(5):
        with torch.no_grad():
            m.weight.add_(torch.full_like(m.weight, 0.1 * (i + 1)))
        ema.update(m)
        hist.append(m.weight.detach().clone())
    k = 5
    want = d ** k * hist[0] + sum((1 - d) * d ** (k - i) * hist[i] for i in range(1, k + 1))
    torch.testing.assert_close(ema.shadow["weight"], want, rtol=1e-6, atol=1e-7)
    with ema.applied(m):
        torch.testing.assert_close(m.weight, want, rtol=1e-6, atol=1e-7)
    torch.testing.assert_close(m.weight.detach(), hist[-1])  # own weights back


def test_ema_warmup_forgets_the_initial_weights():
    """With warm-up the n-th update (0-based) uses d_n = min(d, (1 + n) / (10 + n)): d_0 = 0.1, so after
    k updates the initial weights keep Π d_n of the average (≈ 10 / (10 + k) for a large d), not d^k."""
    m = torch.nn.Linear(3, 2)
    ema = EMA(m, 0.999, warmup=True)
    assert [ema.decay_at(n) for n in (0, 1, 90)] == [0.1, 2 / 11, 91 / 100] and ema.decay_at(10 ** 6) == 0.999
    want = m.weight.detach().clone()
    for n in range(30):
        with torch.no_grad():
            m.weight.add_(0.05 * (n + 1))
        ema.update(m, n)
        d = min(0.999, (1 + n) / (10 + n))
        want = d * want + (1 - d) * m.weight.detach()
    torch.testing.assert_close(ema.shadow["weight"], want, rtol=1e-6, atol=1e-6)
    cfg = ToyConfig(out=Path("unused"), ema=0.999, ema_warmup=True)
    assert cfg.ema_warmup and "ema_warmup" in cfg.identity()  # a resumed run keeps its EMA rule


def test_trainer_ema_checkpoint_and_resume(tmp_path):
    cfg = ToyConfig(out=tmp_path / "a", ema=0.5)
    res = fit(cfg)
    ck = weights(res.out)
    assert res.step == 6 and "ema" in ck
    w = ck["model"]["weight"]
    assert not torch.equal(ck["ema"]["weight"], w)
    # interrupted at step 4 and resumed: the same weights, EMA included
    part = fit(replace(cfg, out=tmp_path / "b", steps=4))
    assert part.step == 4
    full = fit(replace(cfg, out=tmp_path / "b"))
    assert full.resumed_from == 4 and full.step == 6
    ck2 = weights(full.out)
    assert torch.equal(ck2["model"]["weight"], w) and torch.equal(ck2["ema"]["weight"], ck["ema"]["weight"])


def test_ema_turned_on_at_resume_starts_at_the_loaded_weights(tmp_path):
    """A run resumed with the EMA on (its config.json edited) averages from the resumed weights, not from the
    random initialisation: s5 = ½ w4 + ½ w5, s6 = ½ s5 + ½ w6."""
    out = tmp_path / "c"
    fit(ToyConfig(out=out, steps=4))
    doc = json.loads((out / "config.json").read_text())
    (out / "config.json").write_text(json.dumps({**doc, "ema": 0.5}))
    res = fit(ToyConfig(out=out, steps=6, ema=0.5, ckpt_every=1))
    assert res.resumed_from == 4
    w = {k: weights(out, f"step-{k:09d}.ckpt")["model"]["weight"] for k in (4, 5, 6)}
    s5 = 0.5 * w[4] + 0.5 * w[5]
    torch.testing.assert_close(weights(out)["ema"]["weight"], 0.5 * s5 + 0.5 * w[6], rtol=1e-6, atol=1e-7)


def test_keep_last_and_best(tmp_path):
    res = fit(ToyConfig(out=tmp_path / "r", steps=8, keep_last=2))
    names = sorted(p.name for p in res.out.glob("*.ckpt"))
    assert names == ["best.ckpt", "step-000000006.ckpt", "step-000000008.ckpt"]
    best = weights(res.out, "best.ckpt")
    rows = [r for r in __import__("csv").DictReader(open(res.out / "metrics.csv")) if r["val_loss"]]
    vals = [float(r["val_loss"]) for r in rows]
    assert best["best"]["value"] == pytest.approx(min(vals)) and best["step"] == int(rows[int(np.argmin(vals))]["step"])


def test_a_truncated_latest_checkpoint_falls_back_with_a_warning(tmp_path, caplog):
    cfg = ToyConfig(out=tmp_path / "r", steps=4)
    fit(cfg)
    full = weights(cfg.out)
    p = cfg.out / "step-000000004.ckpt"
    p.write_bytes(p.read_bytes()[:100])  # truncated
    with caplog.at_level("WARNING"):
        res = fit(cfg)
    assert res.resumed_from == 2 and res.step == 4 and "cannot be read" in caplog.text
    assert torch.equal(weights(cfg.out)["model"]["weight"], full["model"]["weight"])


def _store(path: Path, ids):
    import zarr

    g = zarr.open_group(str(path), mode="w")
    g.attrs.update({"objects": len(ids), "stages": {}, "t2s_schema_version": 1})
    g.create_array("ids", shape=(len(ids),), dtype=str)
    g["ids"][:] = np.array(ids)
    return path


def test_resume_refuses_another_store_but_not_another_cadence(tmp_path):
    s1, s2 = _store(tmp_path / "a.zarr", ["x", "y"]), _store(tmp_path / "b.zarr", ["x", "z"])
    cfg = ToyConfig(out=tmp_path / "r", store=s1, steps=2)
    fit(cfg)
    with pytest.raises(ConfigError, match="trained on store"):
        fit(replace(cfg, store=s2, steps=4))
    res = fit(replace(cfg, steps=4, ckpt_every=1, val_every=1, keep_last=1))  # cadences may change
    assert res.step == 4
    _store(s1, ["x", "w"])  # the same store with other content
    with pytest.raises(ConfigError, match="changed since the run"):
        fit(replace(cfg, steps=6))


def test_precision_bf16_close_to_fp32_and_fp16_scaled(tmp_path):
    a = fit(ToyConfig(out=tmp_path / "a", steps=20))
    b = fit(ToyConfig(out=tmp_path / "b", steps=20, precision="bf16"))
    assert b.metrics["loss"] == pytest.approx(a.metrics["loss"], rel=0.05, abs=0.02)
    c = fit(ToyConfig(out=tmp_path / "c", steps=4, precision="fp16"))
    assert "grad_scaler" in weights(c.out) and np.isfinite(c.metrics["loss"])


def test_grad_accumulation_equals_the_whole_batch(tmp_path):
    a = fit(ToyConfig(out=tmp_path / "a"))
    b = fit(ToyConfig(out=tmp_path / "b", grad_accum=2))
    torch.testing.assert_close(weights(b.out)["model"]["weight"], weights(a.out)["model"]["weight"],
                               rtol=1e-5, atol=1e-6)
    with pytest.raises(ConfigError, match="exceeds the batch"):
        split_batch(torch.zeros(2), 3)


def test_clipping_bounds_the_gradient_norm(tmp_path):
    res = fit(ToyConfig(out=tmp_path / "a", grad_clip=1e-3, lr=1.0, steps=2))
    w = weights(res.out)["model"]["weight"]
    torch.manual_seed(0)
    w0 = torch.nn.Linear(4, 1).weight.detach()
    assert float((w - w0).norm()) <= 2 * 1e-3 + 1e-6  # two steps of lr 1, each clipped to norm 1e-3


def test_lr_schedule():
    assert [scheduled_lr(1.0, s, 10, warmup=2) for s in (0, 1, 2, 9)] == [0.5, 1.0, 1.0, 1.0]
    assert scheduled_lr(1.0, 2, 10, 2, "cosine") == pytest.approx(1.0) and scheduled_lr(1.0, 10, 10, 2, "cosine") == pytest.approx(0)
    assert scheduled_lr(2.0, 6, 10, 2, "linear", 0.5) == pytest.approx(2.0 * (0.5 + 0.5 * 0.5))
    with pytest.raises(ConfigError, match="--precision"):
        ToyConfig(out=Path("x"), precision="fp8").validate_training()


COMMANDS = {  # the required options of each `t2s-train` command (nothing is read before --print-config)
    "vqvae": ["--store", "s.zarr", "--out", "o"],
    "touch-cnn": ["--store", "s.zarr", "--out", "o"],
    "contrastive": ["--store", "s.zarr", "--out", "o", "--vqvae", "v"],
    "diffusion": ["--store", "s.zarr", "--out", "o", "--vqvae", "v"],
    "fusion": ["--store", "s.zarr", "--out", "o", "--vqvae", "v"],
    "policy": ["--store", "s.zarr", "--out", "o", "--diffusion", "d"],
}


@pytest.mark.parametrize("command", sorted(COMMANDS))
def test_every_recipe_takes_the_trainer_options_a_config_file_and_print_config(command, tmp_path, monkeypatch):
    import tomllib

    from typer.testing import CliRunner

    from t2s_train.cli import app

    monkeypatch.chdir(tmp_path)
    f = tmp_path / "run.toml"
    f.write_text('seed = 7\nema = 0.25\nkeep_last = 3\n')
    res = CliRunner().invoke(app, [command, *COMMANDS[command], "--config", str(f), "--precision", "bf16",
                                   "--grad-clip", "1.5", "--seed", "9", "--print-config"])
    assert res.exit_code == 0, res.output
    cfg = tomllib.loads(res.stdout)
    assert (cfg["precision"], cfg["grad_clip"], cfg["ema"], cfg["keep_last"]) == ("bf16", 1.5, 0.25, 3)
    assert cfg["seed"] == 9  # the command line wins over the file
    assert not (tmp_path / "o").exists()  # printing trains nothing
    f.write_text('no_such_option = 1\n')
    res = CliRunner().invoke(app, [command, *COMMANDS[command], "--config", str(f), "--print-config"])
    assert res.exit_code == 2 and "no_such_option" in res.output


RECIPES = {"vqvae": "t2s_train.recipes.vqvae:TrainConfig", "touch-cnn": "t2s_train.recipes.touchcnn:TouchTrainConfig",
           "contrastive": "t2s_train.recipes.contrastive:ContrastiveTrainConfig",
           "diffusion": "t2s_train.recipes.diffusion:DiffusionTrainConfig",
           "fusion": "t2s_train.recipes.fusion:FusionTrainConfig", "policy": "t2s_train.recipes.policy:PolicyTrainConfig"}
HAND_WRITTEN = {"config", "print_config", "threads", "simulate_missing", "touch_cnn", "ground_truth_charts"}


def _as_read_back(v):
    """A config dict as its --print-config TOML reads back: None values left out, tuples as lists."""
    if isinstance(v, dict):
        return {k: _as_read_back(x) for k, x in v.items() if x is not None}
    return [_as_read_back(x) for x in v] if isinstance(v, (list, tuple)) else v


@pytest.mark.parametrize("command", sorted(COMMANDS))
def test_recipe_options_are_derived_from_the_config_so_their_defaults_are_the_presets(command, tmp_path, monkeypatch):
    """Issue 18: a command's options are its recipe config's fields with no default of their own — every
    scalar field is an option, every field (dicts too) is settable with --config FILE.toml, and
    --print-config without options is ``Config.for_preset(preset, …)``, for every preset."""
    import dataclasses
    import importlib
    import tomllib
    import typing

    import typer
    from typer.testing import CliRunner

    from t2s_train._cli_util import option_type
    from t2s_train.cli import app

    monkeypatch.chdir(tmp_path)
    module, name = RECIPES[command].split(":")
    cls = getattr(importlib.import_module(module), name)
    presets = list(importlib.import_module(module).DEFAULTS)
    params = {p.name: p for p in typer.main.get_command(app).commands[command].params}
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        if f.name == "preset":
            assert params["config"].default == f.default
            continue
        if option_type(hints[f.name]) is None:
            assert typing.get_origin(hints[f.name]) is dict or dict in typing.get_args(hints[f.name]) or \
                any(typing.get_origin(a) is dict for a in typing.get_args(hints[f.name])), f.name
            continue  # a dict: --config FILE.toml (below)
        assert f.name in params, f"{cls.__name__}.{f.name} has no option"
        assert "--" + f.name.replace("_", "-") in params[f.name].opts
        assert f.metadata.get("help"), f"{cls.__name__}.{f.name} has no help"
    for p in params.values():  # no option holds a default of its own: unset = the preset's
        if p.name not in HAND_WRITTEN:
            assert p.required or p.default is None, (p.name, p.default)
    required = dict(zip(COMMANDS[command][::2], COMMANDS[command][1::2]))
    for preset in presets:
        ref = cls.for_preset(preset, **{k[2:]: tmp_path / v for k, v in required.items()})
        res = CliRunner().invoke(app, [command, *COMMANDS[command], "--config", preset, "--print-config"])
        assert res.exit_code == 0, res.output
        assert tomllib.loads(res.stdout) == _as_read_back(ref.to_dict())
        help = {n: params[n].help for n in params}
        for n in params:  # the help shows the presets' values where they differ
            values = {repr(getattr(cls.for_preset(q, **{k[2:]: tmp_path / v for k, v in required.items()}), n, None))
                      for q in presets}
            if n in {f.name for f in dataclasses.fields(cls)} and len(values) > 1:
                assert "the preset's" in help[n], (n, help[n])
        f = tmp_path / f"{preset}.toml"
        f.write_text(res.stdout)  # every field's value, read back from a --config file
        again = CliRunner().invoke(app, [command, *COMMANDS[command], "--config", str(f), "--print-config"])
        assert again.exit_code == 0, again.output
        assert again.stdout == res.stdout
    assert not (tmp_path / "o").exists()


def test_config_file_tables_and_options_of_dict_keys_take_the_same_precedence(tmp_path, monkeypatch):
    """--queue (a key of the moco dict) wins over the file's [moco] table, which updates the preset's;
    a TOML value of the wrong type is refused with the key named."""
    import tomllib

    from typer.testing import CliRunner

    from t2s_train.cli import app

    monkeypatch.chdir(tmp_path)
    f = tmp_path / "cl.toml"
    f.write_text('preset = "paper"\nmax_grasps = 3\n[moco]\nqueue_size = 64\ntemperature = 0.3\n')
    res = CliRunner().invoke(app, ["contrastive", *COMMANDS["contrastive"], "--config", str(f), "--queue", "16",
                                   "--max-grasps", "4", "--print-config"])
    assert res.exit_code == 0, res.output
    cfg = tomllib.loads(res.stdout)
    assert (cfg["preset"], cfg["max_grasps"], cfg["moco"]["queue_size"], cfg["moco"]["temperature"]) == \
        ("paper", 4, 16, 0.3)
    assert cfg["moco"]["momentum"] == 0.999  # the paper preset's, kept
    f.write_text('steps = "many"\n')
    res = CliRunner().invoke(app, ["vqvae", *COMMANDS["vqvae"], "--config", str(f), "--print-config"])
    assert res.exit_code == 2 and "steps must be int" in res.output, res.output
    f.write_text('betas = [0.8, 0.95]\nsurface_band = 3\n')  # a list as the tuple, an int as the float
    res = CliRunner().invoke(app, ["vqvae", *COMMANDS["vqvae"], "--config", str(f), "--betas", "0.7", "0.9",
                                   "--print-config"])
    assert res.exit_code == 0, res.output
    cfg = tomllib.loads(res.stdout)
    assert cfg["betas"] == [0.7, 0.9] and cfg["surface_band"] == 3.0 and isinstance(cfg["surface_band"], float)


@pytest.mark.parametrize("command", ["vqvae", "contrastive", "policy"])
def test_dict_key_options_are_declared_once_and_set_the_same_config_on_the_cli_and_in_a_pipeline(
        command, tmp_path, monkeypatch):
    """A recipe's SUBS (``--ch``, ``--queue``, ``--sample-steps`` …) are options of both ``t2s-train`` and
    its pipeline step kind, named apart from its fields; each value given lands in the same dict key of
    the config (the preset's other keys kept), the same config from either side."""
    import dataclasses
    import tomllib

    from typer.testing import CliRunner

    from t2s_train import steps
    from t2s_train.cli import app
    from t2s_train.subs import subs_of

    kind = {"vqvae": steps.TRAIN_VQVAE, "contrastive": steps.TRAIN_CONTRASTIVE, "policy": steps.TRAIN_POLICY}[command]
    cls = type(kind.build({k: str(tmp_path / k) for k, o in kind.options().items() if o.required}).config)
    subs = subs_of(cls)
    assert subs and not set(subs) & {f.name for f in dataclasses.fields(cls)}
    values = {int: 7, float: 0.25, str: "oracle"}
    given = {name: values[sub.type] for name, sub in subs.items()}
    opts = kind.options()
    assert all(opts[n].type == {int: "int", float: "float", str: "str"}[s.type] for n, s in subs.items())
    monkeypatch.chdir(tmp_path)
    flags = [a for n, v in given.items() for a in ("--" + n.replace("_", "-"), str(v))]
    res = CliRunner().invoke(app, [command, *COMMANDS[command], *flags, "--print-config"])
    assert res.exit_code == 0, res.output
    from_cli = tomllib.loads(res.stdout)
    args = COMMANDS[command]
    positional = {flag[2:]: str(tmp_path / v) for flag, v in zip(args[::2], args[1::2])}
    from_step = kind.build({**positional, **given}).config.to_dict()
    preset = kind.build(positional).config.to_dict()
    for name, sub in subs.items():
        assert from_cli[sub.field][sub.key] == from_step[sub.field][sub.key] == given[name]
        assert given[name] != preset[sub.field].get(sub.key)  # the option changed the preset's value
        others = {k for k in preset[sub.field] if k not in {s.key for s in subs.values() if s.field == sub.field}}
        assert {k: from_step[sub.field][k] for k in others} == {k: preset[sub.field][k] for k in others}
        assert json.loads(json.dumps(from_step[sub.field])) == from_cli[sub.field]


def test_a_config_file_table_updates_the_presets_dict_key_by_key(tmp_path, monkeypatch):
    """A [schedule] table (a dict the preset may set, passed whole by for_preset) keeps the preset's other keys."""
    import tomllib

    from typer.testing import CliRunner

    from t2s_train.cli import app
    from t2s_train.recipes import diffusion

    monkeypatch.chdir(tmp_path)
    monkeypatch.setitem(diffusion.DEFAULTS, "tiny", {**diffusion.DEFAULTS["tiny"],
                                                    "schedule": {"num_train_timesteps": 500, "beta_end": 0.02}})
    f = tmp_path / "d.toml"
    f.write_text("[schedule]\nbeta_end = 0.015\n")
    res = CliRunner().invoke(app, ["diffusion", *COMMANDS["diffusion"], "--config", str(f), "--print-config"])
    assert res.exit_code == 0, res.output
    assert tomllib.loads(res.stdout)["schedule"] == {"num_train_timesteps": 500, "beta_end": 0.015}
