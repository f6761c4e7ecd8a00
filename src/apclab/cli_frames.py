"""The `apclab` commands on image data (egocentric home): `collect --home`, and `train` / `evaluate` on a frames
dataset. cli.py dispatches here; like it, this module parses and prints and leaves the work to the library."""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Callable
from pathlib import Path

from apclab.errors import ApclabError


def collect_home_cmd(args: argparse.Namespace, bar: Callable[[str], Callable]) -> int:
    from apclab.frames_collect import collect_home

    for flag, given in (("--rooms", args.rooms), ("--room", args.room), ("--world", args.world),
                        ("--gym-env", args.gym_env)):
        if given:
            raise ApclabError(f"collect: --home and {flag} are different sources; give one")
    progress = bar("episodes")
    try:
        home = None if args.home == "builtin" else args.home
        r = collect_home(home, args.episodes, args.length, args.out, seed=args.seed, workers=args.workers,
                         progress=progress)
    finally:
        if hasattr(progress, "close"):
            progress.close()
    print(f"wrote {r.path}: {r.episodes} episodes x {args.length} steps in {len(r.label_names)} rooms "
          f"({', '.join(r.label_names)}), {r.frames} RGB-D frames, {r.nbytes / 2**20:.1f} MiB; "
          f"{r.seconds:.1f}s, {r.frames_per_s:.0f} frames/s with {args.workers} worker(s)")
    return 0


def _check_nproc(args: argparse.Namespace) -> None:
    if getattr(args, "nproc", None) not in (None, 1):
        raise ApclabError(f"--nproc {args.nproc}: the image model trains in one process; leave --nproc out")


def train_frames_cmd(args: argparse.Namespace, cfg, bar: Callable[..., Callable]) -> int:
    from apclab.frames import frames_hash, open_frames
    from apclab.vision_training import train_vision

    _check_nproc(args)
    ds = open_frames(args.data)
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise ApclabError(f"--out {out}: exists and is not a directory")
    if not out.parent.is_dir():
        raise ApclabError(f"--out {out}: directory {out.parent} does not exist")
    b = cfg.vision.batch_size
    progress = bar("episodes", scale=b)
    try:
        result = train_vision(ds, cfg, out, data_hash=frames_hash(args.data),
                              data_path=str(Path(args.data).resolve()), resume=args.resume,
                              device=getattr(args, "device", "cpu") or "cpu", progress=progress)
    finally:
        if hasattr(progress, "close"):
            progress.close()
    print(f"trained {result.step} updates ({result.step * b} episodes) of the image model into {out} in "
          f"{result.seconds:.1f}s; loss {result.first_loss:.4f} -> {result.final_loss:.4f}")
    return 0


def evaluate_frames_cmd(args: argparse.Namespace) -> int:
    from apclab.frames import frames_hash, open_frames
    from apclab.vision_eval import evaluate_vision
    from apclab.vision_training import load_vision_run

    device = getattr(args, "device", "cpu") or "cpu"
    model, cfg, state = load_vision_run(args.run, device)
    ds = open_frames(args.data)
    train_path = Path(state.get("dataset_path", ""))
    if not (train_path / "dataset.json").is_file():
        raise ApclabError(f"{args.run}: its training dataset {train_path} is gone; room_accuracy needs it")
    if state.get("dataset_hash") and frames_hash(train_path) != state["dataset_hash"]:
        raise ApclabError(f"{args.run}: its training dataset {train_path} has changed since training")
    t0 = time.perf_counter()
    metrics = evaluate_vision(model, cfg, open_frames(train_path), ds, device=device)
    metrics["seconds"] = time.perf_counter() - t0
    if args.json:
        print(json.dumps(metrics))
    else:
        for k, v in metrics.items():
            print(f"{k:36s} {v:.4f}" if isinstance(v, float) else f"{k:36s} {v}")
    return 0
