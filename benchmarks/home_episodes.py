"""What an episode of the egocentric home costs to collect, this round's ways against the former ones, in one
process, rounds alternating (never part of the test suite): `python benchmarks/home_episodes.py`.

1. The home kept from the first reset and its static scene compiled once (`EgoHome._gen_world`,
   `_render_static`) against MiniWorld's way: the home rebuilt and its scene compiled into display list 1 at
   every reset.
2. No 24x24 `info["low_res"]` (`low_res=None`, what the collection's workers make) against pooling it at each
   step.
Episodes as `collect.home_episode` makes them (built-in home, tau = 10). Prints median ms an episode and the
ratio; docs/performance.md, ninth round.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from apclab.collect import home_episode
from apclab.envs.egocentric import make_home_env


def alternate(env, ways: dict, rounds: int, episodes: int) -> dict[str, float]:
    """Median ms an episode of each way: {name: setup()} where setup() prepares the env (called before each
    episode)."""
    times: dict[str, list[float]] = {name: [] for name in ways}
    names = list(ways)
    for r in range(rounds):
        for name in names if r % 2 == 0 else names[::-1]:
            t = time.perf_counter()
            for i in range(episodes):
                ways[name]()
                home_episode(env, i, len(env.home.rooms), 10, 0)
            times[name].append((time.perf_counter() - t) / episodes * 1e3)
    return {name: float(np.median(v)) for name, v in times.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rounds", type=int, default=6)
    ap.add_argument("--episodes", type=int, default=100, help="episodes a round")
    args = ap.parse_args()
    env = make_home_env(None, max_episode_steps=11)
    home_episode(env, 0, len(env.home.rooms), 10, 0)  # the first reset builds and compiles
    miniworld_env = next(c for c in type(env).__mro__ if c.__name__ == "MiniWorldEnv")
    ours = type(env)._render_static

    def miniworld_way():
        env._static = None
        env._render_static = lambda: miniworld_env._render_static(env)

    def kept():
        env._render_static = lambda: ours(env)

    env.low_res = None
    a = alternate(env, {"MiniWorld's way": miniworld_way, "kept": kept}, args.rounds, args.episodes)
    kept()
    b = alternate(env, {"low_res 24": lambda: setattr(env, "low_res", 24),
                        "low_res None": lambda: setattr(env, "low_res", None)}, args.rounds, args.episodes)
    for pair in (a, b):
        (before, t0), (after, t1) = pair.items()
        print(f"{before}: {t0:.2f} ms an episode, {after}: {t1:.2f} ms: {t0 / t1:.2f}x")


if __name__ == "__main__":
    main()
