"""Online inference of s2 for N agents at once (`OnlineInference(agents=N)`), and the SB3 vector wrapper.

    python benchmarks/online_agents.py [--preset small] [--agents 1,16,64,256] [--kernels auto|torch]
                                       [--steps-per-transition 1] [--threads 1]

Times one `observe` of N agents (one transition each, on `--threads` torch threads, default one; median of
`--steps` calls after a warm-up), per call and per agent, on a freshly initialised model of the preset (weights
do not change the time). Prints one JSON object; docs/performance.md quotes it with the machine.

`--against-mm R`: R rounds alternating the products this CPU takes (oneDNN's from `ONEDNN_AGENTS` agents on,
where `kernels.ONEDNN_OVER_MKL`) with torch.mm's for every N, the median of each N's rounds (`agents_mm`)."""

from __future__ import annotations

import argparse
import contextlib
import json
import platform
import statistics
import time
from dataclasses import replace

import numpy as np
import torch

import apclab.inference
from apclab import kernels
from apclab.config import preset
from apclab.inference import OnlineInference
from apclab.models.apc import APC


def agent_latencies(model: APC, inf, agents_list: list[int], steps: int = 200,
                    threads: int = 1) -> dict[int, dict[str, float]]:
    """Median time of one `observe` of N agents (one transition each, random one-hot observations of the model's
    size, some agents restarted every 15 calls as in a vector env), per call and per agent, on `threads` torch
    threads (the agents' products use them from `GEMM_AGENTS` agents on)."""
    before = torch.get_num_threads()
    torch.set_num_threads(threads)
    n, rows = model.obs_dim, {}
    for agents in agents_list:
        online = OnlineInference(model, inf, agents=agents)
        rng = np.random.default_rng(0)
        obs = np.eye(n, dtype=np.float32)[rng.integers(0, n, size=(steps + 20, agents))]
        act = rng.integers(0, model.n_actions, size=(steps + 20, agents))
        times = []
        for t in range(steps + 19):
            if t % 15 == 0 and inf.window == "current":
                online.reset(np.arange(0, agents, 3))  # some agents start new episodes, as in a vector env
            t0 = time.perf_counter()
            online.observe(obs[t], act[t], obs[t + 1])
            if t >= 19:
                times.append(time.perf_counter() - t0)
        med = statistics.median(times)
        rows[agents] = {"per_call_us": med * 1e6, "per_agent_us": med * 1e6 / agents}
    torch.set_num_threads(before)
    return rows


@contextlib.contextmanager
def mm_products():
    """`AgentsS2Inference` on torch.mm's products for every number of agents, while in the block."""
    before = apclab.inference.ONEDNN_AGENTS
    apclab.inference.ONEDNN_AGENTS = 10**9
    try:
        yield
    finally:
        apclab.inference.ONEDNN_AGENTS = before


def against_mm(model: APC, inf, agents_list: list[int], rounds: int, steps: int, threads: int) -> tuple[dict, dict]:
    """`agent_latencies` of this CPU's products and of torch.mm's, rounds alternating: each N's median per call
    over the rounds, for both."""
    ours: dict[int, list[float]] = {n: [] for n in agents_list}
    mm: dict[int, list[float]] = {n: [] for n in agents_list}
    for _ in range(rounds):
        for n, row in agent_latencies(model, inf, agents_list, steps, threads).items():
            ours[n].append(row["per_call_us"])
        with mm_products():
            for n, row in agent_latencies(model, inf, agents_list, steps, threads).items():
                mm[n].append(row["per_call_us"])

    def medians(x):
        return {n: {"per_call_us": statistics.median(v), "per_agent_us": statistics.median(v) / n}
                for n, v in x.items()}

    return medians(ours), medians(mm)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", default="small")
    ap.add_argument("--agents", default="1,16,64,256")
    ap.add_argument("--kernels", default="auto", choices=["auto", "torch"],
                    help="the model's matmul: auto (oneDNN for 2+ rows) or torch (MKL)")
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--threads", type=int, default=1, help="torch threads for the agents' products (default 1)")
    ap.add_argument("--steps-per-transition", type=int, default=1, help="Adam steps per transition (default 1, "
                    "as context-rl's online inference)")
    ap.add_argument("--against-mm", type=int, default=0, metavar="R",
                    help="R rounds alternating this CPU's products with torch.mm's (0: this CPU's only)")
    args = ap.parse_args()
    torch.set_num_threads(1)
    torch.manual_seed(0)
    cfg = preset(args.preset)
    cfg = replace(cfg, model=replace(cfg.model, matmul=args.kernels),
                  inference=replace(cfg.inference, window="current", steps_per_transition=args.steps_per_transition))
    model = APC(cfg.model, 25, 4).eval()
    agents = [int(x) for x in args.agents.split(",")]
    if args.against_mm:
        rows, mm = against_mm(model, cfg.inference, agents, args.against_mm, args.steps, args.threads)
    else:
        rows, mm = agent_latencies(model, cfg.inference, agents, args.steps, args.threads), None
    print(json.dumps({"preset": args.preset, "kernels": args.kernels, "window": "current", "threads": args.threads,
                      "steps_per_transition": cfg.inference.steps_per_transition, "agents": rows,
                      "onednn_from_agents": apclab.inference.ONEDNN_AGENTS if kernels.ONEDNN_OVER_MKL else None,
                      **({"agents_mm": mm, "rounds": args.against_mm} if mm else {}),
                      "cpu": platform.processor() or platform.machine(), "torch": torch.__version__}))


if __name__ == "__main__":
    main()
