"""Do the fast paths keep the metrics? (never part of the test suite): `python benchmarks/accuracy.py`.

The docs/core.md built-in run (20,000 training walks, seed 1; 2,000 held-out, seed 2; tau = 15; `small` preset)
trained and evaluated three times: the defaults (oneDNN products, analytic s2 gradient, fused Adam), the
reference paths (torch.matmul, autograd, Adam written out), and the defaults with `model.precision = "bf16"`.
The reference against the defaults shows how far fp32 rounding alone moves the metrics; bf16 is held to 1%
of the fp32 metrics. Writes benchmarks/accuracy.json.
"""

from __future__ import annotations

import argparse
import json
import os
import tempfile
import time
from dataclasses import replace
from pathlib import Path

from apclab import collect
from apclab.config import preset
from apclab.envs.layouts import INFERENCE_ROOMS, load_rooms, select_rooms
from apclab.evaluation import evaluate
from apclab.training import train

KEYS = ("room_accuracy", "bayes_room_accuracy", "next_state_accuracy", "future_next_state_accuracy", "ari",
        "prediction_mse")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--episodes", type=int, default=192_000, help="training episodes (the small preset's)")
    ap.add_argument("--out", default=str(Path(__file__).with_name("accuracy.json")))
    args = ap.parse_args()
    rooms = select_rooms(load_rooms(), INFERENCE_ROOMS, "<builtin>")
    train_ds, test_ds = collect.rooms(rooms, 20_000, 15, seed=1), collect.rooms(rooms, 2_000, 15, seed=2)
    base = preset("small")
    base = replace(base, train=replace(base.train, episodes=args.episodes))
    variants = {
        "fp32 (defaults)": base,
        "fp32 reference paths": replace(base, model=replace(base.model, matmul="torch"),
                                        inference=replace(base.inference, gradient="autograd", fused_adam=False)),
        "bf16": replace(base, model=replace(base.model, precision="bf16")),
    }
    results = {"load_start": os.getloadavg()[0]}
    for name, cfg in variants.items():
        with tempfile.TemporaryDirectory() as run:
            t0 = time.perf_counter()
            out = train(train_ds, cfg, run)
            seconds = time.perf_counter() - t0
            metrics = evaluate(out.model, cfg, train_ds, test_ds)
        results[name] = {**{k: float(metrics[k]) for k in KEYS}, "train_s": seconds, "load": os.getloadavg()[0]}
        print(name, json.dumps(results[name]), flush=True)
    fp32, bf16 = results["fp32 (defaults)"], results["bf16"]
    results["bf16_relative_change"] = {k: (bf16[k] - fp32[k]) / fp32[k] for k in KEYS if k != "bayes_room_accuracy"}
    results["reference_relative_change"] = {k: (results["fp32 reference paths"][k] - fp32[k]) / fp32[k]
                                            for k in KEYS if k != "bayes_room_accuracy"}
    Path(args.out).write_text(json.dumps(results, indent=1))
    print(json.dumps({k: results[k] for k in ("bf16_relative_change", "reference_relative_change")}, indent=1))


if __name__ == "__main__":
    main()
