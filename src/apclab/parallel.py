"""Collection split across worker processes, with exactly the output of one worker.

Every collector takes `part=(start, stop)` and then returns episodes start..stop-1 of the dataset it makes
whole: `collect(..., part=(a, b))` equals `collect(...)` cut to a..b. So the dataset of N workers is, by
construction, the concatenation of parts that do not depend on how many workers made them. How each
collector keeps that promise:

- rooms and worlds (`data.collect_rooms`, `data.collect_world`): every part makes the whole dataset's draws
  from the seed (labels, start cells, actions: a few integers per step, cheap) and simulates only its own
  walks, so the one-worker dataset of a seed is the one it always was;
- Gymnasium envs (`gym_adapter.collect_gym`): an episode that ends too early is redrawn from a stream of its
  own (`[seed, episode, attempt]`), so no episode's draws depend on another's retries.

Workers are `spawn`ed processes (no fork of a parent that may hold threads or a GL context).
"""

from __future__ import annotations

import inspect
import multiprocessing
from collections.abc import Callable
from concurrent.futures import FIRST_EXCEPTION, ProcessPoolExecutor, wait
from typing import Any

import numpy as np

from apclab.data import Dataset
from apclab.errors import ApclabError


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


def collect(
    fn: Callable[..., Dataset],
    kwargs: dict[str, Any],
    episodes: int,
    workers: int,
    parts: int | None = None,
    progress: Callable[[int, int, dict | None], None] | None = None,
) -> Dataset:
    """`fn(episodes=episodes, **kwargs)` made by `workers` processes, each `fn(..., part=(a, b))` for its parts.

    `fn` must be importable by name (a module-level function) and `kwargs` picklable. `parts` (default: one
    per worker) only sets how often `progress(done, total, None)` is called; the output does not depend on it.
    With one worker, `fn` runs in this process and gets `progress` itself, if it takes one.
    """
    if workers < 1:
        raise ApclabError(f"--workers: must be >= 1, got {workers}")
    if episodes < 1:
        raise ApclabError(f"--episodes: must be >= 1, got {episodes}")
    if workers == 1:
        takes_progress = "progress" in inspect.signature(fn).parameters
        return fn(episodes=episodes, **kwargs, **({"progress": progress} if takes_progress else {}))
    ranges = split(episodes, parts or workers)
    results: dict[tuple[int, int], Dataset] = {}
    ctx = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(max_workers=min(workers, len(ranges)), mp_context=ctx) as pool:
        pending = {pool.submit(fn, episodes=episodes, part=r, **kwargs): r for r in ranges}
        done_episodes = 0
        try:
            while pending:
                finished, _ = wait(pending, return_when=FIRST_EXCEPTION)
                for f in finished:
                    r = pending.pop(f)
                    results[r] = f.result()  # a worker's ApclabError is raised here, as it would be in one process
                    done_episodes += r[1] - r[0]
                    if progress is not None:
                        progress(done_episodes, episodes, None)
        except BaseException:
            pool.shutdown(wait=True, cancel_futures=True)
            raise
    return concat([results[r] for r in ranges])
