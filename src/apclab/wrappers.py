"""Gymnasium wrappers that put a trained APC model inside an environment loop.

`S2Observation` runs the model's online inference (eq. 1-2, `inference.OnlineInference`) on every transition
the agent makes and appends the current abstract state `s2` to the observation, so that any RL library sees the
context (which room am I in?) that the raw observation does not show. `s2` goes back to the prior 0 at every
`reset`. Each copy of the wrapped env holds its own inference state, so it works inside `gymnasium.vector`.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from apclab.config import InferenceConfig
from apclab.errors import ApclabError
from apclab.inference import OnlineInference
from apclab.models.apc import APC


class S2Observation(gym.Wrapper):
    """Append the APC model's online `s2` to each observation.

    ## Observation
    `flatten=True` (default): Box of the env's observation followed by `s2` (d values, unbounded), float32.
    `flatten=False`: Dict with `obs` (the env's observation) and `s2`.

    The env's observation must be what the model was trained on: a Box of `model.obs_dim` values (for apclab's
    gridworlds, `apclab/GridRoom-v0` and `apclab/GridWorld-v0` with the run's observation mode), and its action
    space Discrete with at most `model.n_actions` actions.
    """

    def __init__(self, env: gym.Env, model: APC, cfg: InferenceConfig, flatten: bool = True):
        super().__init__(env)
        space, actions = env.observation_space, env.action_space
        if not isinstance(space, gym.spaces.Box) or space.shape != (model.obs_dim,):
            raise ApclabError(f"S2Observation: the env's observation space {space} is not a Box of the model's "
                              f"{model.obs_dim} values")
        if not isinstance(actions, gym.spaces.Discrete) or actions.n > model.n_actions:
            raise ApclabError(f"S2Observation: the env's action space {actions} is not Discrete with at most the "
                              f"model's {model.n_actions} actions")
        self.model, self.flatten = model, flatten
        self.online = OnlineInference(model, cfg)
        d = model.cfg.d
        s2_space = gym.spaces.Box(-np.inf, np.inf, (d,), dtype=np.float32)
        if flatten:
            low = np.concatenate([space.low.astype(np.float32), s2_space.low])
            high = np.concatenate([space.high.astype(np.float32), s2_space.high])
            self.observation_space = gym.spaces.Box(low, high, dtype=np.float32)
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

    def _with_s2(self, obs: np.ndarray) -> Any:
        if self.flatten:
            return np.concatenate([np.asarray(obs, dtype=np.float32), self.s2])
        return {"obs": obs, "s2": self.s2}

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        obs, info = self.env.reset(seed=seed, options=options)
        self.online.reset()
        self._last = np.asarray(obs)
        return self._with_s2(obs), info

    def step(self, action):
        obs, reward, terminated, truncated, info = self.env.step(action)
        if self._last is None:
            raise gym.error.ResetNeeded("S2Observation: call reset before step")
        self.online.observe(self._last, int(action), obs)
        self._last = np.asarray(obs)
        return self._with_s2(obs), reward, terminated, truncated, info
