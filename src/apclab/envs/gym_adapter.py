"""Any Gymnasium env as a context source: each env id is one context label.

The env needs a Discrete action space and an array observation (a Box). MiniGrid envs (`MiniGrid-*`) are
wrapped in `ImgObsWrapper`, so the observation is the agent's egocentric 7x7x3 view. Observations are
flattened; all env ids of one dataset must agree on observation size and number of actions.
"""

from __future__ import annotations

import contextlib
import os
import sys

import gymnasium as gym
import numpy as np

from apclab.errors import ApclabError


def make(env_id: str) -> gym.Env:
    if env_id.startswith("MiniGrid-"):
        import minigrid  # noqa: F401  (registers the MiniGrid ids)
        from minigrid.wrappers import ImgObsWrapper

        try:
            return ImgObsWrapper(gym.make(env_id))
        except gym.error.Error as e:
            raise ApclabError(f"gym env {env_id}: {e}") from None
    try:
        with _cwd_importable(env_id):
            env = gym.make(env_id)
    except gym.error.Error as e:
        raise ApclabError(f"gym env {env_id}: {e}") from None
    except ModuleNotFoundError as e:  # `module:EnvId`, where the module does not import
        module = env_id.partition(":")[0]
        raise ApclabError(f"gym env {env_id}: cannot import module {module!r} ({e}); install it, or run from the "
                          f"directory that holds it (or add that directory to PYTHONPATH)") from None
    return env


@contextlib.contextmanager
def _cwd_importable(env_id: str):
    """`module:EnvId` imports `module` as `python -m` would, from the current directory too: a console script
    (`apclab`) does not put it on sys.path, so a package beside the user would not import without PYTHONPATH."""
    cwd = os.getcwd()
    add = ":" in env_id and cwd not in sys.path and "" not in sys.path
    if add:
        sys.path.insert(0, cwd)
    try:
        yield
    finally:
        if add and cwd in sys.path:
            sys.path.remove(cwd)


def check_envs(env_ids: list[str], envs: list[gym.Env]) -> tuple[int, int]:
    """(observation size, number of actions) that the envs of one dataset share; each env must have a Discrete
    action space and a Box observation, and each id may be given once (it names one context)."""
    twice = sorted({e for e in env_ids if env_ids.count(e) > 1})
    if twice:
        raise ApclabError(f"gym env {twice[0]}: given twice; each env id is one context, give it once")
    for env_id, env in zip(env_ids, envs, strict=True):
        if not isinstance(env.action_space, gym.spaces.Discrete):
            raise ApclabError(f"gym env {env_id}: action space {env.action_space} is not Discrete")
        space = env.observation_space
        if not isinstance(space, gym.spaces.Box):
            how = {gym.spaces.Discrete: "a one-hot Box", gym.spaces.MultiDiscrete: "one-hot Boxes side by side",
                   gym.spaces.MultiBinary: "a Box of 0/1"}.get(type(space), "one flat Box")
            raise ApclabError(f"gym env {env_id}: observation space {space} is not an array (Box); register the env "
                              f"wrapped in gymnasium.wrappers.FlattenObservation ({how}) and collect from that id")
    shapes = {int(np.prod(env.observation_space.shape)) for env in envs}
    n_act = {int(env.action_space.n) for env in envs}
    if len(shapes) > 1 or len(n_act) > 1:
        raise ApclabError(f"gym envs {', '.join(env_ids)}: disagree on observation size {sorted(shapes)} or "
                          f"number of actions {sorted(n_act)}; one dataset needs one of each")
    return shapes.pop(), n_act.pop()
