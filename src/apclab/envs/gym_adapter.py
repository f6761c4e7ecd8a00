"""Any Gymnasium env as a context source: each env id is one context label.

The env needs a Discrete action space and an array observation (a Box). Observations are flattened; all env
ids of one dataset must agree on observation size and number of actions.

MiniGrid envs (`MiniGrid-*`) are seen through the agent's egocentric 7x7 view (`ImgObsWrapper`). Each cell of
it is three categories (object, colour, state), which the `onehot` encoding (the default) gives as MiniGrid's
own `OneHotPartialObsWrapper` does: 11 + 6 + 3 = 20 values a cell, 980 a view, described to evaluation as
three one-hot segments per cell (a prediction is right where each segment's argmax is). `raw` keeps the 147
integer codes (regressed as numbers, which is what made APC predict worse than copying the last view).

    env = make("MiniGrid-FourRooms-v0")            # the flat Box collection used; S2Observation takes it as is
"""

from __future__ import annotations

import contextlib
import io
import os
import sys

import gymnasium as gym
import numpy as np

from apclab.errors import ApclabError

ENCODINGS = ("onehot", "raw")
MINIGRID_PARTS = (("object", 11), ("colour", 6), ("state", 3))  # minigrid.core.constants' category sizes


def is_minigrid(env_id: str) -> bool:
    return env_id.startswith("MiniGrid-")


def is_miniworld(env_id: str) -> bool:
    return env_id.startswith("MiniWorld-")


def make_miniworld(env_id: str, size: int = 64) -> gym.Env:
    """A MiniWorld env rendering headless (EGL) at size x size, as an image context (collect.gym_frames)."""
    from apclab.envs.egocentric import _import_miniworld

    _import_miniworld()
    import miniworld  # noqa: F401  (registers the MiniWorld ids)

    try:
        with contextlib.redirect_stdout(io.StringIO()):  # MiniWorld prints its anti-aliasing fallback
            return gym.make(env_id, obs_width=size, obs_height=size)
    except gym.error.Error as e:
        raise ApclabError(f"gym env {env_id}: {e}") from None


def make(env_id: str, encoding: str = "onehot") -> gym.Env:
    """The env as collection sees it: a flat Box observation (MiniGrid: its view, encoded by `encoding`)."""
    if encoding not in ENCODINGS:
        raise ApclabError(f"gym encoding {encoding!r}: must be one of {', '.join(ENCODINGS)}")
    if is_minigrid(env_id):
        import minigrid  # noqa: F401  (registers the MiniGrid ids)
        from minigrid.wrappers import ImgObsWrapper, OneHotPartialObsWrapper

        try:
            env = gym.make(env_id)
        except gym.error.Error as e:
            raise ApclabError(f"gym env {env_id}: {e}") from None
        if encoding == "onehot":
            env = OneHotPartialObsWrapper(env)
        return gym.wrappers.FlattenObservation(ImgObsWrapper(env))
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


def obs_spec(env_ids: list[str], env: gym.Env, encoding: str = "onehot") -> list[dict]:
    """How evaluation reads the observation (analysis.state_matches): for one-hot MiniGrid views three one-hot
    segments per cell; otherwise one segment, `integer` for an integer Box and `real` for a float one."""
    size = int(np.prod(env.observation_space.shape))
    if encoding == "onehot" and all(is_minigrid(e) for e in env_ids):
        per_cell = sum(n for _, n in MINIGRID_PARTS)
        return [{"name": f"cell{c}.{name}", "kind": "onehot", "size": n}
                for c in range(size // per_cell) for name, n in MINIGRID_PARTS]
    kind = "integer" if np.issubdtype(env.observation_space.dtype, np.integer) else "real"
    return [{"name": "obs", "kind": kind, "size": size}]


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
