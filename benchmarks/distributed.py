"""Scale-out benchmark (never part of the test suite): `python benchmarks/distributed.py [--out DIR]`.

1. Training: `apclab train --nproc 1` (torch's default threads, and 1 thread) against `--nproc 2` (DDP, gloo,
   1 thread per rank), in alternating rounds so that load from other jobs on the machine falls on all of them
   alike. Episodes/s is the run's own `train/episodes_per_s` (metrics.jsonl) after its first log line, so
   process start-up and the first updates are left out; the wall time of the whole command is shown beside.
2. Collection: `apclab collect --workers 1` against `--workers 2`, wall time of the command, for the built-in
   rooms (vectorized numpy) and for two MiniGrid envs (stepped one at a time).
Prints a table with the ratios and the load average before and after; writes DIR/distributed.json.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

APCLAB = [sys.executable, "-m", "apclab"]


def _run(args: list[str], env: dict | None = None) -> float:
    t0 = time.perf_counter()
    subprocess.run(APCLAB + args, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env,
                   timeout=3600)
    return time.perf_counter() - t0


def _steady_episodes_per_s(run: Path) -> float:
    lines = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()][1:]
    return sum(x["train/episodes_per_s"] for x in lines) / len(lines)  # log intervals of equal length


def train_rounds(data: Path, work: Path, rounds: int, preset: str, episodes: int) -> dict:
    variants = {
        "1 process, default threads": (["--nproc", "1"], {}),
        "1 process, 1 thread": (["--nproc", "1"], {"OMP_NUM_THREADS": "1"}),
        "2 processes (DDP, gloo), 1 thread each": (["--nproc", "2"], {}),
    }
    results: dict[str, dict[str, list[float]]] = {k: {"episodes_per_s": [], "wall_s": []} for k in variants}
    for r in range(rounds):
        for i, (name, (flags, extra)) in enumerate(variants.items()):
            run = work / f"train-{r}-{i}"
            cmd = ["train", "--data", str(data), "--preset", preset, "--set", f"train.episodes={episodes}",
                   "--set", "train.log_every=10", "--out", str(run), *flags]
            wall = _run(cmd, {**os.environ, **extra})
            results[name]["wall_s"].append(wall)
            results[name]["episodes_per_s"].append(_steady_episodes_per_s(run))
    return {k: {m: statistics.median(v) for m, v in d.items()} | {"rounds": d} for k, d in results.items()}


def collect_rounds(work: Path, rounds: int) -> dict:
    sources = {
        "built-in rooms, 20,000 walks of 15 steps": ["--episodes", "20000", "--length", "15"],
        "MiniGrid-Empty-5x5 + FourRooms, 2,000 walks of 10 steps": [
            "--gym-env", "MiniGrid-Empty-5x5-v0", "--gym-env", "MiniGrid-FourRooms-v0", "--episodes", "2000",
            "--length", "10"],
    }
    out = {}
    for name, args in sources.items():
        walls: dict[int, list[float]] = {1: [], 2: []}
        for r in range(rounds):
            for w in (1, 2):
                walls[w].append(_run(["collect", *args, "--seed", "1", "--workers", str(w), "--out",
                                      str(work / f"c-{r}-{w}.npz")]))
        same = (work / "c-0-1.npz").read_bytes() == (work / "c-0-2.npz").read_bytes()
        out[name] = {"wall_s_1_worker": statistics.median(walls[1]), "wall_s_2_workers": statistics.median(walls[2]),
                     "identical": same, "rounds": walls}
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default="benchmarks", help="directory for distributed.json (default: benchmarks)")
    p.add_argument("--rounds", type=int, default=3, help="alternating rounds (default 3)")
    p.add_argument("--preset", default="small", help="training preset (default: small)")
    p.add_argument("--episodes", type=int, default=12_800, help="training episodes per run (default 12,800)")
    args = p.parse_args()
    load_before = os.getloadavg()
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        data = work / "train.npz"
        _run(["collect", "--episodes", "20000", "--length", "15", "--seed", "1", "--out", str(data)])
        training = train_rounds(data, work, args.rounds, args.preset, args.episodes)
        collection = collect_rounds(work, args.rounds)
    load_after = os.getloadavg()
    base = training["1 process, default threads"]["episodes_per_s"]
    print(f"cores: {os.cpu_count()}, load average before {load_before[0]:.2f}, after {load_after[0]:.2f}")
    print(f"training, preset {args.preset}, {args.episodes} episodes per run, median of {args.rounds} rounds:")
    for name, r in training.items():
        print(f"  {name:42s} {r['episodes_per_s']:8.0f} episodes/s  x{r['episodes_per_s'] / base:.2f}  "
              f"(command {r['wall_s']:.1f} s)")
    print("collection, wall time of the command:")
    for name, r in collection.items():
        print(f"  {name:58s} 1 worker {r['wall_s_1_worker']:.1f} s, 2 workers {r['wall_s_2_workers']:.1f} s "
              f"(x{r['wall_s_1_worker'] / r['wall_s_2_workers']:.2f}), identical: {r['identical']}")
    Path(args.out).mkdir(parents=True, exist_ok=True)
    (Path(args.out) / "distributed.json").write_text(json.dumps(
        {"load_before": load_before, "load_after": load_after, "cores": os.cpu_count(), "preset": args.preset,
         "episodes": args.episodes, "training": training, "collection": collection}, indent=1))


if __name__ == "__main__":
    main()
