"""Where one batched training update spends its time, by component, beside the arithmetic each one does.

    python benchmarks/profile_train.py [--batch 1024] [--updates 5]

The paper's model and inference (one Adam step on s2 per transition), walks of τ = 15 in the built-in rooms, as
`make bench` times them. Each component's calls are timed as they run (`time.perf_counter` around the method,
the model's own code unchanged): the hypernet's forward and its input gradient, `s_t^T M_k[a_t]`, the error term
and its gradient in w, Adam on s2, and the learning step (eq. 3-4: the loss, its backward, the optimizer). What is
left of the update's wall time is Python and the glue between them. FLOPs per component from the shapes (as
`bench.flops_batched` counts them), GFLOP/s against the fp32 peak measured in the same run. Prints a table and
one JSON line."""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections import defaultdict
from pathlib import Path

import numpy as np
import torch

from apclab import collect
from apclab.config import preset
from apclab.envs.layouts import INFERENCE_ROOMS, load_rooms, select_rooms
from apclab.inference import S2Inference, infer
from apclab.training import build, learning_loss, to_tensors, train_step

sys.path.insert(0, str(Path(__file__).parent))
from bench import matmul_peaks  # noqa: E402

SPENT: dict[str, float] = defaultdict(float)


def timed(owner: object, name: str, label: str) -> None:
    """Replace `owner.name` by the same function that adds its wall time to SPENT[label]."""
    inner = getattr(owner, name)

    def wrapper(*args, **kwargs):
        t0 = time.perf_counter()
        out = inner(*args, **kwargs)
        SPENT[label] += time.perf_counter() - t0
        return out

    setattr(owner, name, wrapper)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--batch", type=int, default=1024)
    ap.add_argument("--updates", type=int, default=5)
    args = ap.parse_args()
    cfg = preset("paper")
    tau = 15
    ds = collect.rooms(select_rooms(load_rooms(), INFERENCE_ROOMS, "<builtin>"), args.batch, tau, seed=1)
    obs, act = to_tensors(ds)
    torch.manual_seed(0)
    model, opt = build(cfg, ds.obs_dim, 4)
    train_step(model, opt, cfg, obs, act)  # warm-up: kernels chosen, buffers allocated

    hyper, transition = model.hypernet, model.transition
    timed(hyper, "forward_saving", "hypernet forward (inference)")
    timed(hyper, "input_grad", "hypernet input gradient")
    timed(transition, "lower_inputs", "s_t^T M_k[a_t]")
    timed(transition, "one_hot_rows", "s_t^T M_k[a_t]")  # one-hot s_t: the rows of M they pick, nothing gathered
    timed(transition, "error_grad", "error term and its gradient in w")
    timed(transition, "error_grad_rows", "error term and its gradient in w")  # those rows read in place
    timed(S2Inference, "_adam", "Adam on s2")
    walls, learn_walls = [], []
    for _ in range(args.updates):  # train_step's two halves, timed apart
        t0 = time.perf_counter()
        s2 = infer(model, obs, act, cfg.inference)
        t1 = time.perf_counter()
        loss = learning_loss(model, s2, obs, act)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        t2 = time.perf_counter()
        walls.append(t2 - t0)
        learn_walls.append(t2 - t1)
    wall = float(np.sum(walls))
    SPENT["learning step (loss, backward, Adam on the weights)"] = float(np.sum(learn_walls))

    n, k, d, b = model.obs_dim, model.cfg.n_basis, model.cfg.d, args.batch
    f_h = hyper.flops()
    steps = tau * cfg.inference.steps_per_transition
    flops = {  # per update, from the shapes; the first step's Jacobian product replaces H's forward + gradient
        "hypernet forward (inference)": b * f_h * (steps - 1) + k * f_h,
        "hypernet input gradient": b * f_h * (steps - 1) + k * f_h + b * 2 * k * d,
        "s_t^T M_k[a_t]": 0,  # one-hot observations: a row of M gathered, no products
        "error term and its gradient in w": b * steps * 4 * k * n,
        "Adam on s2": b * steps * 10 * d,
        "learning step (loss, backward, Adam on the weights)": b * 3 * (f_h + transition.flops_predict(tau)),
    }
    peaks = matmul_peaks()
    peak = max(peaks["mkl_fp32"], peaks.get("onednn_fp32", 0.0))
    rows = []
    for label, seconds in SPENT.items():
        f = flops.get(label, 0) * args.updates
        rows.append({"component": label, "ms_per_update": 1e3 * seconds / args.updates, "share": seconds / wall,
                     "gflops": f / seconds / 1e9 if seconds else 0.0})
    other = wall - sum(SPENT.values())
    rows.append({"component": "the rest (Python, glue, allocation)", "ms_per_update": 1e3 * other / args.updates,
                 "share": other / wall, "gflops": 0.0})
    total_flops = sum(flops.values())
    print(f"batch {b}, tau {tau}: {1e3 * wall / args.updates:.1f} ms an update, "
          f"{total_flops * args.updates / wall / 1e9:.1f} GFLOP/s of a {peak:.0f} GFLOP/s fp32 peak")
    for r in rows:
        print(f"  {r['component']:55s} {r['ms_per_update']:8.2f} ms  {100 * r['share']:5.1f}%  "
              f"{r['gflops']:7.1f} GFLOP/s")
    print(json.dumps({"batch": b, "tau": tau, "ms_per_update": 1e3 * wall / args.updates, "peak_gflops": peak,
                      "gflops": total_flops * args.updates / wall / 1e9, "components": rows}))


if __name__ == "__main__":
    main()
