"""Random-trajectory collection from every source apclab knows, with one worker pool.

Sources: rooms (`rooms`), worlds of rooms (`world`), the floors of a building one level up (`floors`), Gymnasium
envs (`gym`) into a `Dataset` (data.py), and the
egocentric 3D home (`home`) into a frames dataset on disk (vision/frames.py).

Every dataset is the same whatever the number of workers. Each collector can make any contiguous part of its
dataset on its own, and a part equals the same episodes of the whole:
- rooms and worlds: every part makes the whole dataset's draws from the seed (labels, start cells, actions: a
  few integers per step, cheap) and simulates only its own walks, so the one-worker dataset of a seed is the
  one it always was;
- Gymnasium envs: an episode that ends too early is redrawn from a stream of its own (`[seed, episode,
  attempt]`), so no episode's draws depend on another's retries;
- the home: episode `i` is a pure function of (seed, i) (its start room is `i % n_rooms`, its reset seed and
  actions come from `default_rng([seed, i])`), written in chunks that any worker can make.
Workers are `spawn`ed processes (no fork of a parent that may hold threads or a GL context), in one pool
(`in_workers`). Errors name the argument (`episodes`); the CLI maps arguments to its flags.
"""

from __future__ import annotations

import functools
import inspect
import multiprocessing
import os
import time
from collections.abc import Callable, Iterator
from concurrent.futures import FIRST_EXCEPTION, ProcessPoolExecutor, wait
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

import apclab
from apclab.data import Dataset
from apclab.envs.egocentric import TURN_DEGREES
from apclab.envs.gridworld import N_ACTIONS, Layout, obs_spec, observe, random_walks
from apclab.envs.layouts import Room, World, rooms_to_text
from apclab.errors import ApclabError

if TYPE_CHECKING:
    from gymnasium import Env

    from apclab.envs.homes import Home

Progress = Callable[[int, int, dict | None], None]
MAX_RETRIES = 20  # gym: episode attempts per wanted episode before giving up on an env that ends too early


# --- arguments and parts ----------------------------------------------------------------------------------------


def check_counts(episodes: int, length: int, workers: int = 1) -> None:
    """The counts every collector takes, checked by argument name."""
    for name, value in (("episodes", episodes), ("length", length), ("workers", workers)):
        if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < 1:
            raise ApclabError(f"{name}: must be an integer >= 1, got {value!r}")


def available_bytes() -> int:
    """Memory this process may still take: MemAvailable of /proc/meminfo (physical memory where it is not read)."""
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    except OSError:
        pass
    return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")


def check_memory(episodes: int, length: int, obs_size: int, walked: int | None = None) -> None:
    """Refuse, before anything is allocated, walks that would not fit in memory: the draws of all `episodes`
    (actions, start cells, labels) and, for the `walked` of them this process simulates, the observations of the
    walk and its continuation (float32) with the positions and rooms beside them."""
    walked = episodes if walked is None else walked
    need = episodes * (16 * length + 24) + walked * (2 * length + 1) * (4 * obs_size + 32)
    have = available_bytes()
    if need > have:
        raise ApclabError(f"episodes {episodes} x length {length}: about {need / 2**30:.1f} GiB of walks "
                          f"({obs_size} values per observation), more than the {have / 2**30:.1f} GiB of memory "
                          f"available; collect fewer or shorter walks")


def part_slice(part: tuple[int, int] | None, episodes: int) -> slice:
    """The episodes a..b-1 of a dataset of `episodes` (all of them for None)."""
    if part is None:
        return slice(0, episodes)
    a, b = part
    if not 0 <= a < b <= episodes:
        raise ApclabError(f"part {part}: must be (a, b) with 0 <= a < b <= {episodes} episodes")
    return slice(a, b)


def split(episodes: int, parts: int) -> list[tuple[int, int]]:
    """`parts` contiguous (start, stop) ranges covering 0..episodes, sizes differing by at most one."""
    edges = np.linspace(0, episodes, min(parts, episodes) + 1).round().astype(int)
    return [(int(a), int(b)) for a, b in zip(edges[:-1], edges[1:], strict=True)]


def concat(parts: list[Dataset]) -> Dataset:
    """The episodes of `parts`, in order, as one dataset (their label names and meta agree)."""
    first = parts[0]

    def cat(get: Callable[[Dataset], np.ndarray | None]) -> np.ndarray | None:
        arrays = [get(p) for p in parts]
        return None if arrays[0] is None else np.concatenate(arrays)

    return Dataset(cat(lambda p: p.obs), cat(lambda p: p.actions), cat(lambda p: p.labels), first.label_names,
                   first.meta, cat(lambda p: p.future_obs), cat(lambda p: p.future_actions),
                   {k: cat(lambda p, k=k: p.extra[k]) for k in first.extra})


# --- the worker pool --------------------------------------------------------------------------------------------


def in_workers(calls: list[Callable[[], Any]], workers: int) -> Iterator[tuple[int, Any]]:
    """Run zero-argument calls (partials of module-level functions, picklable) in `workers` spawned processes;
    yield (index, result) as each finishes. The first error is raised here, as it would be in one process, once
    the pending calls are cancelled."""
    ctx = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(max_workers=min(workers, len(calls)), mp_context=ctx) as pool:
        pending = {pool.submit(c): i for i, c in enumerate(calls)}
        try:
            while pending:
                finished, _ = wait(pending, return_when=FIRST_EXCEPTION)
                for f in finished:
                    yield pending.pop(f), f.result()
        except BaseException:
            pool.shutdown(wait=True, cancel_futures=True)
            raise


def in_parts(fn: Callable[..., Dataset], kwargs: dict[str, Any], episodes: int, workers: int = 1,
             parts: int | None = None, progress: Progress | None = None) -> Dataset:
    """`fn(episodes=episodes, **kwargs)` made by `workers` processes, each `fn(..., part=(a, b))` for its parts.
    `parts` (default: one per worker) only sets how often `progress(done, total, None)` is called; the output
    does not depend on it. With one worker, `fn` runs in this process and gets `progress` itself, if it takes one.
    """
    check_counts(episodes, 1, workers)
    if workers == 1:
        takes_progress = "progress" in inspect.signature(fn).parameters
        return fn(episodes=episodes, **kwargs, **({"progress": progress} if takes_progress else {}))
    ranges = split(episodes, parts or workers)
    results: dict[int, Dataset] = {}
    done = 0
    calls = [functools.partial(fn, episodes=episodes, part=r, **kwargs) for r in ranges]
    for i, ds in in_workers(calls, workers):
        results[i] = ds
        done += ranges[i][1] - ranges[i][0]
        if progress is not None:
            progress(done, episodes, None)
    return concat([results[i] for i in range(len(ranges))])


# --- rooms and worlds -------------------------------------------------------------------------------------------


def _balanced_labels(rng: np.random.Generator, n: int, k: int) -> np.ndarray:
    return rng.permutation(np.arange(n) % k)


def _walks(layout: Layout, rng: np.random.Generator, slot: np.ndarray, length: int, obs: str, patch: int,
           cut: slice = slice(None)):
    """The walks `cut` of a dataset: the draws of all of them are made (cheap), only those in `cut` are walked,
    so a part of a dataset equals the same episodes of the whole."""
    pos = layout.random_starts(rng, slot)
    actions = rng.integers(0, 4, size=(len(slot), 2 * length))  # the walk and its continuation
    slot, pos, actions = slot[cut], pos[cut], actions[cut]
    slots, positions = random_walks(layout, slot, pos, actions)
    o = np.stack([observe(layout, slots[:, t], positions[:, t], obs, patch) for t in range(2 * length + 1)], 1)
    return o, actions, slots, positions


def _grid_dataset(layout: Layout, o, actions, slots, positions, labels, names: list[str], length: int,
                  meta: dict) -> Dataset:
    return Dataset(o[:, : length + 1], actions[:, :length], labels.astype(np.int64), names, meta,
                   o[:, length + 1 :], actions[:, length:],
                   {"positions": positions[:, : length + 1], "slots": slots[:, : length + 1]})


def _grid_meta(generator: str, layout: Layout, obs: str, patch: int, seed: int, **extra: str) -> dict:
    return {"generator": generator, **extra, "obs_mode": obs, "patch": patch, "seed": seed, "n_actions": 4,
            "obs_spec": obs_spec(obs, layout.room_shape, patch), "apclab_version": apclab.__version__}


def _grid_walks(layout: Layout, episodes: int, length: int, seed: int, obs: str, patch: int,
                part: tuple[int, int] | None, n_starts: int):
    """The checks and draws rooms and worlds share: each episode's start (room or slot, balanced over
    `n_starts`) and the walks of `part`. -> (cut, starts of all episodes, obs, actions, slots, positions)."""
    check_counts(episodes, length)
    cut = part_slice(part, episodes)
    check_memory(episodes, length, sum(x["size"] for x in obs_spec(obs, layout.room_shape, patch)),
                 cut.stop - cut.start)
    rng = np.random.default_rng(seed)
    starts = _balanced_labels(rng, episodes, n_starts)
    return (cut, starts, *_walks(layout, rng, starts, length, obs, patch, cut))


def rooms(rooms: list[Room], episodes: int, length: int, seed: int = 0, obs: str = "position", patch: int = 3,
          part: tuple[int, int] | None = None) -> Dataset:
    """`episodes` random walks of `length` steps, an equal share in each room (labels = room index).
    With `part=(a, b)`, only episodes a..b-1 of that dataset."""
    layout = Layout.from_rooms(rooms)
    cut, labels, o, actions, slots, positions = _grid_walks(layout, episodes, length, seed, obs, patch, part,
                                                            len(rooms))
    meta = _grid_meta("rooms", layout, obs, patch, seed, rooms=rooms_to_text({r.name: r for r in rooms}))
    return _grid_dataset(layout, o, actions, slots, positions, labels[cut], [r.name for r in rooms], length, meta)


def world(world: World, episodes: int, length: int, seed: int = 0, obs: str = "position", patch: int = 3,
          part: tuple[int, int] | None = None) -> Dataset:
    """Random walks in a world; an episode starts in a uniformly drawn slot and is labelled by its start room.
    With `part=(a, b)`, only episodes a..b-1 of that dataset."""
    layout = Layout.from_world(world)
    cut, slot0, o, actions, slots, positions = _grid_walks(layout, episodes, length, seed, obs, patch, part,
                                                           layout.n_slots)
    meta = _grid_meta("world", layout, obs, patch, seed, rooms=rooms_to_text(world.rooms), world=world.to_text())
    return _grid_dataset(layout, o, actions, slots, positions, layout.slot_room[slot0[cut]],
                         list(layout.room_names), length, meta)


# --- Gymnasium envs ---------------------------------------------------------------------------------------------


def floors(floors: list[World], episodes: int, tau: int, seed: int, names: list[str] | None = None) -> Dataset:
    """Random abstract walks of `tau` steps (and their continuation of `tau` more), episodes balanced over the
    floors (`envs.building`), each from a uniformly random place: obs one-hot places (N, T+1, P), label the
    floor."""
    rng = np.random.default_rng(seed)
    labels = np.arange(episodes) % len(floors)
    rng.shuffle(labels)
    p = Layout.from_world(floors[0]).n_slots
    slots = np.zeros((episodes, 2 * tau + 1), dtype=np.int64)
    actions = rng.integers(0, N_ACTIONS, size=(episodes, 2 * tau))
    start = rng.integers(0, p, size=episodes)
    for k, floor in enumerate(floors):  # one vectorized walk per floor
        idx = np.flatnonzero(labels == k)
        layout = Layout.from_world(floor)
        slots[idx], _ = random_walks(layout, start[idx], np.zeros((len(idx), 2), dtype=np.int64), actions[idx])
    obs = np.eye(p, dtype=np.uint8)[slots]
    meta = {"generator": "floors", "floors": [f.to_text() for f in floors], "obs_mode": "position", "patch": 1,
            "seed": seed, "n_actions": N_ACTIONS, "obs_spec": [{"name": "place", "kind": "onehot", "size": p}],
            "apclab_version": apclab.__version__}
    return Dataset(obs[:, :tau + 1], actions[:, :tau], labels.astype(np.int64),
                   names or [f"floor-{k}" for k in range(len(floors))], meta, obs[:, tau + 1:], actions[:, tau:],
                   {"slots": slots[:, :tau + 1]})


def gym(env_ids: list[str], episodes: int, length: int, seed: int = 0, progress: Progress | None = None,
        part: tuple[int, int] | None = None, encoding: str = "onehot") -> Dataset:
    """Random-policy episodes of `length` steps (plus a continuation of `length`), an equal share per env id
    (envs/gym_adapter.py makes, encodes and checks them: MiniGrid views one-hot by default). An episode that
    terminates or truncates before 2 * length steps is dropped and a new one drawn from a stream of its own,
    `default_rng([seed, episode, attempt])`."""
    from apclab.envs.gym_adapter import check_envs, make, obs_spec

    check_counts(episodes, length)
    cut = part_slice(part, episodes)
    envs = [make(e, encoding) for e in env_ids]
    obs_size, n_actions = check_envs(env_ids, envs)
    rng = np.random.default_rng(seed)
    # The whole dataset's first draws (cheap), then this part's: the draws of episode i do not depend on the part.
    labels = rng.permutation(np.arange(episodes) % len(env_ids))[cut]
    actions = rng.integers(0, n_actions, size=(episodes, 2 * length))[cut]
    reset_seeds = rng.integers(2**31, size=episodes)[cut]
    n = len(labels)
    obs = np.zeros((n, 2 * length + 1, obs_size), dtype=np.float32)
    for i in range(n):  # external envs step one at a time; this is collection, not a training hot path
        env = envs[labels[i]]
        reset_seed = int(reset_seeds[i])
        for attempt in range(MAX_RETRIES):
            o, _ = env.reset(seed=reset_seed)
            frames = [np.asarray(o, dtype=np.float32).reshape(-1)]
            for t in range(2 * length):
                o, _, term, trunc, _ = env.step(int(actions[i, t]))
                frames.append(np.asarray(o, dtype=np.float32).reshape(-1))
                if (term or trunc) and t < 2 * length - 1:
                    break
            if len(frames) == 2 * length + 1:
                obs[i] = np.stack(frames)
                break
            retry = np.random.default_rng([seed, cut.start + i, attempt + 1])
            actions[i] = retry.integers(0, n_actions, size=2 * length)
            reset_seed = int(retry.integers(2**31))
            if attempt == MAX_RETRIES - 1:
                raise ApclabError(f"gym env {env_ids[labels[i]]}: episodes end before {2 * length} steps "
                                  f"{MAX_RETRIES} times in a row; use a shorter length")
        if progress is not None:
            progress(i + 1, n, None)
    spec = obs_spec(env_ids, envs[0], encoding)
    if all(seg["kind"] == "onehot" for seg in spec):
        obs = obs.astype(np.uint8)  # 0/1: a quarter of the bytes (gridworld datasets are stored so too)
    meta = {"generator": "gym", "env_ids": list(env_ids), "seed": seed, "n_actions": n_actions,
            "encoding": encoding, "obs_spec": spec, "apclab_version": apclab.__version__}
    for env in envs:
        env.close()
    return Dataset(obs[:, : length + 1], actions[:, :length], labels.astype(np.int64), list(env_ids), meta,
                   obs[:, length + 1 :], actions[:, length:])


# --- MiniWorld envs as image contexts -----------------------------------------------------------------------


def gym_frames(env_ids: list[str], episodes: int, tau: int, out: str | Path, seed: int = 0, size: int = 64,
               chunk_size: int = 64, progress: Progress | None = None) -> HomeResult:
    """MiniWorld env ids (`MiniWorld-*`) as contexts, one label each, into a frames dataset `out` of the image
    model (64x64 RGB from the env's own camera, depth from `render_depth`): episode i in env i % len(env_ids),
    reset with a seed of its own, then `tau` random actions of the env's action space. An episode that ends
    early (the goal reached) is redrawn from `default_rng([seed, i, attempt])`, as `gym` does."""
    from apclab.envs.gym_adapter import make_miniworld
    from apclab.vision.frames import FramesWriter, base_meta, write_chunk

    check_counts(episodes, tau)
    envs = [make_miniworld(e, size) for e in env_ids]
    n_act = {int(env.action_space.n) for env in envs}
    if len(n_act) > 1:
        raise ApclabError(f"gym envs {', '.join(env_ids)}: disagree on the number of actions {sorted(n_act)}; "
                          f"one dataset needs one")
    n_actions = n_act.pop()
    writer = FramesWriter(out)
    t0 = time.perf_counter()
    chunks = []
    try:
        for c in range(-(-episodes // chunk_size)):
            eps = [_miniworld_episode(envs, env_ids, i, tau, seed, n_actions)
                   for i in range(c * chunk_size, min((c + 1) * chunk_size, episodes))]
            arrays = {k: np.stack([e[k] for e in eps]) for k in eps[0]}
            chunks.append({"index": c, "episodes": len(eps), "sha256": write_chunk(writer.tmp, c, arrays)})
            if progress is not None:
                progress(min((c + 1) * chunk_size, episodes), episodes, None)
        seconds = time.perf_counter() - t0
        names = [str(a).rpartition(".")[2] for a in envs[0].unwrapped.actions][:n_actions]
        meta = base_meta(episodes, tau, size, chunk_size, list(env_ids), n_actions=n_actions, action_names=names,
                         generator="gym", env_ids=list(env_ids), seed=seed, chunks=chunks)
        writer.commit(meta)
    except BaseException:
        writer.abort()
        raise
    finally:
        for env in envs:
            env.close()
    return HomeResult(Path(out), episodes, episodes * (tau + 1), seconds, list(env_ids), _bytes_in(out))


def _miniworld_episode(envs: list, env_ids: list[str], i: int, tau: int, seed: int, n_actions: int) -> dict:
    label = i % len(envs)
    env = envs[label]
    for attempt in range(MAX_RETRIES):
        rng = np.random.default_rng([seed, i, attempt])
        obs, _ = env.reset(seed=int(rng.integers(2**31)))
        actions = rng.integers(0, n_actions, size=tau)
        rgb, depth, pose = [obs], [env.unwrapped.render_depth()], [_pose(env)]
        for t, a in enumerate(actions):
            obs, _, term, trunc, _ = env.step(int(a))
            rgb.append(obs)
            depth.append(env.unwrapped.render_depth())
            pose.append(_pose(env))
            if (term or trunc) and t < tau - 1:
                break
        if len(rgb) == tau + 1:
            return {"rgb": np.stack(rgb), "depth": depth_mm(depth), "actions": actions.astype(np.int64),
                    "rooms": np.full(tau + 1, label, dtype=np.int64), "pose": np.array(pose, dtype=np.float32)}
    raise ApclabError(f"gym env {env_ids[label]}: episodes end before {tau} steps {MAX_RETRIES} times in a row; "
                      f"use a shorter length")


def depth_mm(depth: list[np.ndarray]) -> np.ndarray:
    """Depth frames (each (S, S, 1), metres) as the frames dataset stores them: uint16 millimetres (T+1, S, S)."""
    return np.rint(np.clip(np.stack(depth)[..., 0], 0.0, 65.535) * 1000.0).astype(np.uint16)


def _pose(env) -> tuple[float, float, float]:
    agent = env.unwrapped.agent
    return float(agent.pos[0]), float(agent.pos[2]), float(agent.dir)


# --- the egocentric home ----------------------------------------------------------------------------------------

_ENV: tuple | None = None  # (what it was made for, the env): one home env (one headless OpenGL context) a process,
# made again only for another home, frame size, episode length or turn step


@dataclass(frozen=True)
class HomeJob:
    """What a worker needs to make any chunk of a home dataset (picklable: the home as its text)."""

    home_text: str
    home_source: str
    home_fmt: str
    episodes: int
    tau: int
    seed: int
    size: int
    chunk_size: int
    folder: str
    turn_degrees: float = TURN_DEGREES


def home_episode(env: Env, i: int, n_rooms: int, tau: int, seed: int) -> dict[str, np.ndarray]:
    """Episode i: reset in room i % n_rooms, then tau random actions. Arrays as in frames.ARRAYS, without n."""
    from apclab.envs.egocentric import ACTION_NAMES

    rng = np.random.default_rng([seed, i])
    obs, info = env.reset(seed=int(rng.integers(2**31)), options={"room": i % n_rooms})
    actions = rng.integers(0, len(ACTION_NAMES), size=tau)
    rgb, depth, rooms_, pose = [obs["rgb"]], [obs["depth"]], [info["room"]], [(*info["pos"], info["dir"])]
    for a in actions:
        obs, _, _, _, info = env.step(int(a))
        rgb.append(obs["rgb"])
        depth.append(obs["depth"])
        rooms_.append(info["room"])
        pose.append((*info["pos"], info["dir"]))
    return {"rgb": np.stack(rgb), "depth": depth_mm(depth), "actions": actions.astype(np.int64),
            "rooms": np.array(rooms_, dtype=np.int64), "pose": np.array(pose, dtype=np.float32)}


def home_chunk(job: HomeJob, c: int) -> tuple[int, dict[str, str]]:
    """Collect and save chunk c; returns (episodes in it, sha256 of its files)."""
    global _ENV
    from apclab.envs.egocentric import make_home_env
    from apclab.envs.homes import parse_home
    from apclab.vision.frames import write_chunk

    home = parse_home(job.home_text, job.home_source, job.home_fmt)
    made_for = (job.home_text, job.home_source, job.size, job.tau, job.turn_degrees)
    if _ENV is None or _ENV[0] != made_for:
        if _ENV is not None:
            _ENV[1].close()
        _ENV = (made_for, make_home_env(home, size=job.size, low_res=None, max_episode_steps=job.tau + 1,
                                        turn_degrees=job.turn_degrees))  # frames only
    lo, hi = c * job.chunk_size, min((c + 1) * job.chunk_size, job.episodes)
    eps = [home_episode(_ENV[1], i, len(home.rooms), job.tau, job.seed) for i in range(lo, hi)]
    arrays = {k: np.stack([e[k] for e in eps]) for k in eps[0]}
    return hi - lo, write_chunk(Path(job.folder), c, arrays)


@dataclass
class HomeResult:
    path: Path
    episodes: int
    frames: int
    seconds: float
    label_names: list[str]
    nbytes: int

    @property
    def frames_per_s(self) -> float:
        return self.frames / max(self.seconds, 1e-9)


def home(home: Home | str | Path | None, episodes: int, tau: int, out: str | Path, seed: int = 0, workers: int = 1,
         chunk_size: int = 64, size: int = 64, progress: Progress | None = None,
         turn_degrees: float = TURN_DEGREES) -> HomeResult:
    """Collect `episodes` random walks of `tau` steps in `home` (a `Home`, a home file, or None for the built-in
    one) into the frames dataset `out`, with `workers` processes; `out` appears whole or not at all.
    `turn_degrees`: how far a turn action turns (MiniWorld's 15 by default; in the dataset's meta when not 15)."""
    from apclab.envs.egocentric import ACTION_NAMES, check_turn
    from apclab.envs.homes import Home, load_home
    from apclab.vision.frames import FramesWriter, base_meta

    check_counts(episodes, tau, workers)
    if chunk_size < 1:
        raise ApclabError(f"chunk_size: must be >= 1, got {chunk_size}")
    turn_degrees = check_turn(turn_degrees)
    if not isinstance(home, Home):
        home = load_home(home)
    fmt = "json" if home.source.lower().endswith(".json") else "toml"
    writer = FramesWriter(out)
    job = HomeJob(home.text, home.source, fmt, episodes, tau, seed, size, chunk_size, str(writer.tmp), turn_degrees)
    n_chunks = -(-episodes // chunk_size)
    hashes: dict[int, dict[str, str]] = {}
    counts: dict[int, int] = {}
    t0 = time.perf_counter()
    done = 0
    try:
        if workers == 1:
            results = ((c, home_chunk(job, c)) for c in range(n_chunks))
        else:  # each worker starts clean and makes its own OpenGL context
            results = in_workers([functools.partial(home_chunk, job, c) for c in range(n_chunks)], workers)
        for c, (n, h) in results:
            hashes[c], counts[c] = h, n
            done += n
            if progress is not None:
                progress(done, episodes, None)
        seconds = time.perf_counter() - t0
        chunks = [{"index": c, "episodes": counts[c], "sha256": hashes[c]} for c in range(n_chunks)]
        meta = base_meta(episodes, tau, size, chunk_size, home.room_names, n_actions=len(ACTION_NAMES),
                         action_names=list(ACTION_NAMES), generator="home", home=home.text, home_file=home.source,
                         seed=seed, chunks=chunks)
        if turn_degrees != TURN_DEGREES:  # datasets of the default turn keep the meta they always had
            meta["turn_degrees"] = turn_degrees
        writer.commit(meta)
    except BaseException:
        writer.abort()
        raise
    frames = episodes * (tau + 1)
    return HomeResult(Path(out), episodes, frames, seconds, home.room_names, _bytes_in(out))


def _bytes_in(folder: str | Path) -> int:
    """Bytes on disk of a frames dataset just written (its files)."""
    return sum(f.stat().st_size for f in Path(folder).iterdir())
