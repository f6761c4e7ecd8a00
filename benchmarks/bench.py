"""apclab benchmarks (never part of the test suite): `make bench` or `python benchmarks/bench.py`.

1. Training throughput: the paper's gridworld algorithm written the straightforward way (one episode at a time:
   tau Adam steps on s2, then one learning step) against apclab's batched training, same process, alternating
   rounds; episodes/s of each and the ratio (median over rounds). Correctness first: both give the same s2.
2. Arithmetic efficiency: FLOPs per trained episode from the model's shapes, achieved FLOP/s, and the share of
   the fp32 matmul peak measured in the same run (the faster of torch.matmul and oneDNN on a 2048^2 product),
   for batch sizes 64 to 4096; the same with `model.precision = "bf16"` where oneDNN has bfloat16 products
   (AVX512-BF16, AMX or AVX-512; on an AVX2 CPU torch's fallback takes minutes, so the bf16 keys are null).
3. Online inference latency: one `observe()` for one agent, one thread.
4. Scaling: episodes/s and peak memory as tau, d and the number of (generated) rooms grow, each in a process
   of its own.
5. Online inference for N agents at once (`observe_batch_us` on one thread, `observe_batch_us_all_threads` on
   all, online_agents.py), the planners' model evaluations per second (planning_rate.py, debug hierarchy) and
   the image model's training frames/s (vision_rate.py, `--vision-presets`, default small; the paper preset's
   step takes a minute or more on 2 CPU cores).
Writes benchmarks/results.json and prints a table. docs/performance.md has the numbers and the machine.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch

from apclab import collect, kernels
from apclab.config import Config, InferenceConfig, preset
from apclab.envs.layouts import INFERENCE_ROOMS, LayoutError, load_rooms, parse_rooms, select_rooms
from apclab.inference import OnlineInference, infer
from apclab.models.apc import APC
from apclab.training import build, to_tensors, train_step

sys.path.insert(0, str(Path(__file__).parent))  # the sibling benchmarks, also when imported from elsewhere
from online_agents import agent_latencies  # noqa: E402
from planning_rate import planning_rates  # noqa: E402
from vision_rate import vision_rate  # noqa: E402


def naive_episode(model: APC, opt: torch.optim.Optimizer, cfg: Config, obs: torch.Tensor, actions: torch.Tensor):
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


def flops_plain(model: APC, tau: int, steps: int) -> int:
    """FLOPs of one trained episode as the plain algorithm computes it (basis variant, window `current`):
    every step contracts s_t with all K basis matrices, runs H forward and back; learning 3x a forward."""
    n, k = model.obs_dim, model.cfg.n_basis
    f_h = model.hypernet.flops()
    lower, mix = 2 * n * k * n, 2 * k * n
    return tau * steps * (2 * f_h + lower + 2 * mix) + 3 * (f_h + tau * (lower + mix))


def flops_batched(model: APC, tau: int, inf: InferenceConfig) -> int:
    """FLOPs of one trained episode as apclab's batched path computes it, from the shapes.

    Inference: s_t^T M_k[a_t] costs none (the gridworld's one-hot observations, which every benchmark here uses:
    their row of M is gathered, not multiplied; other observations would add 2 n K n a transition); per Adam
    step H forward + its input gradient (2 f_h) and the error term and its gradient in w (4 K n per transition
    in the window); the first step maps through H's
    Jacobian at s2 = 0 instead (2 K d; the Jacobian itself is K rows per batch). Learning: forward + backward
    (3x a forward) of H and of `BasisTransition.predict` in the order it takes."""
    n, k, d = model.obs_dim, model.cfg.n_basis, model.cfg.d
    f_h = model.hypernet.flops()
    total, first = 0, True
    for t in range(1, tau + 1):
        window = t if inf.window == "seen" else 1
        for _ in range(inf.steps_per_transition):
            total += 4 * k * n * window + (2 * k * d if first else 2 * f_h)
            first = False
    return total + 3 * (f_h + model.transition.flops_predict(tau))


def matmul_peaks(size: int = 2048, reps: int = 10) -> dict[str, float]:
    """GFLOP/s of a size^2 x size^2 product: torch.matmul (MKL) and oneDNN in fp32, and bfloat16."""
    a, b = torch.randn(size, size), torch.randn(size, size)
    bt, a16, b16 = b.t().contiguous().t(), a.bfloat16(), b.bfloat16()
    runs = {"mkl_fp32": lambda: torch.matmul(a, b)}
    if kernels.HAVE_ONEDNN_BF16:  # elsewhere torch's fallback takes minutes for one product
        runs["bf16"] = lambda: torch.matmul(a16, b16)
    if kernels.HAVE_ONEDNN:
        runs["onednn_fp32"] = lambda: torch.ops.mkldnn._linear_pointwise(a, bt, None, "none", [], "")
    out = {}
    for name, f in runs.items():
        f()
        best = float("inf")
        for _ in range(reps):
            t0 = time.perf_counter()
            f()
            best = min(best, time.perf_counter() - t0)
        out[name] = 2 * size**3 / best / 1e9
    return out


def load() -> float:
    return os.getloadavg()[0]


def rate_of_train_steps(model, opt, cfg, obs, act, reps: int) -> float:
    t0 = time.perf_counter()
    for _ in range(reps):
        train_step(model, opt, cfg, obs, act)
    return reps * obs.shape[0] / (time.perf_counter() - t0)


def random_rooms(count: int, seed: int, side: int = 5) -> list:
    """`count` distinct random side x side rooms (walls with probability 0.2, free cells 4-connected)."""
    rng, rooms, seen = np.random.default_rng(seed), [], set()
    while len(rooms) < count:
        free = rng.random((side, side)) > 0.2
        rows = ["".join("." if f else "#" for f in row) for row in free]
        if "".join(rows) in seen:
            continue
        try:
            (room,) = parse_rooms(f"[r{len(rooms)}]\n" + "\n".join(rows) + "\n", "random").values()
        except LayoutError:  # not connected, or no free cell: draw again
            continue
        seen.add("".join(rows))
        rooms.append(room)
    return rooms


def scaling_case(tau: int, d: int, n_rooms: int, generated: bool, batch: int, reps: int) -> dict:
    """Run in a process of its own: episodes/s of `train_step` and the peak RSS its steps add."""
    rooms = random_rooms(n_rooms, seed=n_rooms) if generated else select_rooms(load_rooms(), INFERENCE_ROOMS, "b")
    ds = collect.rooms(rooms, max(batch, 40 * n_rooms), tau, seed=1)
    cfg = preset("paper")
    cfg = replace(cfg, model=replace(cfg.model, d=d), train=replace(cfg.train, batch_size=batch))
    model, opt = build(cfg, ds.obs_dim, 4)
    obs, act = to_tensors(ds, np.arange(batch))
    Path("/proc/self/clear_refs").write_text("5")  # reset the peak RSS (VmHWM) to the current RSS
    base = _status_kib("VmRSS")
    train_step(model, opt, cfg, obs, act)
    rates = [rate_of_train_steps(model, opt, cfg, obs, act, reps) for _ in range(3)]
    peak = _status_kib("VmHWM")
    return {"tau": tau, "d": d, "rooms": n_rooms, "generated": generated, "episodes_in_dataset": ds.n_episodes,
            "batch": batch,
            "episodes_per_s": max(rates), "us_per_episode": 1e6 / max(rates),
            "us_per_transition": 1e6 / max(rates) / tau, "peak_mib": (peak - base) / 1024, "rss_mib": peak / 1024,
            "mflop_per_episode": flops_batched(model, tau, cfg.inference) / 1e6}


def _status_kib(key: str) -> int:
    """A `kB` line of /proc/self/status (VmRSS: resident now, VmHWM: its peak)."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(key + ":"):
            return int(line.split()[1])
    raise KeyError(key)


def scaling(batch: int) -> list[dict]:
    cases = ([(t, 32, 5, False) for t in (5, 10, 15, 25, 50)] + [(15, d, 5, False) for d in (8, 16, 64)]
             + [(15, 32, r, True) for r in (5, 50, 500)])
    best: dict[int, dict] = {}
    for _ in range(2):  # two passes, each case in a fresh process; the faster of the two is kept
        for i, case in enumerate(cases):
            out = subprocess.run([sys.executable, __file__, "--scaling-case", json.dumps([*case, batch, 2])],
                                 capture_output=True, text=True, check=True)
            row = {**json.loads(out.stdout.strip().splitlines()[-1]), "load": load()}
            if i not in best or row["episodes_per_s"] > best[i]["episodes_per_s"]:
                best[i] = row
    return [best[i] for i in range(len(cases))]


def online_latency(model: APC, inf: InferenceConfig, ds, tau: int, n: int = 3000) -> list[float]:
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    online = OnlineInference(model, inf)
    lat = []
    for i in range(n):
        e, t = divmod(i, tau)
        if t == 0:
            online.reset()
        t0 = time.perf_counter()
        online.observe(ds.obs[e, t], int(ds.actions[e, t]), ds.obs[e, t + 1])
        lat.append((time.perf_counter() - t0) * 1e6)
    torch.set_num_threads(threads)
    return lat[200:]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--naive-episodes", type=int, default=60)
    ap.add_argument("--batch", type=int, default=1024)
    ap.add_argument("--scaling", action="store_true", help="also the scaling table (item 4: 22 fresh processes, "
                    "about 3 minutes on 2 Xeon cores; docs/performance.md's table comes from such a run)")
    ap.add_argument("--vision-presets", default="small", help="image-model presets to time (comma-separated)")
    ap.add_argument("--scaling-case", help=argparse.SUPPRESS)
    ap.add_argument("--out", default=str(Path(__file__).with_name("results.json")))
    args = ap.parse_args()
    if args.scaling_case:
        print(json.dumps(scaling_case(*json.loads(args.scaling_case))))
        return

    load_start = load()
    have_bf16 = kernels.HAVE_ONEDNN_BF16
    cfg = preset("paper")  # the paper's algorithm: one Adam step on s2 per transition
    tau = 15
    rooms = select_rooms(load_rooms(), INFERENCE_ROOMS, "<builtin>")
    ds = collect.rooms(rooms, 8192, tau, seed=1)
    obs, act = to_tensors(ds)

    marks = [("setup", time.perf_counter())]  # the wall time of each part, into results.json
    # Correctness: the same initial weights and data give the same s2 for one episode.
    model, _ = build(cfg, ds.obs_dim, 4)
    batched_s2 = infer(model, obs[:64], act[:64], cfg.inference)[0]
    naive_model, naive_opt = build(cfg, ds.obs_dim, 4)
    naive_s2 = naive_episode(naive_model, naive_opt, cfg, obs[0], act[0])[0]
    s2_gap = float((batched_s2 - naive_s2).abs().max())
    assert s2_gap < 1e-5, s2_gap

    # 1. Alternating rounds: the naive loop, then batched training, then batched in bf16.
    naive_rates, batched_rates, bf16_rates = [], [], []
    bcfg = replace(cfg, train=replace(cfg.train, batch_size=args.batch))
    hcfg = replace(bcfg, model=replace(bcfg.model, precision="bf16"))
    bmodel, bopt = build(bcfg, ds.obs_dim, 4)
    hmodel, hopt = build(hcfg, ds.obs_dim, 4)
    # one warm-up update each, as the naive side had its episode above: a process's first update pays once for
    # what every later one reuses (numba's kernels loaded, oneDNN's primitives made: about 0.4 s here), which
    # would otherwise fall into the first round
    warm = np.arange(args.batch) % ds.n_episodes
    train_step(bmodel, bopt, bcfg, obs[warm], act[warm])
    if have_bf16:
        train_step(hmodel, hopt, hcfg, obs[warm], act[warm])
    for r in range(args.rounds):
        t0 = time.perf_counter()
        for i in range(args.naive_episodes):
            naive_episode(naive_model, naive_opt, cfg, obs[i], act[i])
        naive_rates.append(args.naive_episodes / (time.perf_counter() - t0))
        idx = np.random.default_rng(r).choice(ds.n_episodes, args.batch, replace=False)
        batched_rates.append(rate_of_train_steps(bmodel, bopt, bcfg, obs[idx], act[idx], 3))
        if have_bf16:
            bf16_rates.append(rate_of_train_steps(hmodel, hopt, hcfg, obs[idx], act[idx], 3))
    naive, batched = (statistics.median(x) for x in (naive_rates, batched_rates))
    bf16 = statistics.median(bf16_rates) if have_bf16 else None
    load_train = load()

    marks.append(("training_ratio", time.perf_counter()))
    # 2. Arithmetic efficiency.
    peaks = matmul_peaks()
    peak = max(peaks["mkl_fp32"], peaks.get("onednn_fp32", 0.0))
    fpe = flops_batched(bmodel, tau, cfg.inference)
    by_batch = []
    for b in (64, 256, 1024, 4096):
        row = {"batch": b}
        for name, base in [("fp32", cfg)] + ([("bf16", hcfg)] if have_bf16 else []):
            c = replace(base, train=replace(cfg.train, batch_size=b))
            m, o = build(c, ds.obs_dim, 4)
            idx = np.arange(b) % ds.n_episodes
            train_step(m, o, c, obs[idx], act[idx])
            eps = max(rate_of_train_steps(m, o, c, obs[idx], act[idx], max(1, 2048 // b)) for _ in range(3))
            row |= {f"{name}_episodes_per_s": eps, f"{name}_gflops": eps * fpe / 1e9}
        row["peak_share"] = row["fp32_gflops"] / peak
        by_batch.append(row)

    marks.append(("peak_share", time.perf_counter()))
    # Each fast path's share: the reference paths, then the switches turned on one by one (alternating rounds).
    ladder = {"reference: torch.matmul, autograd, Adam written out": replace(
        bcfg, model=replace(bcfg.model, matmul="torch"),
        inference=replace(bcfg.inference, gradient="autograd", fused_adam=False))}
    ladder["+ oneDNN products (model.matmul=auto)"] = replace(
        bcfg, inference=replace(bcfg.inference, gradient="autograd", fused_adam=False))
    ladder["+ analytic s2 gradient (inference.gradient=analytic)"] = replace(
        bcfg, inference=replace(bcfg.inference, fused_adam=False))
    ladder["+ fused Adam (inference.fused_adam=true): the defaults"] = bcfg
    if have_bf16:
        ladder["+ bfloat16 products (model.precision=bf16)"] = hcfg
    built = {name: build(c, ds.obs_dim, 4) for name, c in ladder.items()}
    idx = np.arange(args.batch)
    path_rates: dict[str, list[float]] = {name: [] for name in ladder}
    for _ in range(3):
        for name, c in ladder.items():
            path_rates[name].append(rate_of_train_steps(*built[name], c, obs[idx], act[idx], 2))
    paths = [{"path": name, "episodes_per_s": max(r)} for name, r in path_rates.items()]

    marks.append(("fast_paths", time.perf_counter()))
    # 3. Online latency.
    lat = online_latency(model, cfg.inference, ds, tau)
    ref_inf = replace(cfg.inference, gradient="autograd", fused_adam=False)
    ref_model, _ = build(replace(cfg, model=replace(cfg.model, matmul="torch")), ds.obs_dim, 4)
    ref_lat = online_latency(ref_model, ref_inf, ds, tau)

    marks.append(("online", time.perf_counter()))
    # 4. Scaling.
    scale = scaling(512) if args.scaling else []

    marks.append(("scaling", time.perf_counter()))
    # 5. Many agents, planning, the image model.
    agents = agent_latencies(model, cfg.inference, [1, 16, 64, 256])
    agents_all = agent_latencies(model, cfg.inference, [16, 64, 256], threads=os.cpu_count() or 1)
    marks.append(("agents", time.perf_counter()))
    planning = planning_rates("debug")
    marks.append(("planning", time.perf_counter()))
    vision = [vision_rate(p) for p in args.vision_presets.split(",")]
    marks.append(("vision", time.perf_counter()))
    seconds = {tag: t - marks[i][1] for i, (tag, t) in enumerate(marks[1:])}

    at_batch = next(r for r in by_batch if r["batch"] == 1024)
    results = {
        "machine": {"cpu": _cpu_model(), "cores": os.cpu_count(), "threads": torch.get_num_threads(),
                    "torch": torch.__version__, "python": platform.python_version()},
        "section_seconds": seconds, "total_seconds": marks[-1][1] - marks[0][1],
        "load_1min": {"start": load_start, "after_training_rounds": load_train, "end": load()},
        "naive_episodes_per_s": naive, "batched_episodes_per_s": batched, "train_ratio": batched / naive,
        "batched_bf16_episodes_per_s": bf16, "train_ratio_bf16": None if bf16 is None else bf16 / naive,
        "batch": args.batch, "bf16_measured": have_bf16,
        "rounds": {"naive": naive_rates, "batched": batched_rates, "bf16": bf16_rates},
        "s2_max_abs_diff": s2_gap, "s2_check": "batched (64 episodes) vs naive, episode 0, tol 1e-5",
        "flops_per_episode": fpe, "flops_per_episode_plain_order": flops_plain(bmodel, tau, 1),
        "matmul_peaks_gflops": peaks, "matmul_peak_gflops": peak, "peak_share": at_batch["peak_share"],
        "by_batch": by_batch, "paths": paths,
        "observe_median_us": float(np.median(lat)), "observe_p99_us": float(np.percentile(lat, 99)),
        "observe_reference_paths_median_us": float(np.median(ref_lat)),
        "observe_reference_paths_p99_us": float(np.percentile(ref_lat, 99)),
        "scaling": scale,
        "observe_batch_us": {str(k): v["per_call_us"] for k, v in agents.items()},
        "observe_batch_per_agent_us": {str(k): v["per_agent_us"] for k, v in agents.items()},
        "observe_batch_us_all_threads": {str(k): v["per_call_us"] for k, v in agents_all.items()},
        "observe_batch_threads": {"observe_batch_us": 1, "observe_batch_us_all_threads": os.cpu_count() or 1},
        "planner_evaluations_per_s": planning["apc_evaluations_per_s"],
        "graph_search_evaluations_per_s": planning["graph_evaluations_per_s"], "planning": planning,
        "vision_frames_per_s": vision[0]["frames_per_s"], "vision_gflops": vision[0]["gflops"], "vision": vision,
    }
    Path(args.out).write_text(json.dumps(results, indent=1))
    print(f"machine: {results['machine']['cpu']}, {os.cpu_count()} cores; load {load_start:.1f} -> {load():.1f}")
    print(f"s2 batched vs one at a time: max |diff| {s2_gap:.1e} (tol 1e-5)")
    print(f"naive (one episode at a time) {naive:10.0f} episodes/s")
    print(f"batched (batch {args.batch})      {batched:10.0f} episodes/s   ratio {batched / naive:6.1f}x")
    if bf16 is not None:
        print(f"batched, bf16                {bf16:10.0f} episodes/s   ratio {bf16 / naive:6.1f}x")
    else:
        print("batched, bf16: not measured (oneDNN has no bfloat16 products on this CPU)")
    print(f"matmul peak {peak:.0f} GFLOP/s fp32 (MKL {peaks['mkl_fp32']:.0f}, oneDNN "
          f"{peaks.get('onednn_fp32', float('nan')):.0f}; bf16 {peaks.get('bf16', float('nan')):.0f}); "
          f"{fpe / 1e6:.2f} MFLOP per trained episode (plain order {flops_plain(bmodel, tau, 1) / 1e6:.2f})")
    print("  batch   fp32 eps/s  GFLOP/s  of fp32 peak    bf16 eps/s  GFLOP/s")
    for r in by_batch:
        print(f"  {r['batch']:5d}  {r['fp32_episodes_per_s']:10.0f}  {r['fp32_gflops']:7.1f}  {r['peak_share']:11.0%}"
              f"    {r.get('bf16_episodes_per_s', float('nan')):10.0f}  {r.get('bf16_gflops', float('nan')):7.1f}")
    print(f"  batch {args.batch}, fast paths one by one:")
    for r in paths:
        print(f"  {r['episodes_per_s']:10.0f} episodes/s  {r['episodes_per_s'] / paths[0]['episodes_per_s']:5.2f}x  "
              f"{r['path']}")
    print(f"online observe(): median {results['observe_median_us']:.0f} us, p99 {results['observe_p99_us']:.0f} us "
          f"(reference paths: {results['observe_reference_paths_median_us']:.0f}, "
          f"{results['observe_reference_paths_p99_us']:.0f})")
    print("online observe() of N agents (per call / per agent, us), one thread: " + ", ".join(
        f"N={k}: {v['per_call_us']:.0f} / {v['per_agent_us']:.1f}" for k, v in agents.items()))
    print(f"  on {os.cpu_count()} threads: " + ", ".join(
        f"N={k}: {v['per_call_us']:.0f} / {v['per_agent_us']:.1f}" for k, v in agents_all.items()))
    print(f"planning ({planning['world_rooms']} rooms, {planning['queries']} queries): APC "
          f"{planning['apc_evaluations_per_s']:.0f} evaluations/s "
          f"({planning['apc_evaluations_per_query']:.1f} a query), "
          f"graph search {planning['graph_evaluations_per_s']:.0f} ({planning['graph_evaluations_per_query']:.1f})")
    for v in vision:
        print(f"image model, {v['preset']}: {v['frames_per_s']:.1f} frames/s, {v['gflops']:.1f} GFLOP/s "
              f"({v['flops_per_step'] / 1e9:.1f} GFLOP a step of {v['frames_per_step']} frames)")
    if scale:
        print("  tau    d  rooms (generated)  episodes/s  us/episode  us/transition  +MiB (RSS MiB)  MFLOP/episode")
        for r in scale:
            print(f"  {r['tau']:3d}  {r['d']:3d}  {r['rooms']:5d} {'yes' if r['generated'] else 'no ':>11s}  "
                  f"{r['episodes_per_s']:10.0f}  {r['us_per_episode']:10.1f}  {r['us_per_transition']:13.2f}  "
                  f"{r['peak_mib']:5.0f} ({r['rss_mib']:5.0f})  {r['mflop_per_episode']:13.2f}")
    print("seconds by part: " + ", ".join(f"{k} {v:.0f}" for k, v in seconds.items())
          + f"; total {results['total_seconds']:.0f}")
    print(f"wrote {args.out}")


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


if __name__ == "__main__":
    main()
