"""Egocentric-home benchmarks (never part of the test suite): `python benchmarks/bench_frames.py`.

1. Collection speed: frames/s of `collect_home` with 1 and with 2 worker processes, same episodes, same run
   (each includes starting its workers and writing the chunks; the datasets are checked equal).
2. Streaming: with `--stream DATASET`, trains the image model (`small` preset) for `--updates` updates on that
   frames dataset in a child process and reports the child's peak resident memory beside the dataset's size
   on disk: training reads minibatches from the chunks and never holds the dataset.
Writes benchmarks/results_frames.json and prints a table.
"""

from __future__ import annotations

import argparse
import json
import platform
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from apclab import collect
from apclab.vision.frames import frames_hash, open_frames

STREAM_CHILD = """
import sys, time, resource
from apclab.config import parse_set, preset
from apclab.vision.frames import open_frames
from apclab.vision.training import train_vision
ds = open_frames(sys.argv[1])
cfg = parse_set(["vision.epochs=1000"], preset("small"))
t0 = time.perf_counter()
r = train_vision(ds, cfg, sys.argv[2], stop_after=int(sys.argv[3]))
print(r.step, time.perf_counter() - t0, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)
"""


def collection(episodes: int, tau: int, home: str | None) -> list[dict]:
    rows, hashes = [], []
    with tempfile.TemporaryDirectory() as tmp:
        for workers in (1, 2):
            out = Path(tmp) / f"w{workers}.frames"
            r = collect.home(home, episodes, tau, out, seed=0, workers=workers)
            hashes.append(frames_hash(out))
            rows.append({"workers": workers, "episodes": episodes, "frames": r.frames, "seconds": r.seconds,
                         "frames_per_s": r.frames_per_s})
    assert hashes[0] == hashes[1], "the dataset depends on the number of workers"
    return rows


def streaming(dataset: str, updates: int) -> dict:
    ds = open_frames(dataset)
    with tempfile.TemporaryDirectory() as tmp:
        out = subprocess.run([sys.executable, "-c", STREAM_CHILD, dataset, str(Path(tmp) / "run"), str(updates)],
                             capture_output=True, text=True, check=True).stdout.split()
    step, seconds, maxrss_kib = int(out[0]), float(out[1]), int(out[2])
    return {"dataset": dataset, "dataset_bytes_on_disk": ds.nbytes, "episodes": ds.n_episodes, "updates": step,
            "seconds": seconds, "peak_rss_bytes": maxrss_kib * 1024}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--episodes", type=int, default=400, help="episodes collected per worker count")
    p.add_argument("--length", type=int, default=10, help="tau")
    p.add_argument("--home", help="home file (default: the built-in home)")
    p.add_argument("--stream", help="a frames dataset to measure training's peak memory on")
    p.add_argument("--updates", type=int, default=50, help="updates of the streaming measurement")
    args = p.parse_args()
    results: dict = {"machine": platform.processor() or platform.machine(), "cpus": __import__("os").cpu_count(),
                     "when": time.strftime("%Y-%m-%d %H:%M")}
    results["collection"] = collection(args.episodes, args.length, args.home)
    for row in results["collection"]:
        print(f"collect, {row['workers']} worker(s): {row['frames']} frames in {row['seconds']:.1f}s = "
              f"{row['frames_per_s']:.0f} frames/s")
    if args.stream:
        s = results["streaming"] = streaming(args.stream, args.updates)
        print(f"train {s['updates']} updates on {s['dataset']} ({s['dataset_bytes_on_disk'] / 2**30:.2f} GiB on disk,"
              f" {s['episodes']} episodes): peak RSS {s['peak_rss_bytes'] / 2**20:.0f} MiB, {s['seconds']:.0f}s")
    _ = resource  # the child measures itself
    path = Path(__file__).with_name("results_frames.json")
    path.write_text(json.dumps(results, indent=1))
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
