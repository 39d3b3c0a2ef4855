"""Data-parallel training (issue 8): the torchrun code path on CPU (gloo), one process and two."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from test_diffusion import _cfg, store, vq  # noqa: F401  (the synthetic latent store, VQ-VAE stand-in, micro config)


pytestmark = pytest.mark.usefixtures("one_thread")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _losses(run_dir: Path) -> list[float]:
    return [float(r.split(",")[3]) for r in (run_dir / "metrics.csv").read_text().splitlines()[1:]]


def test_one_rank_ddp_path_equals_the_plain_run(store, vq, tmp_path, request):
    """torchrun --nproc_per_node 1: process group, DDP wrapper, sharded sampler, rank-0 writes —
    and exactly the single-process result (same batches, same noise, gradients averaged over 1)."""
    import torch.distributed as dist

    from t2s_train import distributed
    from t2s_train.checkpoint import load_checkpoint
    from t2s_train.recipes.diffusion import run

    run(_cfg(store, tmp_path / "plain", vq, mode="TV", steps=4))
    request.getfixturevalue("torchrun_one_rank")
    assert distributed.from_env() == distributed.DistContext(0, 1, 0, True)
    run(_cfg(store, tmp_path / "ddp", vq, mode="TV", steps=4))
    assert not dist.is_initialized()  # the group the run created is torn down
    a, b = (load_checkpoint(tmp_path / x)["model"] for x in ("plain", "ddp"))
    assert a.keys() == b.keys()
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=0, atol=1e-6, msg=k)
    assert _losses(tmp_path / "plain") == pytest.approx(_losses(tmp_path / "ddp"), abs=1e-6)


def test_shard_splits_a_global_batch():
    from t2s_train.distributed import DistContext, shard

    batch = list(range(10))
    parts = [shard(batch, DistContext(r, 3, r, True)) for r in range(3)]
    assert parts == [[0, 3, 6, 9], [1, 4, 7], [2, 5, 8]]
    assert sorted(sum(parts, [])) == batch and shard(batch, DistContext()) == batch


SCRIPT = """
import sys, json
sys.path.insert(0, {tests!r})
import torch
torch.set_num_threads(1)
from pathlib import Path
from test_diffusion import _cfg
from t2s_train.recipes.diffusion import run
res = run(_cfg(Path({store!r}), Path({out!r}), Path({vq!r}), mode="T", steps=4, ckpt_every=2))
import os
Path({tmp!r}, "rank" + os.environ["RANK"] + ".json").write_text(json.dumps({{"step": res.step, **res.metrics}}))
"""


def test_two_ranks_under_torchrun(store, vq, tmp_path):
    """A real 2-process gloo run launched by torchrun: both ranks finish in step, the parameters of the
    two ranks are checked identical inside the run (distributed.check_in_sync), rank 0 alone writes."""
    out = tmp_path / "run2"
    script = tmp_path / "train.py"
    script.write_text(SCRIPT.format(tests=str(Path(__file__).parent), store=str(store), out=str(out), vq=str(vq),
                                    tmp=str(tmp_path)))
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    r = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2",
                        "--master_addr", "127.0.0.1", "--master_port", str(_free_port()), str(script)],
                       capture_output=True, text=True, timeout=240, env=env)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-3000:]
    m0, m1 = (json.loads((tmp_path / f"rank{r}.json").read_text()) for r in (0, 1))
    assert m0["step"] == m1["step"] == 4
    assert m0["loss"] == pytest.approx(m1["loss"], rel=1e-9)  # the logged loss is the mean over the ranks
    assert sorted(p.name for p in out.glob("step-*.ckpt")) == ["step-000000002.ckpt", "step-000000004.ckpt"]
    assert len(_losses(out)) == 4 and json.loads((out / "config.json").read_text())["batch_size"] == 2


def test_recipes_that_are_not_data_parallel_refuse_several_ranks(monkeypatch, tmp_path):
    from t2s_train.errors import ConfigError
    from t2s_train.recipes.contrastive import ContrastiveTrainConfig, run

    for k, v in {"RANK": "0", "WORLD_SIZE": "2", "LOCAL_RANK": "0"}.items():
        monkeypatch.setenv(k, v)
    from t2s_train.recipes import policy, vqvae

    with pytest.raises(ConfigError, match="not data-parallel.*WORLD_SIZE=2"):
        run(ContrastiveTrainConfig.for_preset("tiny", tmp_path / "s.zarr", tmp_path / "o", tmp_path / "vq"))
    with pytest.raises(ConfigError, match="vqvae is not data-parallel"):
        vqvae.run(vqvae.TrainConfig.for_preset("tiny", tmp_path / "s.zarr", tmp_path / "o"))
    with pytest.raises(ConfigError, match="policy is not data-parallel"):
        policy.run(policy.PolicyTrainConfig.for_preset("tiny", tmp_path / "s.zarr", tmp_path / "d", tmp_path / "o"))
