"""The error term's kernel for one-hot s_t (`online_kernels.gathered_error_grads`, the inference window `seen`)
against the one loop it replaced (`one_loop_error_grads`, equal to the bit), in one process, one thread.

    python benchmarks/error_kernel.py [--batch 128] [--rounds 7] [--updates]

Walks of τ = 15 in the built-in rooms, the `small` preset's model at its initialisation and s2 drawn from
N(0, 1) per episode; each call takes the first t transitions of every episode (t = 1, 8, 15: the window
`seen` early, midway and at the end of an episode). Rounds alternate the two kernels; the time of each is the
median over the rounds. With `--updates`, also the `small` preset's whole training update (inference and
learning, `train_step`) with each kernel in turn, 4 rounds of 5 updates alternating, median ms an update.
Prints a table and one JSON line."""

from __future__ import annotations

import argparse
import json
import statistics
import time

import numpy as np
import torch

from apclab import collect, online_kernels
from apclab.config import preset
from apclab.envs.layouts import INFERENCE_ROOMS, load_rooms, select_rooms
from apclab.training import build, to_tensors, train_step


def _seconds(kernel, args, calls: int) -> float:
    t0 = time.perf_counter()
    for _ in range(calls):
        kernel(*args)
    return (time.perf_counter() - t0) / calls


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--batch", type=int, default=128)
    ap.add_argument("--rounds", type=int, default=7)
    ap.add_argument("--updates", action="store_true", help="also time whole training updates with each kernel")
    args = ap.parse_args()
    torch.set_num_threads(1)
    cfg = preset("small")
    ds = collect.rooms(select_rooms(load_rooms(), INFERENCE_ROOMS, "<builtin>"), args.batch, 15, seed=1)
    obs, act = to_tensors(ds)
    model, _ = build(cfg, ds.obs_dim, 4)
    transition = model.transition
    with torch.no_grad():
        w = model.hypernet(torch.randn(args.batch, cfg.model.d, generator=torch.Generator().manual_seed(0)))
        rows = torch.stack([transition.one_hot_rows(obs[:, t], act[:, t]) for t in range(15)], 1)
    w, cells, rows, target = w.numpy(), transition.by_cells().numpy(), rows.numpy(), obs[:, 1:].contiguous().numpy()
    out = []
    for t in (1, 8, 15):
        call = (w, np.ascontiguousarray(rows[:, :t]), cells, np.ascontiguousarray(target[:, :t]), 2.0 / t,
                np.empty_like(w))
        times: dict[str, list[float]] = {"one loop": [], "two passes": []}
        online_kernels.one_loop_error_grads(*call)  # each compiled (or its cache loaded) before timing
        online_kernels.gathered_error_grads(*call)
        for _ in range(args.rounds):
            times["one loop"].append(_seconds(online_kernels.one_loop_error_grads, call, 50))
            times["two passes"].append(_seconds(online_kernels.gathered_error_grads, call, 50))
        slow, fast = (statistics.median(times[k]) for k in ("one loop", "two passes"))
        on = float((np.einsum("bk,btnk->btn", w, cells[rows[:, :t]]) > 0).mean())
        out.append({"t": t, "one_loop_us": 1e6 * slow, "two_passes_us": 1e6 * fast, "ratio": slow / fast,
                    "share_cells_on": on})
        print(f"t = {t:2d}: one loop {1e6 * slow:8.1f} us, two passes {1e6 * fast:8.1f} us, {slow / fast:.2f}x "
              f"({100 * on:.0f}% of cells on)")
    result = {"batch": args.batch, "obs_dim": ds.obs_dim, "n_basis": cfg.model.n_basis, "rows": out}
    if args.updates:
        result["update_ms"] = _updates(model, cfg, obs, act)
        print(f"an update: one loop {result['update_ms']['one loop']:.1f} ms, two passes "
              f"{result['update_ms']['two passes']:.1f} ms")
    print(json.dumps(result))


def _updates(model, cfg, obs, act) -> dict[str, float]:
    """Median ms of `train_step` with each kernel in `BasisTransition.error_grad_rows`, rounds alternating."""
    opt = torch.optim.Adam(model.parameters(), lr=cfg.train.lr)
    kernels = {"one loop": online_kernels.one_loop_error_grads, "two passes": online_kernels.gathered_error_grads}
    times: dict[str, list[float]] = {k: [] for k in kernels}
    try:
        for rnd in range(5):
            for name, kernel in kernels.items():
                online_kernels.gathered_error_grads = kernel  # looked up on the module at each call
                t0 = time.perf_counter()
                for _ in range(5):
                    train_step(model, opt, cfg, obs, act)
                if rnd:  # the first round warms up
                    times[name].append(1e3 * (time.perf_counter() - t0) / 5)
    finally:
        online_kernels.gathered_error_grads = kernels["two passes"]
    return {k: statistics.median(v) for k, v in times.items()}


if __name__ == "__main__":
    main()
