"""The egocentric home (envs/egocentric.py), rendered headless through EGL: frame shapes and ranges, depth that
matches the geometry while walking into a wall, the room label, same seed -> same frames, and the 24x24 frames
equal to torch's area pooling. Skipped, with the reason, where no headless OpenGL context can be made."""

import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from apclab.envs.egocentric import ACTION_NAMES, downsample, make_home_env, render_available, texture_rgba
from apclab.envs.homes import load_home
from apclab.errors import ApclabError

OK, WHY = render_available()
needs_render = pytest.mark.skipif(not OK, reason=f"no headless OpenGL (EGL/Mesa): {WHY}")


@pytest.fixture(scope="module")
def env():
    e = make_home_env(None)
    yield e
    e.close()


@needs_render
def test_frames_have_the_right_shapes_and_ranges(env):
    obs, info = env.reset(seed=0, options={"room": 2})
    assert obs["rgb"].shape == (64, 64, 3) and obs["rgb"].dtype == np.uint8
    assert obs["depth"].shape == (64, 64, 1) and obs["depth"].dtype == np.float32
    assert env.observation_space.contains(obs)
    assert info["low_res"].shape == (24, 24, 3) and info["low_res"].dtype == np.uint8
    assert info["room"] == 2
    assert obs["rgb"].std() > 5  # a textured room, not a blank frame
    # inside a closed room every ray meets a wall, floor or ceiling within the room's diagonal
    r = load_home().rooms[2]
    diag = math.hypot(r.x[1] - r.x[0], r.z[1] - r.z[0], 2.74)
    assert 0.04 < obs["depth"].min() and obs["depth"].max() < diag + 0.1
    for a in range(len(ACTION_NAMES)):
        obs, reward, term, trunc, info = env.step(a)
        assert obs["rgb"].shape == (64, 64, 3) and reward == 0.0 and not term


@needs_render
def test_depth_follows_the_distance_to_the_wall_ahead(env):
    """Facing east in the kitchen at z = 3.5 (beside the door), the wall x = 5 is straight ahead: the centre
    depth is 5 - x at every step; it shrinks by the 0.15 m step until the agent's 0.4 m radius stops it."""
    env.reset(seed=0, options={"room": 0})
    agent = env.unwrapped.agent
    agent.pos = np.array([2.0, 0.0, 3.5])
    agent.dir = 0.0  # facing +x
    depths, xs = [], []
    for _ in range(25):
        obs, _, _, _, info = env.step(2)  # move forward
        depths.append(float(obs["depth"][31:33, 31:33].mean()))
        xs.append(float(info["pos"][0]))
    depths, xs = np.array(depths), np.array(xs)
    np.testing.assert_allclose(depths, 5.0 - xs, atol=0.02)
    moved = np.diff(xs)
    assert np.allclose(moved[:10], 0.15, atol=1e-6)
    assert moved[-5:].max() == 0.0  # blocked
    assert 0.4 <= depths[-1] <= 0.55  # stopped one radius (plus less than a step) from the wall
    assert depths[-1] == depths[-2]


@needs_render
def test_room_label_follows_the_agent_through_a_door(env):
    """The kitchen-living door spans z 1.4..2.6 on x = 5: walking east at z = 2 crosses into the living room."""
    env.reset(seed=0, options={"room": 0})
    agent = env.unwrapped.agent
    agent.pos = np.array([4.0, 0.0, 2.0])
    agent.dir = 0.0
    rooms = [env.step(2)[4]["room"] for _ in range(15)]
    assert rooms[0] == 0 and rooms[-1] == 1
    assert rooms == sorted(rooms)  # once through, it stays in the living room


@needs_render
def test_same_seed_same_frames(env):
    def run(seed: int):
        obs, info = env.reset(seed=seed, options={"room": 1})
        frames = [obs["rgb"]]
        for a in [2, 0, 2, 2, 1, 2]:
            frames.append(env.step(a)[0]["rgb"])
        return np.stack(frames), info["pos"]

    a, pa = run(7)
    b, pb = run(7)
    c, pc = run(8)
    assert np.array_equal(a, b) and np.array_equal(pa, pb)
    assert not np.array_equal(a, c)
    other = make_home_env(None)  # a second OpenGL context renders the same
    try:
        obs, _ = other.reset(seed=7, options={"room": 1})
        assert np.array_equal(obs["rgb"], a[0])
    finally:
        other.close()



def kept_equals_rebuilt(env) -> bool:
    """Episodes of `env` as apclab runs them (the home kept from the first reset, `_static`; the static scene
    compiled once into a display list of the env's own) against MiniWorld's way (the home rebuilt and its
    scene compiled into list 1 at every reset): the same frames, depths, rooms and poses, the start room given
    or drawn by area, walking into walls and through doors."""
    miniworld_env = next(c for c in type(env).__mro__ if c.__name__ == "MiniWorldEnv")

    def episodes(rebuild: bool) -> list[np.ndarray]:
        out = []
        for i in range(12):
            if rebuild:
                env._static = None
            options = {"room": i % len(env.home.rooms)} if i % 2 else None
            obs, info = env.reset(seed=50 + i, options=options)
            for a in [2] * 8 + [0] * 4 + [2] * 8 + [1] * 6 + [2] * 8:
                out += [obs["rgb"], obs["depth"], info["pos"], np.array([info["room"], info["dir"]])]
                obs, *_, info = env.step(a)
        return out + [env.wall_segs, env.room_probs]

    kept = episodes(False)
    assert env._static is not None and env._static_list not in (None, 1)
    env._render_static = lambda: miniworld_env._render_static(env)
    try:
        rebuilt = episodes(True)
    finally:
        del env._render_static
    return all(np.array_equal(k, r) for k, r in zip(kept, rebuilt, strict=True))


@needs_render
def test_the_home_kept_from_the_first_reset_gives_the_frames_of_one_rebuilt_each_reset(env):
    assert kept_equals_rebuilt(env)


@needs_render
def test_the_first_env_of_a_process_keeps_its_scene_apart_from_list_1():
    """In a fresh process no display list exists yet, and the env's own list must not be list 1, which
    MiniWorld's frames call (it was once: every frame came out empty, only in the collection's workers)."""
    code = ("from apclab.envs.egocentric import make_home_env\n"
            "env = make_home_env(None)\n"  # before anything else makes a GL list
            f"import sys; sys.path.insert(0, {str(Path(__file__).parent)!r})\n"
            "from test_egocentric import kept_equals_rebuilt\n"
            "print(kept_equals_rebuilt(env))\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.strip().splitlines()[-1] == "True"


@needs_render
def test_an_env_without_low_res_frames_gives_the_same_episodes(env):
    """`low_res=None` (the collection's workers) leaves out info["low_res"] and nothing else. Each env's episode
    runs whole after its own reset (the envs share GL objects, and a reset sets the scene the next frames use)."""
    def episode(e) -> list:
        obs, info = e.reset(seed=11, options={"room": 3})
        steps = [(obs, info)] + [(o, i) for o, *_, i in (e.step(a) for a in [2, 2, 0, 2, 1])]
        return [(o["rgb"], o["depth"], i) for o, i in steps]

    bare = make_home_env(None, low_res=None)
    try:
        full, lean = episode(env), episode(bare)
    finally:
        bare.close()
    for (rgb1, depth1, i1), (rgb2, depth2, i2) in zip(full, lean, strict=True):
        assert np.array_equal(rgb1, rgb2) and np.array_equal(depth1, depth2)
        assert "low_res" not in i2 and set(i1) == set(i2) | {"low_res"}
        assert i1["room"] == i2["room"] and np.array_equal(i1["pos"], i2["pos"]) and i1["dir"] == i2["dir"]


@needs_render
def test_bad_actions_and_rooms_are_refused(env):
    with pytest.raises(ApclabError, match="action 3 is not one of 0..2"):
        env.step(3)
    with pytest.raises(ApclabError, match="room 9 out of range"):
        env.reset(seed=0, options={"room": 9})


def test_low_res_equals_area_pooling():
    rng = np.random.default_rng(0)
    img = rng.integers(0, 256, size=(3, 64, 64, 3)).astype(np.float64)
    ours = downsample(img, 24)
    ref = torch.nn.functional.adaptive_avg_pool2d(torch.tensor(img).permute(0, 3, 1, 2), 24).permute(0, 2, 3, 1)
    np.testing.assert_allclose(ours, ref.numpy(), rtol=0, atol=1e-9)
    # closed form: a 2x2 block average when the size divides
    np.testing.assert_allclose(downsample(img, 32), img.reshape(3, 32, 2, 32, 2, 3).mean((2, 4)), atol=1e-9)


@needs_render
def test_textures_are_converted_to_the_bytes_pyglet_gives(env):
    """`texture_rgba` (numpy) against pyglet's own per-pixel conversion, which MiniWorld's Texture.load calls:
    every source format and row order a decoder gives (a missing channel filled from the first one, as pyglet
    does), padded rows through pyglet itself, and a texture of the package."""
    import miniworld
    from pyglet import image

    rng = np.random.default_rng(0)
    w, h = 7, 5
    for fmt in ("RGB", "RGBA", "BGR", "BGRA", "L", "LA"):
        for sign in (1, -1):
            for pad in (0, 3):
                pitch = sign * (w * len(fmt) + pad)
                img = image.ImageData(w, h, fmt, rng.integers(0, 256, h * abs(pitch), dtype=np.uint8).tobytes(),
                                      pitch)
                want = image.ImageData(w, h, fmt, img.get_data(fmt, pitch), pitch).get_data("RGBA", w * 4)
                assert texture_rgba(img) == want, (fmt, pitch)
    path = Path(miniworld.__file__).parent / "textures" / "cardboard_4.png"  # 256 x 256 RGB, rows top-down
    assert texture_rgba(image.load(str(path))) == image.load(str(path)).get_image_data().get_data("RGBA", 256 * 4)
