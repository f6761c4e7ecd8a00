"""apclab benchmarks (never part of the test suite): `make bench` or `python benchmarks/bench.py`.

1. Training throughput: the paper's gridworld algorithm written the straightforward way (one episode at a time:
   tau Adam steps on s2, then one learning step) against apclab's batched training, same process, alternating
   rounds; episodes/s of each and the ratio (median over rounds). Correctness first: both give the same s2.
2. Arithmetic efficiency: FLOPs per trained episode from the model's shapes, achieved FLOP/s, and the share of
   the fp32 matmul peak measured in the same run, for batch sizes 64 to 4096.
3. Online inference latency: one `observe()` for one agent, one thread.
Writes benchmarks/results.json and prints a table.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from apclab.config import preset
from apclab.data import collect_rooms
from apclab.envs.layouts import INFERENCE_ROOMS, load_rooms, select_rooms
from apclab.inference import OnlineInference, infer
from apclab.models.apc import APC
from apclab.training import build, to_tensors, train_step


def naive_episode(model: APC, opt: torch.optim.Optimizer, cfg, obs: torch.Tensor, actions: torch.Tensor):
    """One episode the plain way: eq. 1-2 with torch.optim.Adam on a (1, d) s2, then eq. 3-4."""
    params = list(model.parameters())
    for p in params:
        p.requires_grad_(False)
    s2 = torch.zeros(1, model.cfg.d, requires_grad=True)
    s2_opt = torch.optim.Adam([s2], lr=cfg.inference.eta, betas=(cfg.inference.adam_beta1, cfg.inference.adam_beta2),
                              eps=cfg.inference.adam_eps)
    for t in range(actions.shape[0]):
        pred, _ = model.predict(s2, obs[None, t : t + 1], actions[None, t : t + 1])
        loss = ((pred - obs[None, t + 1 : t + 2]) ** 2).sum() + cfg.inference.lam * (s2**2).sum()
        s2_opt.zero_grad()
        loss.backward()
        s2_opt.step()
    for p in params:
        p.requires_grad_(True)
    pred, _ = model.predict(s2.detach(), obs[None, :-1], actions[None])
    loss = ((pred - obs[None, 1:]) ** 2).sum()
    opt.zero_grad()
    loss.backward()
    opt.step()
    return s2.detach()


def flops_per_episode(model: APC, tau: int, steps: int) -> int:
    """Multiply-adds x 2 of one trained episode (basis variant, window `current`), from the shapes."""
    n, k = model.obs_dim, model.cfg.n_basis
    f_h = model.hypernet.flops()
    lower = 2 * n * k * n  # s_t^T M_k[a_t] for all k
    mix = 2 * k * n
    inference = tau * lower + tau * steps * (2 * f_h + 2 * mix)  # forward + input-gradient backward
    learning = 3 * f_h + 3 * tau * lower + 3 * tau * mix  # forward + backward (weight and input grads)
    return inference + learning


def matmul_peak_gflops(size: int = 2048, reps: int = 10) -> float:
    a, b = torch.randn(size, size), torch.randn(size, size)
    torch.matmul(a, b)
    best = float("inf")
    for _ in range(reps):
        t0 = time.perf_counter()
        torch.matmul(a, b)
        best = min(best, time.perf_counter() - t0)
    return 2 * size**3 / best / 1e9


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--naive-episodes", type=int, default=60)
    ap.add_argument("--batch", type=int, default=1024)
    ap.add_argument("--out", default=str(Path(__file__).with_name("results.json")))
    args = ap.parse_args()

    cfg = preset("paper")  # the paper's algorithm: one Adam step on s2 per transition
    tau = 15
    rooms = select_rooms(load_rooms(), INFERENCE_ROOMS, "<builtin>")
    ds = collect_rooms(rooms, 8192, tau, seed=1)
    obs, act = to_tensors(ds)

    # Correctness: the same initial weights and data give the same s2 for one episode.
    model, _ = build(cfg, ds.obs_dim, 4)
    batched_s2 = infer(model, obs[:64], act[:64], cfg.inference)[0]
    naive_model, naive_opt = build(cfg, ds.obs_dim, 4)
    naive_s2 = naive_episode(naive_model, naive_opt, cfg, obs[0], act[0])[0]
    s2_gap = float((batched_s2 - naive_s2).abs().max())
    assert s2_gap < 1e-5, s2_gap

    naive_rates, batched_rates = [], []
    bcfg = replace(cfg, train=replace(cfg.train, batch_size=args.batch))
    bmodel, bopt = build(bcfg, ds.obs_dim, 4)
    for r in range(args.rounds):
        t0 = time.perf_counter()
        for i in range(args.naive_episodes):
            naive_episode(naive_model, naive_opt, cfg, obs[i], act[i])
        naive_rates.append(args.naive_episodes / (time.perf_counter() - t0))
        idx = np.random.default_rng(r).choice(ds.n_episodes, args.batch, replace=False)
        t0 = time.perf_counter()
        reps = 3
        for _ in range(reps):
            train_step(bmodel, bopt, bcfg, obs[idx], act[idx])
        batched_rates.append(reps * args.batch / (time.perf_counter() - t0))
    naive, batched = statistics.median(naive_rates), statistics.median(batched_rates)

    peak = matmul_peak_gflops()
    fpe = flops_per_episode(bmodel, tau, cfg.inference.steps_per_transition)
    by_batch = []
    for b in (64, 256, 1024, 4096):
        c = replace(cfg, train=replace(cfg.train, batch_size=b))
        m, o = build(c, ds.obs_dim, 4)
        idx = np.arange(b) % ds.n_episodes
        train_step(m, o, c, obs[idx], act[idx])
        t0 = time.perf_counter()
        reps = max(1, 4096 // b)
        for _ in range(reps):
            train_step(m, o, c, obs[idx], act[idx])
        eps = reps * b / (time.perf_counter() - t0)
        by_batch.append({"batch": b, "episodes_per_s": eps, "gflops": eps * fpe / 1e9,
                         "peak_share": eps * fpe / 1e9 / peak})

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    online = OnlineInference(model, cfg.inference)
    lat = []
    for i in range(2000):
        e, t = divmod(i, tau)
        if t == 0:
            online.reset()
        t0 = time.perf_counter()
        online.observe(ds.obs[e, t], int(ds.actions[e, t]), ds.obs[e, t + 1])
        lat.append((time.perf_counter() - t0) * 1e6)
    torch.set_num_threads(threads)
    lat = lat[100:]
    at_batch = next(r for r in by_batch if r["batch"] == 1024)
    results = {
        "machine": {"cpu": platform.processor() or platform.machine(), "threads": threads,
                    "torch": torch.__version__},
        "naive_episodes_per_s": naive, "batched_episodes_per_s": batched, "train_ratio": batched / naive,
        "batch": args.batch, "s2_max_abs_diff": s2_gap,
        "flops_per_episode": fpe, "matmul_peak_gflops": peak, "peak_share": at_batch["peak_share"],
        "by_batch": by_batch,
        "observe_median_us": float(np.median(lat)), "observe_p99_us": float(np.percentile(lat, 99)),
    }
    Path(args.out).write_text(json.dumps(results, indent=1))
    print(f"naive (one episode at a time) {naive:10.0f} episodes/s")
    print(f"batched (batch {args.batch})      {batched:10.0f} episodes/s   ratio {batched / naive:.1f}x")
    print(f"fp32 matmul peak             {peak:10.1f} GFLOP/s; {fpe / 1e6:.2f} MFLOP per trained episode")
    for r in by_batch:
        print(f"  batch {r['batch']:5d}: {r['episodes_per_s']:9.0f} episodes/s  {r['gflops']:6.1f} GFLOP/s  "
              f"{r['peak_share']:.0%} of peak")
    print(f"online observe(): median {results['observe_median_us']:.0f} us, p99 {results['observe_p99_us']:.0f} us")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
