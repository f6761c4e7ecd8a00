"""apclab.wrappers.S2Observation: the online s2 of a trained model appended to a Gymnasium env's observation."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from apclab.envs.gridworld import Layout, make_room_env
from apclab.errors import ApclabError
from apclab.inference import OnlineInference
from apclab.training import load_run
from apclab.wrappers import S2Observation


@pytest.fixture(scope="module")
def model_cfg(tiny_run):
    model, cfg, _ = load_run(tiny_run.run)
    return model, cfg


def _env(**kw):
    return make_room_env(room="kitchen", **kw)


def test_s2_is_the_online_inference_of_the_walk(model_cfg):
    model, cfg = model_cfg
    env = S2Observation(_env(), model, cfg.inference)
    obs, _ = env.reset(seed=3)
    d = model.cfg.d
    assert obs.shape == (25 + d,) and np.all(obs[25:] == 0)  # the prior at reset
    online = OnlineInference(model, cfg.inference)  # the same walk, by hand
    last = obs[:25]
    rng = np.random.default_rng(0)
    for _ in range(6):
        a = int(rng.integers(4))
        obs, *_ = env.step(a)
        expected = online.observe(last, a, obs[:25])
        np.testing.assert_allclose(obs[25:], expected, rtol=0, atol=1e-6)
        last = obs[:25]
    assert np.abs(obs[25:]).sum() > 0  # s2 moved away from the prior
    obs, _ = env.reset(seed=4)
    assert np.all(obs[25:] == 0)  # and back at reset


def test_the_wrapped_env_passes_check_env_flat_and_dict(model_cfg):
    model, cfg = model_cfg
    check_env(S2Observation(_env(), model, cfg.inference), skip_render_check=True)
    env = S2Observation(_env(), model, cfg.inference, flatten=False)
    check_env(env, skip_render_check=True)
    obs, _ = env.reset(seed=0)
    assert set(obs) == {"obs", "s2"} and obs["s2"].shape == (model.cfg.d,)
    # the env as apclab registers it: its spec records the wrapper, so Gymnasium can make it again
    made = S2Observation(gym.make("apclab/GridRoom-v0", room="kitchen"), model, cfg.inference)
    check_env(made, skip_render_check=True)
    assert made.spec.additional_wrappers[-1].name == "S2Observation"


def test_in_a_vector_env_each_copy_infers_its_own_s2(model_cfg):
    model, cfg = model_cfg
    envs = gym.vector.SyncVectorEnv([lambda: S2Observation(_env(), model, cfg.inference) for _ in range(3)])
    obs, _ = envs.reset(seed=[0, 1, 2])
    single = [S2Observation(_env(), model, cfg.inference) for _ in range(3)]
    alone = [e.reset(seed=s)[0] for e, s in zip(single, (0, 1, 2), strict=True)]
    actions = np.array([0, 3, 1])
    for _ in range(4):
        obs, *_ = envs.step(actions)
        alone = [e.step(int(a))[0] for e, a in zip(single, actions, strict=True)]
    np.testing.assert_allclose(obs, np.stack(alone), atol=1e-6)
    assert not np.allclose(obs[0, 25:], obs[1, 25:])  # different walks, different s2


def test_an_env_of_another_shape_is_refused(model_cfg):
    model, cfg = model_cfg
    with pytest.raises(ApclabError, match=r"^S2Observation: the env's observation space Box.* not a Box of the "
                                          r"model's 25 values"):
        S2Observation(_env(obs="patch"), model, cfg.inference)


def test_from_run(tiny_run):
    env = S2Observation.from_run(_env(), tiny_run.run)
    assert env.reset(seed=0)[0].shape == (25 + env.model.cfg.d,)
    assert isinstance(env.unwrapped.layout, Layout)


def test_the_sb3_vec_wrapper_equals_one_wrapper_per_env_across_episode_ends(model_cfg):
    """S2VecObservation (one batched inference for all envs) against S2Observation in each env of a DummyVecEnv:
    the same observations, rewards, ends and terminal observations over episodes that end at different steps."""
    from dataclasses import replace

    from stable_baselines3.common.vec_env import DummyVecEnv

    from apclab.wrappers import S2VecObservation

    model, cfg = model_cfg
    inf = replace(cfg.inference, window="current")
    batched = S2VecObservation(DummyVecEnv([lambda: _env(max_steps=5)] * 3), model, inf)
    each = DummyVecEnv([lambda: S2Observation(_env(max_steps=5), model, inf)] * 3)
    batched.seed(4)
    each.seed(4)
    np.testing.assert_allclose(batched.reset(), each.reset(), atol=1e-6)
    rng, ends = np.random.default_rng(0), 0
    for _ in range(17):
        actions = rng.integers(0, 4, size=3)
        a, b = batched.step(actions), each.step(actions)
        np.testing.assert_allclose(a[0], b[0], atol=1e-5)
        assert (a[1] == b[1]).all() and (a[2] == b[2]).all()
        for i in np.flatnonzero(a[2]):
            ends += 1
            np.testing.assert_allclose(a[3][i]["terminal_observation"], b[3][i]["terminal_observation"], atol=1e-5)
    assert ends == 9  # every env ended three episodes (max_steps 5): restarts while the others go on


def test_the_sb3_vec_wrapper_refuses_the_seen_window(model_cfg):
    from dataclasses import replace

    from stable_baselines3.common.vec_env import DummyVecEnv

    from apclab.wrappers import S2VecObservation

    model, cfg = model_cfg
    with pytest.raises(ApclabError, match=r"^S2VecObservation: needs inference.window = 'current'"):
        S2VecObservation(DummyVecEnv([_env]), model, replace(cfg.inference, window="seen"))


def test_a_minigrid_env_as_collection_makes_it_is_wrapped_as_is():
    from apclab.config import preset
    from apclab.envs.gym_adapter import make
    from apclab.models.apc import APC

    cfg = preset("debug")
    model = APC(cfg.model, 980, 7).eval()  # the one-hot view's size and MiniGrid's actions
    env = S2Observation(make("MiniGrid-Empty-8x8-v0"), model, cfg.inference)
    # (gymnasium's check_env cannot recreate MiniGrid's OneHotPartialObsWrapper from its spec: checked by hand)
    obs, _ = env.reset(seed=0)
    assert env.observation_space.contains(obs) and obs.shape == (980 + cfg.model.d,)
    assert set(np.unique(obs[:980])) == {0.0, 1.0} and np.all(obs[980:] == 0)
    online, last = OnlineInference(model, cfg.inference), obs[:980]
    for a in (2, 1, 2):  # forward, turn right, forward
        obs, *_ = env.step(a)
        assert env.observation_space.contains(obs)
        np.testing.assert_allclose(obs[980:], online.observe(last, a, obs[:980]), rtol=0, atol=1e-6)
        last = obs[:980]
    assert np.abs(obs[980:]).sum() > 0
