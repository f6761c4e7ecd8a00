"""What re-estimating BatchNorm's statistics after training (`vision.bn_batches`, `VisionTrainer.recalibrate`)
does to image models trained without it: each run's held-out metrics as `home-clusters` computes them (400
episodes, 400 reference episodes, no prediction-error inference), before and after the recalibration the
trainer now ends with, on the run's own checkpoint and episodes.

Usage: python scripts/bn-recalibration.py [--batches 50] OUT_DIR...
  OUT_DIR: the --out of an `apclab experiment home-clusters` run (its data/ and runs/model), or a seed-K
  directory of scripts/home-seeds.sh (the episodes then come from seed-0/data). One JSON line per run.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from apclab.config import parse_set
from apclab.vision.evaluation import evaluate_vision
from apclab.vision.frames import open_frames
from apclab.vision.training import VisionTrainer, load_vision_run

KEYS = ("ari", "room_accuracy", "psnr_causal", "psnr_copy_last_frame", "psnr_causal_depth",
        "psnr_causal_other_room_s2")


def scores(m: dict) -> dict:
    out = {k: m[k] for k in KEYS}
    for k in ("5", "10"):
        out[f"rollout_{k}"], out[f"rollout_{k}_copy"] = m["rollout_psnr"][k], m["rollout_psnr_copy"][k]
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("runs", nargs="+", type=Path)
    ap.add_argument("--batches", type=int, default=50, help="minibatches to re-estimate over (default 50)")
    args = ap.parse_args()
    for out in args.runs:
        data = out / "data" if (out / "data").is_dir() else out.parent / "seed-0" / "data"
        train, held_out = open_frames(data / "train.frames"), open_frames(data / "heldout.frames")
        model, cfg, _ = load_vision_run(out / "runs" / "model")
        t0 = time.perf_counter()
        before = evaluate_vision(model, cfg, train, held_out, episodes=400, reference=400, prediction_errors=False)
        trainer = VisionTrainer(train, parse_set([f"vision.bn_batches={args.batches}"], cfg))
        trainer.model.load_state_dict(model.state_dict())
        trainer.model.train()
        trainer.recalibrate()
        after = evaluate_vision(trainer.model, trainer.cfg, train, held_out, episodes=400, reference=400,
                                prediction_errors=False)
        print(json.dumps({"run": str(out), "before": scores(before), "after": scores(after),
                          "seconds": round(time.perf_counter() - t0, 1)}), flush=True)


if __name__ == "__main__":
    main()
