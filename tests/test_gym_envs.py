"""Gymnasium envs of the user's own package as context sources, run the way the README shows."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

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


def test_minigrid_views_are_one_hot_by_category_and_decode_to_the_raw_codes():
    from apclab import collect
    from apclab.analysis import state_matches

    ids = ["MiniGrid-Empty-8x8-v0", "MiniGrid-DoorKey-8x8-v0"]
    hot = collect.gym(ids, episodes=12, length=4, seed=3)
    raw = collect.gym(ids, episodes=12, length=4, seed=3, encoding="raw")
    assert hot.obs.shape == (12, 5, 980) and hot.obs.dtype == np.uint8 and raw.obs.shape == (12, 5, 147)
    assert hot.meta["encoding"] == "onehot" and len(hot.spec) == 147
    cells = hot.obs.reshape(12, 5, 49, 20).astype(int)
    parts = np.split(cells, [11, 17], axis=-1)  # object, colour, state
    assert all((p.sum(-1) == 1).all() for p in parts)  # one category of each kind in every cell
    codes = np.stack([p.argmax(-1) for p in parts], -1).reshape(12, 5, 147)
    np.testing.assert_array_equal(codes, raw.obs)  # the same walks: one-hot is the raw codes, re-encoded
    # evaluation reads a view as right only when every category of every cell is
    true = torch.as_tensor(hot.obs[:, 1:], dtype=torch.float32)
    pred = true.clone()
    assert state_matches(pred, true, hot.spec).all()
    wrong = 11 + (int(true[0, 0, 11:17].argmax()) + 1) % 6
    pred[0, 0, wrong] = 2.0  # another colour outvotes cell 0's true one
    assert not state_matches(pred, true, hot.spec)[0, 0] and state_matches(pred, true, hot.spec)[0, 1]


def test_an_unknown_gym_encoding_is_refused():
    from apclab.envs.gym_adapter import make
    from apclab.errors import ApclabError

    with pytest.raises(ApclabError, match="gym encoding 'bits': must be one of onehot, raw"):
        make("MiniGrid-Empty-8x8-v0", "bits")


def test_miniworld_envs_are_collected_as_image_contexts_into_a_frames_dataset(tmp_path):
    from apclab import collect
    from apclab.vision.frames import frames_hash, open_frames

    ids = ["MiniWorld-OneRoom-v0", "MiniWorld-Hallway-v0"]
    r = collect.gym_frames(ids, episodes=5, tau=3, out=tmp_path / "a.frames", seed=1, chunk_size=2)
    ds = open_frames(tmp_path / "a.frames")  # verifies every chunk against its hash
    assert (ds.n_episodes, ds.tau, ds.size, ds.n_actions, ds.label_names) == (5, 3, 64, 3, ids)
    b = ds.read(np.arange(5), ("rgb", "depth", "rooms", "actions"))
    assert b["rgb"].shape == (5, 4, 64, 64, 3) and (b["rooms"] == (np.arange(5) % 2)[:, None]).all()
    assert b["depth"].min() > 0 and len({frame.tobytes() for frame in b["rgb"][:, 0]}) == 5  # own starts
    assert r.frames == 20
    again = collect.gym_frames(ids, episodes=5, tau=3, out=tmp_path / "b.frames", seed=1, chunk_size=2)
    assert frames_hash(again.path) == frames_hash(r.path)  # the same seed, the same frames


def test_collect_refuses_miniworld_and_array_envs_together(tmp_path):
    out = subprocess.run([sys.executable, "-m", "apclab", "collect", "--gym-env", "MiniWorld-OneRoom-v0",
                          "--gym-env", "MiniGrid-Empty-8x8-v0", "--episodes", "2", "--length", "3",
                          "--out", str(tmp_path / "x")],
                         capture_output=True, text=True)
    assert out.returncode == 2 and "Traceback" not in out.stderr
    assert "--gym-env MiniGrid-Empty-8x8-v0 with MiniWorld envs" in out.stderr
    assert not (tmp_path / "x").exists()
