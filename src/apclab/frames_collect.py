"""`apclab collect --home`: random-policy episodes in the egocentric home, written chunk by chunk (frames.py).

Episode `i` is a pure function of (seed, i): its start room is `i % n_rooms`, its reset seed and its actions
come from `np.random.default_rng([seed, i])`. So the dataset is the same whatever the number of worker
processes, and chunk `c` (episodes `c * chunk_size ...`) can be made by any worker. Each worker process owns one
headless OpenGL context (one env), made once; the chunks are shared out as they finish.
"""

from __future__ import annotations

import multiprocessing as mp
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from apclab.envs.egocentric import ACTION_NAMES, make_home_env
from apclab.envs.homes import Home, load_home
from apclab.errors import ApclabError
from apclab.frames import FramesWriter, base_meta, write_chunk

_ENV = None  # one env per worker process


@dataclass(frozen=True)
class Job:
    home_text: str
    home_source: str
    home_fmt: str
    episodes: int
    tau: int
    seed: int
    size: int
    chunk_size: int
    folder: str


def _home(job: Job) -> Home:
    from apclab.envs.homes import parse_home

    return parse_home(job.home_text, job.home_source, job.home_fmt)


def episode(env, i: int, n_rooms: int, tau: int, seed: int) -> dict[str, np.ndarray]:
    """Episode i: reset in room i % n_rooms, then tau random actions. Arrays as in frames.ARRAYS, without n."""
    rng = np.random.default_rng([seed, i])
    obs, info = env.reset(seed=int(rng.integers(2**31)), options={"room": i % n_rooms})
    actions = rng.integers(0, len(ACTION_NAMES), size=tau)
    rgb, depth, rooms, pose = [obs["rgb"]], [obs["depth"]], [info["room"]], [(*info["pos"], info["dir"])]
    for a in actions:
        obs, _, _, _, info = env.step(int(a))
        rgb.append(obs["rgb"])
        depth.append(obs["depth"])
        rooms.append(info["room"])
        pose.append((*info["pos"], info["dir"]))
    mm = np.rint(np.clip(np.stack(depth)[..., 0], 0.0, 65.535) * 1000.0).astype(np.uint16)  # millimetres
    return {"rgb": np.stack(rgb), "depth": mm, "actions": actions.astype(np.int64),
            "rooms": np.array(rooms, dtype=np.int64), "pose": np.array(pose, dtype=np.float32)}


def make_chunk(job: Job, c: int) -> tuple[int, int, dict[str, str]]:
    """Collect and save chunk c; returns (c, episodes in it, sha256 of its files)."""
    global _ENV
    home = _home(job)
    if _ENV is None:
        _ENV = make_home_env(home, size=job.size, max_episode_steps=job.tau + 1)
    lo, hi = c * job.chunk_size, min((c + 1) * job.chunk_size, job.episodes)
    eps = [episode(_ENV, i, len(home.rooms), job.tau, job.seed) for i in range(lo, hi)]
    arrays = {k: np.stack([e[k] for e in eps]) for k in eps[0]}
    return c, hi - lo, write_chunk(Path(job.folder), c, arrays)


def _worker(args: tuple[Job, int]) -> tuple[int, int, dict[str, str]]:
    return make_chunk(*args)


@dataclass
class CollectResult:
    path: Path
    episodes: int
    frames: int
    seconds: float
    label_names: list[str]
    nbytes: int

    @property
    def frames_per_s(self) -> float:
        return self.frames / max(self.seconds, 1e-9)


def collect_home(
    home: Home | str | Path | None, episodes: int, tau: int, out: str | Path, seed: int = 0, workers: int = 1,
    chunk_size: int = 64, size: int = 64, progress: Callable[[int, int, dict | None], None] | None = None,
) -> CollectResult:
    """Collect `episodes` random walks of `tau` steps into the frames dataset `out`, with `workers` processes."""
    if episodes < 1:
        raise ApclabError(f"--episodes: must be >= 1, got {episodes}")
    if tau < 1:
        raise ApclabError(f"--length: must be >= 1, got {tau}")
    if workers < 1:
        raise ApclabError(f"--workers: must be >= 1, got {workers}")
    if chunk_size < 1:
        raise ApclabError(f"chunk_size: must be >= 1, got {chunk_size}")
    if not isinstance(home, Home):
        home = load_home(home)
    fmt = "json" if home.source.lower().endswith(".json") else "toml"
    writer = FramesWriter(out)
    job = Job(home.text, home.source, fmt, episodes, tau, seed, size, chunk_size, str(writer.tmp))
    n_chunks = -(-episodes // chunk_size)
    hashes: dict[int, dict[str, str]] = {}
    counts: dict[int, int] = {}
    t0 = time.perf_counter()
    done = 0
    pool = None
    try:
        if workers == 1:
            results = (make_chunk(job, c) for c in range(n_chunks))
        else:  # spawn: each worker starts clean and makes its own OpenGL context
            pool = mp.get_context("spawn").Pool(min(workers, n_chunks))
            results = pool.imap_unordered(_worker, [(job, c) for c in range(n_chunks)])
        for c, n, h in results:
            hashes[c], counts[c] = h, n
            done += n
            if progress is not None:
                progress(done, episodes, None)
        if pool is not None:
            pool.close()
            pool.join()
        seconds = time.perf_counter() - t0
        chunks = [{"index": c, "episodes": counts[c], "sha256": hashes[c]} for c in range(n_chunks)]
        meta = base_meta(episodes, tau, size, chunk_size, home.room_names, n_actions=len(ACTION_NAMES),
                         action_names=list(ACTION_NAMES), generator="home", home=home.text, home_file=home.source,
                         seed=seed, chunks=chunks)
        writer.commit(meta)
    except BaseException:
        if pool is not None:
            pool.terminate()
        writer.abort()
        raise
    frames = episodes * (tau + 1)
    return CollectResult(Path(out), episodes, frames, seconds, home.room_names,
                         sum(f.stat().st_size for f in Path(out).iterdir()))
