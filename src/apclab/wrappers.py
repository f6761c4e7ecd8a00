"""Gymnasium wrappers that put a trained APC model inside an environment loop.

`S2Observation` runs the model's online inference (eq. 1-2, `inference.OnlineInference`) on every transition
the agent makes and appends the current abstract state `s2` to the observation, so that any RL library sees the
context (which room am I in?) that the raw observation does not show. `s2` goes back to the prior 0 at every
`reset`. Each copy of the wrapped env holds its own inference state, so it works inside `gymnasium.vector`.

`S2VecObservation` does the same for a Stable-Baselines3 `VecEnv` of N envs with one batched inference step for
all N per step (`OnlineInference(agents=N)`): the same s2 as N copies of `S2Observation`, at about the cost of
one.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

import gymnasium as gym
import numpy as np

from apclab.config import InferenceConfig
from apclab.errors import ApclabError
from apclab.inference import OnlineInference
from apclab.models.apc import APC

if TYPE_CHECKING:
    from stable_baselines3.common.vec_env import VecEnv


class S2Observation(gym.Wrapper, gym.utils.RecordConstructorArgs):
    """Append the APC model's online `s2` to each observation.

    ## Observation
    `flatten=True` (default): Box of the env's observation followed by `s2` (d values, unbounded), float32.
    `flatten=False`: Dict with `obs` (the env's observation) and `s2`.

    The env's observation must be what the model was trained on: a Box of `model.obs_dim` values (for apclab's
    gridworlds, `apclab/GridRoom-v0` and `apclab/GridWorld-v0` with the run's observation mode), and its action
    space Discrete with at most `model.n_actions` actions.
    """

    def __init__(self, env: gym.Env, model: APC, cfg: InferenceConfig, flatten: bool = True):
        """Wrap `env` with `model`'s online inference under `cfg` (e.g. the run's `cfg.inference`); `flatten`
        picks the Box (True) or the Dict observation."""
        # recorded in the env's spec, so that Gymnasium can make the wrapped env again (check_env on gym.make's)
        gym.utils.RecordConstructorArgs.__init__(self, model=model, cfg=cfg, flatten=flatten)
        gym.Wrapper.__init__(self, env)
        space = env.observation_space
        _check_spaces("S2Observation", space, env.action_space, model)
        self.model, self.flatten = model, flatten
        self.online = OnlineInference(model, cfg)
        d = model.cfg.d
        s2_space = gym.spaces.Box(-np.inf, np.inf, (d,), dtype=np.float32)
        if flatten:
            self.observation_space = _with_s2_space(space, d)
        else:
            self.observation_space = gym.spaces.Dict({"obs": space, "s2": s2_space})
        self._last: np.ndarray | None = None

    @classmethod
    def from_run(cls, env: gym.Env, run_dir: str | Path, flatten: bool = True) -> S2Observation:
        """The wrapper with the model and inference config of a run directory's newest valid checkpoint."""
        from apclab.training import load_run

        model, cfg, _ = load_run(run_dir)
        return cls(env, model, cfg.inference, flatten)

    @property
    def s2(self) -> np.ndarray:
        return self.online.s2.astype(np.float32)

    def _with_s2(self, obs: np.ndarray, s2: np.ndarray) -> Any:
        if self.flatten:
            return np.concatenate((obs, s2), dtype=np.float32)
        return {"obs": obs, "s2": s2.astype(np.float32)}

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[Any, dict[str, Any]]:
        obs, info = self.env.reset(seed=seed, options=options)
        self.online.reset()
        self._last = np.asarray(obs)
        return self._with_s2(obs, self.online.s2), info

    def step(self, action: int) -> tuple[Any, float, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self.env.step(action)
        if self._last is None:
            raise gym.error.ResetNeeded("S2Observation: call reset before step")
        s2 = self.online.observe(self._last, int(action), obs)
        self._last = np.asarray(obs)
        return self._with_s2(obs, s2), reward, terminated, truncated, info


def _check_spaces(who: str, space: gym.Space, actions: gym.Space, model: APC) -> None:
    if not isinstance(space, gym.spaces.Box) or space.shape != (model.obs_dim,):
        raise ApclabError(f"{who}: the env's observation space {space} is not a Box of the model's "
                          f"{model.obs_dim} values")
    if not isinstance(actions, gym.spaces.Discrete) or actions.n > model.n_actions:
        raise ApclabError(f"{who}: the env's action space {actions} is not Discrete with at most the "
                          f"model's {model.n_actions} actions")


def _with_s2_space(space: gym.spaces.Box, d: int) -> gym.spaces.Box:
    low = np.concatenate([space.low.astype(np.float32), np.full(d, -np.inf, dtype=np.float32)])
    high = np.concatenate([space.high.astype(np.float32), np.full(d, np.inf, dtype=np.float32)])
    return gym.spaces.Box(low, high, dtype=np.float32)


def _vec_env_wrapper():
    from stable_baselines3.common.vec_env import VecEnvWrapper

    return VecEnvWrapper


class S2VecObservation(_vec_env_wrapper()):
    """Append the APC model's online `s2` to each observation of a Stable-Baselines3 `VecEnv`, one batched
    inference step for all its envs per step.

    The observation is the Box of `S2Observation(flatten=True)`: the env's observation followed by `s2`. When
    an env's episode ends, the VecEnv's automatic reset starts it again at the prior `s2` = 0, and
    `infos[i]["terminal_observation"]` carries the last observation with the `s2` it ended on. Needs
    `inference.window = "current"` (the envs' episodes restart at different steps).

    >>> venv = S2VecObservation(DummyVecEnv([make_env] * 8), model, cfg.inference)
    """

    def __init__(self, venv: VecEnv, model: APC, cfg: InferenceConfig):
        """Wrap the SB3 `venv` with `model`'s online inference under `cfg` (window `current`)."""
        _check_spaces("S2VecObservation", venv.observation_space, venv.action_space, model)
        if cfg.window != "current" or cfg.final_steps:
            raise ApclabError(f"S2VecObservation: needs inference.window = 'current' and no final_steps (got "
                              f"{cfg.window!r}, {cfg.final_steps}): its envs restart at different steps; wrap "
                              f"each env in S2Observation instead")
        super().__init__(venv, observation_space=_with_s2_space(venv.observation_space, model.cfg.d))
        self.model = model
        self.online = OnlineInference(model, cfg, agents=venv.num_envs)
        self._last: np.ndarray | None = None
        self._actions: np.ndarray | None = None

    def reset(self) -> np.ndarray:
        obs = self.venv.reset()
        self.online.reset()
        self._last = np.asarray(obs, dtype=np.float32)
        return np.concatenate([self._last, self.online.s2], axis=1)

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = np.asarray(actions)
        self.venv.step_async(actions)

    def step_wait(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[dict[str, Any]]]:
        if self._last is None:
            raise gym.error.ResetNeeded("S2VecObservation: call reset before step")
        obs, rewards, dones, infos = self.venv.step_wait()
        obs = np.asarray(obs, dtype=np.float32)
        ended = np.flatnonzero(dones)
        reached = obs.copy()  # the observation each transition reached: the terminal one where an episode ended
        for i in ended:
            reached[i] = infos[i]["terminal_observation"]
        s2 = self.online.observe(self._last, self._actions, reached)
        for i in ended:
            infos[i]["terminal_observation"] = np.concatenate([reached[i], s2[i]])
        self.online.reset(ended)
        self._last = obs
        return np.concatenate([obs, self.online.s2], axis=1), rewards, dones, infos
