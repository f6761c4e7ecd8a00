"""Gymnasium envs of the user's own package as context sources, run the way the README shows."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from apclab import data

ENVS = '''
import gymnasium as gym
import numpy as np


class Kitchen(gym.Env):
    observation_space = gym.spaces.Box(0.0, 1.0, (3,), dtype=np.float32)
    action_space = gym.spaces.Discrete(2)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return np.zeros(3, dtype=np.float32), {}

    def step(self, action):
        return np.full(3, action, dtype=np.float32), 0.0, False, False, {}


gym.register(id="Kitchen-v0", entry_point=Kitchen)
'''


def test_an_env_of_a_package_in_the_current_directory_is_found_by_the_console_script(tmp_path):
    """`apclab collect --gym-env mypkg.envs:Kitchen-v0` from the directory that holds `mypkg`, with no PYTHONPATH:
    the console script does not put the current directory on sys.path as `python -m` does; apclab does."""
    script = Path(sys.executable).parent / "apclab"
    if not script.is_file():
        pytest.skip("no apclab console script beside this Python")
    (tmp_path / "mypkg").mkdir()
    (tmp_path / "mypkg" / "__init__.py").write_text("")
    (tmp_path / "mypkg" / "envs.py").write_text(ENVS)
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    proc = subprocess.run([str(script), "collect", "--gym-env", "mypkg.envs:Kitchen-v0", "--episodes", "4",
                           "--length", "3", "--out", "d.npz"], cwd=tmp_path, env=env, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    ds = data.load(tmp_path / "d.npz")
    assert ds.n_episodes == 4 and ds.label_names == ["mypkg.envs:Kitchen-v0"]
