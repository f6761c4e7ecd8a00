"""Any Gymnasium env as a context source: each env id is one context label.

The env needs a Discrete action space and an array observation (a Box). MiniGrid envs (`MiniGrid-*`) are
wrapped in `ImgObsWrapper`, so the observation is the agent's egocentric 7x7x3 view. Observations are
flattened; all env ids of one dataset must agree on observation size and number of actions.
"""

from __future__ import annotations

from collections.abc import Callable

import gymnasium as gym
import numpy as np

import apclab
from apclab.data import Dataset, part_slice
from apclab.errors import ApclabError

MAX_RETRIES = 20  # episode attempts per wanted episode before giving up on an env that ends too early


def make(env_id: str) -> gym.Env:
    if env_id.startswith("MiniGrid-"):
        import minigrid  # noqa: F401  (registers the MiniGrid ids)
        from minigrid.wrappers import ImgObsWrapper

        try:
            return ImgObsWrapper(gym.make(env_id))
        except gym.error.Error as e:
            raise ApclabError(f"--gym-env {env_id}: {e}") from None
    try:
        env = gym.make(env_id)
    except gym.error.Error as e:
        raise ApclabError(f"--gym-env {env_id}: {e}") from None
    return env


def _check(env_id: str, env: gym.Env) -> None:
    if not isinstance(env.action_space, gym.spaces.Discrete):
        raise ApclabError(f"--gym-env {env_id}: action space {env.action_space} is not Discrete")
    if not isinstance(env.observation_space, gym.spaces.Box):
        raise ApclabError(f"--gym-env {env_id}: observation space {env.observation_space} is not an array (Box)")


def collect_gym(
    env_ids: list[str], episodes: int, length: int, seed: int = 0,
    progress: Callable[[int, int, dict | None], None] | None = None, part: tuple[int, int] | None = None,
) -> Dataset:
    """Random-policy episodes of `length` steps (plus a continuation of `length`), an equal share per env id.

    An episode that terminates or truncates before 2 * length steps is dropped and a new one drawn from a
    stream of its own, `default_rng([seed, episode, attempt])`: no episode depends on another's retries, so
    `part=(a, b)` (episodes a..b-1 only, for workers: parallel.py) equals the same episodes of the whole.
    """
    if episodes < 1 or length < 1:
        raise ApclabError(f"--episodes and --length must be >= 1, got {episodes} and {length}")
    cut = part_slice(part, episodes)
    envs = [make(e) for e in env_ids]
    for e, env in zip(env_ids, envs, strict=True):
        _check(e, env)
    shapes = {int(np.prod(env.observation_space.shape)) for env in envs}
    n_act = {int(env.action_space.n) for env in envs}
    if len(shapes) > 1 or len(n_act) > 1:
        raise ApclabError(f"--gym-env: env ids disagree on observation size {sorted(shapes)} or number of "
                          f"actions {sorted(n_act)}; one dataset needs one of each")
    rng = np.random.default_rng(seed)
    n_actions = n_act.pop()
    # The whole dataset's first draws (cheap), then this part's: the draws of episode i do not depend on the part.
    labels = rng.permutation(np.arange(episodes) % len(env_ids))[cut]
    actions = rng.integers(0, n_actions, size=(episodes, 2 * length))[cut]
    reset_seeds = rng.integers(2**31, size=episodes)[cut]
    n = len(labels)
    obs = np.zeros((n, 2 * length + 1, shapes.pop()), dtype=np.float32)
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
                raise ApclabError(f"--gym-env {env_ids[labels[i]]}: episodes end before {2 * length} steps "
                                  f"{MAX_RETRIES} times in a row; use a shorter --length")
        if progress is not None:
            progress(i + 1, n, None)
    box = envs[0].observation_space
    kind = "integer" if np.issubdtype(box.dtype, np.integer) else "real"
    meta = {"generator": "gym", "env_ids": list(env_ids), "seed": seed, "n_actions": n_actions,
            "obs_spec": [{"name": "obs", "kind": kind, "size": obs.shape[2]}], "apclab_version": apclab.__version__}
    for env in envs:
        env.close()
    return Dataset(obs[:, : length + 1], actions[:, :length], labels.astype(np.int64), list(env_ids), meta,
                   obs[:, length + 1 :], actions[:, length:])
