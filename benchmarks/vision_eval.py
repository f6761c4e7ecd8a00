"""What the image model's evaluation costs, against the way it was computed before, in one process with the two
ways alternating (a busy moment hits both).

    python benchmarks/vision_eval.py [--rounds 5] [--threads 2]

Two rows, on one evaluation chunk of random 64x64 RGB-D episodes of home-clusters' length (32 episodes,
tau = 10):
- `ssim`: the rollouts' SSIM for every k = 1..10, imagined x_{t+k} and copied frame t against frame t+k. Before:
  each pair through one 2-D 11 x 11 Gaussian convolution per windowed quantity (five a pair); now
  (`evaluation._Windowed`): each frame's windowed mean and mean square computed once for every pair it enters,
  the window applied as two products with a banded matrix (it is separable), one new quantity a pair.
- `pe_step`: one step of prediction-error inference (`infer_s2_by_errors`, the `small` preset's model at its
  initialization) with the frame error through autograd's square against `training.frame_sse`.
Prints one JSON object: each way's median seconds and their ratio."""

from __future__ import annotations

import argparse
import json
import statistics
import time
from dataclasses import replace

import torch
from torch.nn import functional as F

from apclab.config import preset
from apclab.envs.egocentric import ACTION_NAMES
from apclab.experiments.home_clusters import params_for
from apclab.vision import evaluation
from apclab.vision.training import build

EPISODES, SIZE = 32, 64


def ssim_by_2d_window(pred: torch.Tensor, true: torch.Tensor, window: int = 11, sigma: float = 1.5) -> torch.Tensor:
    """The SSIM evaluation computed before: five 2-D convolutions of the pair (..., 4, S, S) -> (...)."""
    lead = pred.shape[:-3]
    p, q = pred[..., :3, :, :].reshape(-1, 3, SIZE, SIZE), true[..., :3, :, :].reshape(-1, 3, SIZE, SIZE)
    g = torch.exp(-((torch.arange(window, dtype=p.dtype) - window // 2) ** 2) / (2 * sigma**2))
    g = g / g.sum()
    k = (g[:, None] * g[None, :]).expand(3, 1, window, window)

    def blur(z):
        return F.conv2d(z, k, groups=3)

    mu_p, mu_q = blur(p), blur(q)
    var_p, var_q, cov = blur(p * p) - mu_p**2, blur(q * q) - mu_q**2, blur(p * q) - mu_p * mu_q
    c1, c2 = evaluation.SSIM_C1, evaluation.SSIM_C2
    m = ((2 * mu_p * mu_q + c1) * (2 * cov + c2)) / ((mu_p**2 + mu_q**2 + c1) * (var_p + var_q + c2))
    return m.mean((-3, -2, -1)).view(lead)


def rollout_ssim(x: torch.Tensor, imagined: dict[int, torch.Tensor], windowed: bool) -> float:
    total = 0.0
    w = evaluation._Windowed(x) if windowed else None
    for k, guess in imagined.items():
        later, earlier = slice(k, None), slice(0, x.shape[1] - k)
        if windowed:
            total += float(w.of(guess, later).sum()) + float(w.between(earlier, later).sum())
        else:
            total += float(ssim_by_2d_window(guess, x[:, later]).sum())
            total += float(ssim_by_2d_window(x[:, earlier], x[:, later]).sum())
    return total


def _alternate(ways: dict, rounds: int) -> dict[str, float]:
    times: dict[str, list[float]] = {k: [] for k in ways}
    for f in ways.values():
        f()  # warm-up
    for _ in range(rounds):
        for k, f in ways.items():
            t0 = time.perf_counter()
            f()
            times[k].append(time.perf_counter() - t0)
    return {k: statistics.median(v) for k, v in times.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    tau = params_for("small").tau
    x = torch.rand(EPISODES, tau + 1, 4, SIZE, SIZE)
    imagined = {k: (x[:, k:] + 0.1 * torch.randn_like(x[:, k:])).clamp(0, 1) for k in range(1, tau + 1)}
    ssim = _alternate({"before": lambda: rollout_ssim(x, imagined, False),
                       "now": lambda: rollout_ssim(x, imagined, True)}, args.rounds)

    cfg = preset("small")
    cfg = replace(cfg, vision=replace(cfg.vision, pe_steps=1))
    model, _ = build(cfg, SIZE, len(ACTION_NAMES), torch.device("cpu"))
    a = torch.randint(0, len(ACTION_NAMES), (EPISODES, tau))
    fused = evaluation.frame_sse

    def pe_step(sse) -> None:
        evaluation.frame_sse = sse
        try:
            evaluation.infer_s2_by_errors(model, cfg, x, a)
        finally:
            evaluation.frame_sse = fused

    pe = _alternate({"before": lambda: pe_step(lambda p, t: ((p - t) ** 2).sum((-3, -2, -1))),
                     "now": lambda: pe_step(fused)}, args.rounds)
    print(json.dumps({"threads": args.threads, "episodes": EPISODES, "tau": tau,
                      "ssim_seconds": ssim, "ssim_ratio": ssim["before"] / ssim["now"],
                      "pe_step_seconds": pe, "pe_step_ratio": pe["before"] / pe["now"]}))


if __name__ == "__main__":
    main()
