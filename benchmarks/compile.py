"""torch.compile against apclab's eager fast path, one inference step (never part of the test suite).

`python benchmarks/compile.py`: one Adam step on s2 for a batch of 1024 episodes (paper model, window
`current`), written as one pure function (H forward, the error gradient, H's input gradient, Adam), timed
eagerly on torch.matmul, compiled by inductor (CPU; compile time measured with an empty cache), and against
apclab's own step (`S2Inference`, oneDNN products). One thread, CPU time of the thread, best of 20.
Writes benchmarks/compile.json.
"""

from __future__ import annotations

import json
import os
import tempfile
import time
from pathlib import Path

os.environ.setdefault("TORCHINDUCTOR_CACHE_DIR", tempfile.mkdtemp(prefix="inductor-"))  # a fresh compile

import torch  # noqa: E402

from apclab.config import preset  # noqa: E402
from apclab.inference import S2Inference  # noqa: E402
from apclab.training import build  # noqa: E402

B, N = 1024, 25


def step(s2, m, v, k, u, target, weights, biases, lam: float = 1e-3):
    """One inference step, eq. 1-2, as plain tensor code."""
    hidden, x = [], s2
    for w, b in zip(weights[:-1], biases[:-1], strict=True):
        x = torch.relu(torch.addmm(b, x, w.t()))
        hidden.append(x)
    top = torch.addmm(biases[-1], x, weights[-1].t())
    pre = torch.bmm(top[:, None], u)[:, 0]
    g = torch.where(pre > 0, 2 * (pre.clamp_min(0) - target), 0.0)
    g = torch.bmm(g[:, None], u.transpose(1, 2))[:, 0]
    for w, h in zip(weights[:0:-1], hidden[::-1], strict=True):
        g = torch.where(h > 0, g @ w, 0.0)
    g = g @ weights[0] + 2 * lam * s2
    m, v = 0.9 * m + 0.1 * g, 0.999 * v + 0.001 * g * g
    return s2 - 0.1 / (1 - 0.9**k) * m / ((v / (1 - 0.999**k)).sqrt() + 1e-8), m, v


def timed(f, reps: int = 20) -> tuple[float, float]:
    t0 = time.perf_counter()
    f()
    first = time.perf_counter() - t0
    best = float("inf")
    for _ in range(reps):
        c0 = time.thread_time()
        f()
        best = min(best, time.thread_time() - c0)
    return first, best


def main() -> None:
    torch.set_num_threads(1)
    cfg = preset("paper")
    model, _ = build(cfg, N, 4)
    weights = [layer.weight.detach() for layer in model.hypernet.linears]
    biases = [layer.bias.detach() for layer in model.hypernet.linears]
    gen = torch.Generator().manual_seed(0)
    s2, u, target = torch.randn(B, 32, generator=gen) * 0.1, torch.randn(B, 32, N, generator=gen), torch.rand(B, N)
    m, v, k = torch.zeros(B, 32), torch.zeros(B, 32), 3.0
    out = {"load": os.getloadavg()[0]}
    with torch.no_grad():
        for name, f in (("eager, torch.matmul (MKL)", step), ("torch.compile (inductor)", torch.compile(step))):
            first, best = timed(lambda f=f: f(s2, m, v, k, u, target, weights, biases))
            out[name] = {"first_call_s": first, "step_ms": best * 1e3}
        state = S2Inference(model, cfg.inference, B)
        state.s2, state._k = s2.clone(), 3

        def ours() -> None:
            state._adam(state._gradient(u, target, False))

        first, best = timed(ours)
        out["apclab S2Inference (oneDNN, analytic)"] = {"first_call_s": first, "step_ms": best * 1e3}
    for name, r in out.items():
        if name != "load":
            print(f"{name:40s} step {r['step_ms']:6.2f} ms   first call {r['first_call_s']:6.1f} s")
    Path(__file__).with_name("compile.json").write_text(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
