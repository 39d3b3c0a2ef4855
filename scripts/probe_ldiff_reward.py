"""Does Eq. 5's reward tell grasps apart?  A diagnostic of a CPU-protocol run (docs/models.md, "Exploration
policy", "On the CPU protocol").

For the first ``--objects`` train objects of ``--store``: a first grasp a drawn per object (numpy
default_rng(0)), then the second grasp nearest to a on the action sphere ("near"), the opposite one
("far") and the one at 90° ("mid"). It prints the mean drop of L_diff (env.Reconstructor.losses: the
object's stored latent, its fixed (t, ε) draws) and the share of R = 1 (Eq. 5) for the first grasp and
for each kind of second grasp:

- ``--stratified``: ``--draws`` (t, ε) pairs with t stratified over [0, T) (the reward's default draws);
- otherwise at one fixed timestep per ``--t`` value (``--draws`` ε draws each; the paper writes the
  reward as L_diff(t, n)).

Also (``--replay CKPT``): the rewards of a policy run's replay buffer against the novelty of the action
(the largest cosine between its grasp direction and the directions already tried).

    python scripts/probe_ldiff_reward.py --store runs/cpu-protocol/cpu.zarr \
        --diffusion runs/cpu-protocol/runs/diffusion-T --stratified --draws 32
    python scripts/probe_ldiff_reward.py --store ... --diffusion ... --t 250 600 900 --draws 8
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch


def grasp_sets(objs, P: np.ndarray) -> list[tuple[int, tuple[int, ...]]]:
    rng = np.random.default_rng(0)
    rows = []
    for i in objs:
        a = int(rng.integers(len(P)))
        cos = P @ P[a]
        near = int(np.argmax(np.where(np.arange(len(P)) == a, -9.0, cos)))
        far, mid = int(np.argmin(cos)), int(np.argmin(np.abs(cos)))
        rows += [(int(i), ()), (int(i), (a,)), (int(i), (a, near)), (int(i), (a, far)), (int(i), (a, mid))]
    return rows


def report(L: np.ndarray, label: str) -> None:
    d1 = L[:, 0] - L[:, 1]
    parts = [f"first {d1.mean():.4f} R {np.mean(d1 >= 0):.2f}"]
    drops = {}
    for k, name in ((2, "near"), (3, "far"), (4, "mid")):
        drops[name] = d = L[:, 1] - L[:, k]
        parts.append(f"{name} {d.mean():.4f} R {np.mean(d >= 0):.2f}")
    parts.append(f"far > near on {np.mean(drops['far'] > drops['near']):.2f} of objects")
    print(f"{label}: " + " | ".join(parts), flush=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--store", required=True)
    ap.add_argument("--diffusion", required=True)
    ap.add_argument("--objects", type=int, default=24)
    ap.add_argument("--draws", type=int, default=8)
    ap.add_argument("--stratified", action="store_true")
    ap.add_argument("--t", type=int, nargs="*", default=[250, 600, 900])
    ap.add_argument("--replay", help="a policy run's checkpoint: its replay rewards against action novelty")
    ap.add_argument("--threads", type=int, default=2)
    a = ap.parse_args()
    torch.set_num_threads(a.threads)

    import t2s_train.diffusion_eval as de
    from t2s_data.sphere import action_directions
    from t2s_train.policy.env import ReconSettings, Reconstructor

    P = action_directions()
    if a.replay:
        from t2s_train.checkpoint import load_checkpoint  # weights_only=True

        r = load_checkpoint(a.replay)["replay"]["data"]
        act, rew, mn = r["action"].numpy(), r["reward"].numpy(), r["mask_next"].numpy()
        near = []
        for k in range(len(act)):
            m = mn[k].copy()
            m[act[k]] = False
            tried = np.flatnonzero(m)
            near.append(float(np.max(P[tried] @ P[act[k]])) if len(tried) else np.nan)
        near = np.asarray(near)
        print(f"replay: {len(act)} transitions, mean reward {rew.mean():.3f}")
        for lo, hi in ((-1, 0), (0, 0.5), (0.5, 0.8), (0.8, 1.01)):
            s = np.isfinite(near) & (near >= lo) & (near < hi)
            print(f"  largest cos to a tried grasp in [{lo}, {hi}): {s.sum()} transitions, "
                  f"mean reward {rew[s].mean() if s.sum() else float('nan'):.3f}")
        return
    settings = ReconSettings(loss_draws=a.draws, batch_size=32)
    if a.stratified:
        r = Reconstructor(a.store, a.diffusion, settings, need_decoder=False)
        rows = grasp_sets(r.objects("train")[: a.objects], P)
        t0 = time.perf_counter()
        report(np.asarray(r.losses(rows)).reshape(-1, 5), f"{a.draws} stratified draws ({time.perf_counter() - t0:.0f} s)")
        return
    fixed = {"t": 0}

    def draws(seed, n, T, shape):  # the reward's draws at one timestep: ε from the object's seed, t fixed
        gen = torch.Generator().manual_seed(int(seed))
        return torch.full((n,), fixed["t"], dtype=torch.long), torch.randn((n,) + tuple(shape), generator=gen)

    de.loss_draws = draws
    r = Reconstructor(a.store, a.diffusion, settings, need_decoder=False)
    rows = grasp_sets(r.objects("train")[: a.objects], P)
    for t in a.t:
        fixed["t"] = t
        r._loss.clear()
        t0 = time.perf_counter()
        report(np.asarray(r.losses(rows)).reshape(-1, 5), f"t = {t}, {a.draws} ε draws ({time.perf_counter() - t0:.0f} s)")


if __name__ == "__main__":
    main()
