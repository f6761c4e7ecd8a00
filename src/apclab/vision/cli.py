"""The `apclab` commands on image data (egocentric home): `collect --home`, and `train` / `evaluate` on a frames
dataset. cli.py dispatches here; like it, this module parses and prints and leaves the work to the library."""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable
from pathlib import Path

from apclab.errors import ApclabError


def collect_home_cmd(args: argparse.Namespace, bar: Callable[[str], Callable]) -> int:
    from apclab import collect

    for flag, given in (("--rooms", args.rooms), ("--room", args.room), ("--world", args.world),
                        ("--gym-env", args.gym_env)):
        if given:
            raise ApclabError(f"collect: --home and {flag} are different sources; give one")
    out = _frames_out(args.out)
    progress = bar("episodes")
    try:
        home = None if args.home == "builtin" else args.home
        turn = {} if args.turn_degrees is None else {"turn_degrees": args.turn_degrees}
        r = collect.home(home, args.episodes, args.length, out, seed=args.seed, workers=args.workers,
                         progress=progress, **turn)
    finally:
        if hasattr(progress, "close"):
            progress.close()
    print(f"wrote {r.path}: {r.episodes} episodes x {args.length} steps in {len(r.label_names)} rooms "
          f"({', '.join(r.label_names)}), {r.frames} RGB-D frames, {r.nbytes / 2**20:.1f} MiB; "
          f"{r.seconds:.1f}s, {r.frames_per_s:.0f} frames/s with {args.workers} worker(s)")
    return 0


def _frames_out(path: str) -> Path:
    from apclab.vision.frames import is_frames_dataset

    out = Path(path)
    if out.exists() and not is_frames_dataset(out):
        kind = "directory" if out.is_dir() else "file"
        raise ApclabError(f"--out {out}: exists and is a {kind} that is not a frames dataset; choose a new path")
    if not out.parent.is_dir():
        raise ApclabError(f"--out {out}: directory {out.parent} does not exist")
    return out


def collect_gym_frames_cmd(args: argparse.Namespace, bar: Callable[[str], Callable]) -> int:
    """`collect --gym-env MiniWorld-...`: MiniWorld envs as image contexts, into a frames dataset."""
    from apclab import collect
    from apclab.envs.gym_adapter import is_miniworld

    others = [e for e in args.gym_env if not is_miniworld(e)]
    if others:
        raise ApclabError(f"collect: --gym-env {others[0]} with MiniWorld envs: MiniWorld envs are image contexts "
                          f"(a frames dataset), others array contexts (.npz); collect them apart")
    if args.workers != 1:
        raise ApclabError("--workers: MiniWorld envs are collected in one process; give --workers 1")
    out = _frames_out(args.out)
    progress = bar("episodes")
    try:
        r = collect.gym_frames(args.gym_env, args.episodes, args.length, out, seed=args.seed, progress=progress)
    finally:
        if hasattr(progress, "close"):
            progress.close()
    print(f"wrote {r.path}: {r.episodes} episodes x {args.length} steps in {len(r.label_names)} MiniWorld envs, "
          f"{r.frames} RGB-D frames, {r.nbytes / 2**20:.1f} MiB; {r.seconds:.1f}s, {r.frames_per_s:.0f} frames/s")
    return 0


def train_frames_cmd(args: argparse.Namespace, cfg, out: Path, bar: Callable[..., Callable]) -> int:
    from apclab.vision.frames import frames_hash, open_frames
    from apclab.vision.training import train_vision

    if getattr(args, "nproc", None) not in (None, 1):
        raise ApclabError(f"--nproc {args.nproc}: the image model trains in one process; leave --nproc out")
    ds = open_frames(args.data)
    b = cfg.vision.batch_size
    progress = bar("episodes", scale=b)
    try:
        result = train_vision(ds, cfg, out, data_hash=frames_hash(args.data),
                              data_path=str(Path(args.data).resolve()), resume=args.resume,
                              device=getattr(args, "device", "cpu") or "cpu", progress=progress)
    finally:
        if hasattr(progress, "close"):
            progress.close()
    if result.extra.get("already_complete"):
        print(f"{out}: the run is already complete (update {result.step}); nothing was changed")
        return 0
    print(f"trained {result.step} updates ({result.step * b} episodes) of the image model into {out} in "
          f"{result.seconds:.1f}s; loss {result.first_loss:.4f} -> {result.final_loss:.4f}")
    return 0


def evaluate_frames(args: argparse.Namespace) -> dict:
    """The metrics of `apclab evaluate` for a run of the image model."""
    from apclab.runloop import training_dataset
    from apclab.vision.evaluation import evaluate_vision
    from apclab.vision.frames import frames_hash, is_frames_dataset, open_frames
    from apclab.vision.training import load_vision_run

    device = getattr(args, "device", "cpu") or "cpu"
    model, cfg, state = load_vision_run(args.run, device)
    ds = open_frames(args.data)
    train_path = training_dataset(args.run, state, is_frames_dataset, frames_hash)
    t0 = time.perf_counter()
    metrics = evaluate_vision(model, cfg, open_frames(train_path), ds, device=device,
                              prediction_errors=not getattr(args, "no_prediction_errors", False))
    metrics["seconds"] = time.perf_counter() - t0
    return metrics
