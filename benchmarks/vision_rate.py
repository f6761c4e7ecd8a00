"""The image model's training rate beside its arithmetic: frames/s and GFLOP/s of the learning step (forward,
backward, Adam) at the `small` and `paper` presets, on random 64x64 RGB-D episodes of home-clusters' length.

    python benchmarks/vision_rate.py [--presets small,paper] [--device cpu|cuda] [--steps 5]

FLOPs of one step are counted by torch.utils.flop_counter (matrix products and convolutions, forward and
backward); the rate is the median of `--steps` timed steps after one warm-up. The data are random frames (the
rate does not depend on what the frames show); reading a frames dataset from disk is timed apart in
bench_frames.py. Prints one JSON object; bench.py calls `vision_rates` for benchmarks/results.json."""

from __future__ import annotations

import argparse
import json
import statistics
import time

import torch
from torch.utils.flop_counter import FlopCounterMode

from apclab.config import preset
from apclab.envs.egocentric import ACTION_NAMES
from apclab.experiments.home_clusters import params_for
from apclab.vision.training import build, losses

SIZE = 64
N_ACTIONS = len(ACTION_NAMES)


def _step(model, opt, cfg, x, a) -> None:
    with torch.autocast(x.device.type, dtype=torch.bfloat16, enabled=cfg.vision.bf16):
        loss = losses(model, cfg, x, a)["loss"]
    opt.zero_grad(set_to_none=True)
    loss.backward()
    opt.step()


def vision_rate(preset_name: str, device: str = "cpu", steps: int = 5) -> dict:
    cfg = preset(preset_name)
    tau, b = params_for("small").tau, cfg.vision.batch_size
    dev = torch.device(device)
    model, opt = build(cfg, SIZE, N_ACTIONS, dev)
    gen = torch.Generator().manual_seed(0)
    x = torch.rand(b, tau + 1, 4, SIZE, SIZE, generator=gen).to(dev)
    a = torch.randint(0, N_ACTIONS, (b, tau), generator=gen).to(dev)
    with FlopCounterMode(display=False) as counter:
        _step(model, opt, cfg, x, a)
    flops = counter.get_total_flops()
    times = []
    for _ in range(steps):
        if dev.type == "cuda":
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        _step(model, opt, cfg, x, a)
        if dev.type == "cuda":
            torch.cuda.synchronize()
        times.append(time.perf_counter() - t0)
    sec = statistics.median(times)
    frames = b * (tau + 1)
    return {"preset": preset_name, "device": device, "batch": b, "tau": tau, "frames_per_step": frames,
            "seconds_per_step": sec, "frames_per_s": frames / sec, "flops_per_step": flops,
            "gflops": flops / sec / 1e9, "threads": torch.get_num_threads()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--presets", default="small,paper")
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--steps", type=int, default=5)
    args = ap.parse_args()
    print(json.dumps([vision_rate(p, args.device, args.steps) for p in args.presets.split(",")]))


if __name__ == "__main__":
    main()
