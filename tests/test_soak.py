"""Soak test (docs/reliability.md): 1,000,000 episodes of gridworld training in one process, its resident memory
sampled every 10,000 episodes; after a warm-up of 100,000 episodes it must not grow.

Outside the default suite (`slow`). Run it alone, on one thread:

    OMP_NUM_THREADS=1 .venv/bin/python -m pytest -m slow tests/test_soak.py -s

With `APCLAB_SOAK_REPORT=DIR` it also writes DIR/soak_rss.json (the samples) and DIR/soak_rss.png (the curve).
The model is the `debug` preset's (d = 8, hypernet 2 x 32, K = 8) with 100 episodes per update, tau = 15 walks
in the five built-in rooms, a checkpoint every 1,000 updates and a log line every 100: 10,000 updates in all.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import numpy as np
import pytest

from apclab import collect
from apclab.config import parse_set, preset
from apclab.envs.layouts import INFERENCE_ROOMS, load_rooms, select_rooms
from apclab.training import train

EPISODES = 1_000_000
SAMPLE_EVERY = 10_000  # episodes between two memory samples
BATCH = 100  # episodes per update: a sample every 100 updates
WARMUP = 100_000  # episodes before the memory must stay flat
# Samples scatter by about +-5 MiB (the allocator's arenas); the checks compare medians and fit a line. A leak of
# 1 KiB per update (10,000 updates) would add about 9 MiB over the samples after warm-up.
MAX_GROWTH_MIB = 4.0  # median of the last 10 samples minus median of the first 10 after warm-up
MAX_SLOPE_MIB = 4.0  # least-squares slope over the samples after warm-up, MiB per million episodes


def rss_mib() -> float:
    """Resident set size of this process (Linux /proc), MiB."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise RuntimeError("no VmRSS in /proc/self/status")


@pytest.mark.slow
@pytest.mark.skipif(not Path("/proc/self/status").exists(), reason="reads RSS from Linux /proc")
def test_million_episodes_of_training_memory_stays_flat(tmp_path):
    rooms = select_rooms(load_rooms(), INFERENCE_ROOMS, "builtin")
    ds = collect.rooms(rooms, 20_000, 15, seed=1)
    cfg = parse_set([f"train.episodes={EPISODES}", f"train.batch_size={BATCH}", "train.threads=1",
                     "train.checkpoint_every=1000", "train.log_every=100"], preset("debug"))
    samples: list[tuple[int, float, float]] = [(0, rss_mib(), 0.0)]  # (episodes, RSS MiB, seconds)
    t0 = time.perf_counter()

    def progress(step: int, total: int, values: dict) -> None:
        if step * BATCH % SAMPLE_EVERY == 0:
            samples.append((step * BATCH, rss_mib(), time.perf_counter() - t0))

    result = train(ds, cfg, tmp_path / "run", progress=progress)
    assert result.step == EPISODES // BATCH and np.isfinite(result.final_loss)
    assert len(samples) == EPISODES // SAMPLE_EVERY + 1
    episodes = np.array([s[0] for s in samples])
    rss = np.array([s[1] for s in samples])
    after = episodes >= WARMUP
    growth = float(np.median(rss[-10:]) - np.median(rss[after][:10]))
    slope = float(np.polyfit(episodes[after] / 1e6, rss[after], 1)[0])  # MiB per million episodes
    report = os.environ.get("APCLAB_SOAK_REPORT")
    if report:
        _write_report(Path(report), samples, growth, slope, result.first_loss, result.final_loss)
    print(f"RSS {rss[0]:.1f} MiB at start, {rss[after][0]:.1f} after warm-up, {rss[after].min():.1f} to "
          f"{rss[after].max():.1f} after it, final {rss[-1]:.1f}; growth {growth:.2f} MiB, slope {slope:.2f} MiB "
          f"per 1M episodes; {samples[-1][2]:.0f} s")
    assert growth <= MAX_GROWTH_MIB, (growth, rss.tolist())
    assert slope <= MAX_SLOPE_MIB, (slope, rss.tolist())


def _write_report(out: Path, samples: list, growth: float, slope: float, first: float, final: float) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    (out / "soak_rss.json").write_text(json.dumps({
        "episodes": [s[0] for s in samples], "rss_mib": [round(s[1], 2) for s in samples],
        "seconds": [round(s[2], 1) for s in samples], "growth_after_warmup_mib": round(growth, 2),
        "min_after_warmup_mib": round(min(s[1] for s in samples if s[0] >= WARMUP), 2),
        "max_after_warmup_mib": round(max(s[1] for s in samples if s[0] >= WARMUP), 2),
        "slope_mib_per_million_episodes": round(slope, 2), "first_loss": first, "final_loss": final}, indent=1))
    fig, ax = plt.subplots(figsize=(7, 3.2))
    ax.plot([s[0] / 1e3 for s in samples], [s[1] for s in samples], marker=".", lw=1)
    ax.axvline(WARMUP / 1e3, color="grey", ls="--", lw=0.8, label="end of warm-up")
    ax.set_xlabel("episodes trained (thousands)")
    ax.set_ylabel("resident memory (MiB)")
    ax.set_title(f"1M episodes: growth after warm-up {growth:+.1f} MiB, slope {slope:+.1f} MiB per 1M", fontsize=10)
    ax.legend(loc="lower right")
    fig.tight_layout()
    fig.savefig(out / "soak_rss.png", dpi=110)
    plt.close(fig)
