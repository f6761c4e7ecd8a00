"""Scale-out benchmark (never part of the test suite): `python benchmarks/distributed.py [--out DIR]`.

1. Training: `apclab train --nproc 1` (torch's default threads, and 1 thread) against `--nproc 2` (DDP, gloo,
   1 thread per rank), in alternating rounds so that load from other jobs on the machine falls on all of them
   alike. Episodes/s is the run's own `train/episodes_per_s` (metrics.jsonl) after its first log line, so
   process start-up and the first updates are left out; the wall time of the whole command is shown beside.
   CPU seconds per 1,000 episodes (user + system of all the command's processes, a run of E/4 episodes
   subtracted from one of E to leave start-up out) say what the work costs whatever else the machine runs:
   with 2 idle cores, 2 ranks could reach at most 2 x (CPU per episode of 1 process) / (that of 2 ranks).
2. Collection: `apclab collect --workers 1` against `--workers 2`, wall time of the command, for the built-in
   rooms (vectorized numpy) and for two MiniGrid envs (stepped one at a time).
Prints a table with the ratios and the load average before and after; writes DIR/distributed.json.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

APCLAB = [sys.executable, "-m", "apclab"]


def _cpu_of_children() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def _run(args: list[str], env: dict | None = None) -> tuple[float, float]:
    """Wall seconds and CPU seconds (all its processes) of one apclab command."""
    t0, c0 = time.perf_counter(), _cpu_of_children()
    subprocess.run(APCLAB + args, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env,
                   timeout=3600)
    return time.perf_counter() - t0, _cpu_of_children() - c0


def _steady_episodes_per_s(run: Path) -> float:
    lines = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()][1:]
    return sum(x["train/episodes_per_s"] for x in lines) / len(lines)  # log intervals of equal length


def train_rounds(data: Path, work: Path, rounds: int, preset: str, episodes: int, sets: list[str]) -> dict:
    variants = {
        "1 process, default threads": (["--nproc", "1"], {}),
        "1 process, 1 thread": (["--nproc", "1"], {"OMP_NUM_THREADS": "1"}),
        "2 processes (DDP, gloo), 1 thread each": (["--nproc", "2"], {}),
    }
    results: dict[str, dict[str, list[float]]] = {
        k: {"episodes_per_s": [], "wall_s": [], "cpu_s_per_1000_episodes": []} for k in variants}
    for r in range(rounds):
        for i, (name, (flags, extra)) in enumerate(variants.items()):
            cpu = {}
            for n in (episodes // 4, episodes):
                run = work / f"train-{r}-{i}-{n}"
                cmd = ["train", "--data", str(data), "--preset", preset, "--set", f"train.episodes={n}",
                       "--set", "train.log_every=10", "--out", str(run), *flags]
                for item in sets:
                    cmd += ["--set", item]
                wall, cpu[n] = _run(cmd, {**os.environ, **extra})
            results[name]["wall_s"].append(wall)
            results[name]["episodes_per_s"].append(_steady_episodes_per_s(run))
            results[name]["cpu_s_per_1000_episodes"].append(
                1000 * (cpu[episodes] - cpu[episodes // 4]) / (episodes - episodes // 4))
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
                                      str(work / f"c-{r}-{w}.npz")])[0])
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
    p.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE", help="config override")
    p.add_argument("--no-collect", action="store_true", help="leave out the collection part")
    args = p.parse_args()
    load_before = os.getloadavg()
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        data = work / "train.npz"
        _run(["collect", "--episodes", "20000", "--length", "15", "--seed", "1", "--out", str(data)])
        training = train_rounds(data, work, args.rounds, args.preset, args.episodes, args.set)
        collection = {} if args.no_collect else collect_rounds(work, args.rounds)
    load_after = os.getloadavg()
    base = training["1 process, default threads"]["episodes_per_s"]
    print(f"cores: {os.cpu_count()}, load average before {load_before[0]:.2f}, after {load_after[0]:.2f}")
    print(f"training, preset {args.preset} {' '.join(args.set)}, {args.episodes} episodes per run, "
          f"median of {args.rounds} rounds:")
    for name, r in training.items():
        print(f"  {name:42s} {r['episodes_per_s']:8.0f} episodes/s  x{r['episodes_per_s'] / base:.2f}  "
              f"(command {r['wall_s']:.1f} s; {r['cpu_s_per_1000_episodes']:.2f} CPU s per 1000 episodes)")
    if collection:
        print("collection, wall time of the command:")
    for name, r in collection.items():
        print(f"  {name:58s} 1 worker {r['wall_s_1_worker']:.1f} s, 2 workers {r['wall_s_2_workers']:.1f} s "
              f"(x{r['wall_s_1_worker'] / r['wall_s_2_workers']:.2f}), identical: {r['identical']}")
    Path(args.out).mkdir(parents=True, exist_ok=True)
    (Path(args.out) / "distributed.json").write_text(json.dumps(
        {"load_before": load_before, "load_after": load_after, "cores": os.cpu_count(), "preset": args.preset,
         "set": args.set, "episodes": args.episodes, "training": training, "collection": collection}, indent=1))


if __name__ == "__main__":
    main()
