"""The egocentric 3D home: a MiniWorld environment built from a home file (`envs/homes.py`), RGB-D frames.

MiniWorld stands in for Habitat 2.0 (paper Sec. III-D; habitat-sim cannot be installed here).
Rendering is headless through EGL on Mesa: `PYGLET_HEADLESS=true` is set before pyglet is first imported
(`PYOPENGL_PLATFORM=egl` does not work). The Mesa libraries it needs come from Debian: libegl1 libegl-mesa0
libgl1 libgl1-mesa-dri libglu1-mesa (installed by `.ci/run`).

## Description
The agent walks through the rooms of a home; each room has its own size, wall, floor and ceiling textures.
An episode starts at a random place and heading inside the room given by `options={"room": i}` (default: a
room drawn in proportion to area).

## Observation
A dict: `rgb` (S, S, 3) uint8 and `depth` (S, S, 1) float32, metres from the camera plane (the z-distance
of `obs_fb.get_depth_map(0.04, 100.0)`, read after each step). `info` carries `room` (index of the room the
agent stands in), `low_res` ((L, L, 3) uint8: the area-averaged frame that feeds the higher level, paper
Fig. 3; absent when the env is made with `low_res=None`), `pos` (x, z) and `dir` (radians).

## Action
Discrete(3): 0 turn left, 1 turn right (`turn_degrees`, default MiniWorld's 15 degrees), 2 move forward (0.15 m;
blocked by walls).

## Reward
Always 0: the environment exists to generate dynamics, not tasks.

## Termination
Never terminates; truncates after `max_episode_steps`.
"""

from __future__ import annotations

import contextlib
import io
import math
import os
import sys

import numpy as np

from apclab.envs.homes import Home, load_home
from apclab.errors import ApclabError

APT_PACKAGES = ("libegl1", "libegl-mesa0", "libgl1", "libgl1-mesa-dri", "libglu1-mesa")
ACTION_NAMES = ("turn_left", "turn_right", "move_forward")
TURN_DEGREES = 15.0  # MiniWorld's turn step
DOOR_HEIGHT = 2.2
Z_NEAR, Z_FAR = 0.04, 100.0


class RenderError(ApclabError):
    """No headless OpenGL context could be made (EGL / Mesa missing)."""


def _import_miniworld():
    """Import miniworld with pyglet in headless (EGL) mode; explain what is missing if that fails."""
    pyglet = sys.modules.get("pyglet")
    if pyglet is None:
        os.environ["PYGLET_HEADLESS"] = "true"
    elif not pyglet.options.get("headless"):
        if "pyglet.window" in sys.modules:
            raise RenderError("pyglet was imported with a display before apclab.envs.egocentric; import apclab "
                              "first or set PYGLET_HEADLESS=true")
        pyglet.options["headless"] = True
    try:
        with contextlib.redirect_stdout(io.StringIO()):
            import miniworld.miniworld as mw
    except Exception as e:  # an ImportError or a pyglet error naming the missing EGL/GL library
        raise RenderError(f"cannot render headless through EGL ({type(e).__name__}: {e}); install the Mesa "
                          f"libraries: apt-get install -y {' '.join(APT_PACKAGES)}") from None
    return mw


def downsample(img: np.ndarray, size: int) -> np.ndarray:
    """Area average to (size, size): exactly torch's adaptive_avg_pool2d (window i: floor(i*n/size) to
    ceil((i+1)*n/size)). img (..., H, W, C) -> float64 (..., size, size, C)."""
    out = img.astype(np.float64)
    for axis in (-3, -2):
        n = out.shape[axis]
        lo = (np.arange(size) * n) // size
        hi = -((-(np.arange(size) + 1) * n) // size)
        c = np.cumsum(out, axis=axis)
        c = np.concatenate([np.zeros_like(np.take(c, [0], axis=axis)), c], axis=axis)
        out = (np.take(c, hi, axis=axis) - np.take(c, lo, axis=axis)) / (hi - lo).reshape(
            (-1,) + (1,) * (-axis - 1))
    return out


def texture_rgba(img) -> bytes:
    """What MiniWorld's `Texture.load` uploads for a pyglet image: `img.get_image_data().get_data("RGBA",
    img.width * 4)`, the same bytes, computed with numpy.

    pyglet converts the pixels with a regular expression, one match per pixel: about 0.7 s for a 512 x 512
    texture, 10 s for the built-in home's fourteen, paid by every process that makes a home env. A channel the
    image lacks takes its first channel's value (pyglet's rule: alpha = red for an RGB image; the texture is
    stored as RGB, so alpha is dropped anyway); rows top-to-bottom (a negative pitch) are reversed. Images whose
    rows are padded go to pyglet's own conversion."""
    data = img.get_image_data()
    fmt, pitch, w, h = data.format, data.pitch, data.width, data.height
    if abs(pitch) != w * len(fmt):
        return data.get_data("RGBA", w * 4)
    px = np.frombuffer(data.get_data(fmt, pitch), np.uint8).reshape(h, w, len(fmt))
    if pitch < 0:
        px = px[::-1]
    return np.ascontiguousarray(px[..., [fmt.index(c) if c in fmt else 0 for c in "RGBA"]]).tobytes()


def _fast_texture_loads(opengl) -> None:
    """MiniWorld's `Texture.load` (miniworld/opengl.py, the same GL calls in the same order) with the pixels
    converted by `texture_rgba`: a home env is made in under a second instead of about 10."""
    from pyglet import gl, image

    def load(cls, tex_path):
        img = image.load(tex_path)
        tex = img.get_texture()
        gl.glEnable(tex.target)
        gl.glBindTexture(tex.target, tex.id)
        gl.glTexImage2D(gl.GL_TEXTURE_2D, 0, gl.GL_RGB, img.width, img.height, 0, gl.GL_RGBA, gl.GL_UNSIGNED_BYTE,
                        texture_rgba(img))
        gl.glHint(gl.GL_GENERATE_MIPMAP_HINT, gl.GL_NICEST)  # mipmaps, trilinear filtering: as MiniWorld's
        gl.glGenerateMipmap(gl.GL_TEXTURE_2D)
        gl.glTexParameteri(gl.GL_TEXTURE_2D, gl.GL_TEXTURE_MAG_FILTER, gl.GL_LINEAR)
        gl.glTexParameteri(gl.GL_TEXTURE_2D, gl.GL_TEXTURE_MIN_FILTER, gl.GL_LINEAR_MIPMAP_LINEAR)
        gl.glBindTexture(gl.GL_TEXTURE_2D, 0)
        return tex

    opengl.Texture.load = classmethod(load)


def make_env_class():
    """The env class, made on first use so that importing apclab never loads OpenGL."""
    mw = _import_miniworld()
    from gymnasium import spaces
    from miniworld import opengl
    from pyglet import gl

    _fast_texture_loads(opengl)

    class EgoHome(mw.MiniWorldEnv):
        __doc__ = __doc__

        def __init__(self, home: Home, size: int = 64, low_res: int | None = 24, max_episode_steps: int = 1000,
                     turn_degrees: float = TURN_DEGREES):
            self.home, self.size, self.low_res = home, size, low_res
            self.turn_degrees = check_turn(turn_degrees)
            params = mw.DEFAULT_PARAMS.copy()  # MiniWorld's, the turn step ours (its range unread: no randomization)
            params.set("turn_step", self.turn_degrees)
            self._start_room: int | None = None
            self._static: tuple | None = None  # (rooms, wall segments, room probabilities), made once
            self._static_list: int | None = None  # a display list of the env's own holding the static scene
            try:
                with contextlib.redirect_stdout(io.StringIO()):  # MiniWorld prints its MSAA fallback
                    super().__init__(max_episode_steps=max_episode_steps, obs_width=size, obs_height=size,
                                     window_width=size, window_height=size, params=params)
            except RenderError:
                raise
            except Exception as e:  # pyglet's errors when EGL has no device or a GL library is missing
                raise RenderError(f"cannot open a headless OpenGL context ({type(e).__name__}: {e}); install "
                                  f"the Mesa libraries: apt-get install -y {' '.join(APT_PACKAGES)}") from None
            self.action_space = spaces.Discrete(len(ACTION_NAMES))
            self.observation_space = spaces.Dict({
                "rgb": spaces.Box(0, 255, (size, size, 3), np.uint8),
                "depth": spaces.Box(0.0, Z_FAR, (size, size, 1), np.float32),
            })

        def _gen_world(self):
            if self._static is not None:
                # the home is the same every episode: its rooms, their polygons and wall segments as the first
                # reset made them (MiniWorld rebuilds them each reset, ~7 ms; no random draw goes into them
                # without domain randomization, so the episode's draws and frames are the same)
                self.rooms, self.wall_segs, self.room_probs = self._static
            else:
                for r in self.home.rooms:
                    self.add_rect_room(min_x=r.x[0], max_x=r.x[1], min_z=r.z[0], max_z=r.z[1], wall_tex=r.wall,
                                       floor_tex=r.floor, ceil_tex=r.ceiling)
                for d in self.home.doors:
                    span = {"min_z": d.lo, "max_z": d.hi} if d.axis == "x" else {"min_x": d.lo, "max_x": d.hi}
                    self.connect_rooms(self.rooms[d.a], self.rooms[d.b], max_y=DOOR_HEIGHT, **span)
                self._gen_static_data()  # what place_agent would do first, rooms and collision segments
                if self._static_list is not None:  # compiled from other rooms
                    gl.glDeleteLists(self._static_list, 1)
                    self._static_list = None
                if not self.domain_rand:
                    self._static = (self.rooms, self.wall_segs, self.room_probs)
            room = None if self._start_room is None else self.rooms[self._start_room]
            self.place_agent(room=room)

        def _render_static(self):
            """MiniWorld compiles the static scene (lights, rooms) into display list 1 at every reset, ~2.4 ms.
            With the home kept (`_static`), its calls are compiled once into a list of the env's own, the same
            calls in the same order as MiniWorld's `_render_static`, and list 1 (which `_render_world` calls) is
            made to call it: the same commands run at every frame. List 1 is still set at every reset, so that
            another env sharing the GL objects (every pyglet context does) cannot leave its scene in it."""
            if self._static is None or any(e.is_static for e in self.entities):
                return super()._render_static()
            if self._static_list is None:
                self._static_list = gl.glGenLists(1)
                if self._static_list == 1:  # the first list of these GL objects: 1 is MiniWorld's, take another
                    self._static_list = gl.glGenLists(1)
                gl.glNewList(self._static_list, gl.GL_COMPILE)
                gl.glLightfv(gl.GL_LIGHT0, gl.GL_POSITION, (gl.GLfloat * 4)(*self.light_pos + [1]))
                gl.glLightfv(gl.GL_LIGHT0, gl.GL_AMBIENT, (gl.GLfloat * 4)(*self.light_ambient))
                gl.glLightfv(gl.GL_LIGHT0, gl.GL_DIFFUSE, (gl.GLfloat * 4)(*self.light_color))
                gl.glEnable(gl.GL_LIGHTING)
                gl.glEnable(gl.GL_LIGHT0)
                gl.glShadeModel(gl.GL_SMOOTH)
                gl.glEnable(gl.GL_COLOR_MATERIAL)
                gl.glColorMaterial(gl.GL_FRONT_AND_BACK, gl.GL_AMBIENT_AND_DIFFUSE)
                gl.glEnable(gl.GL_TEXTURE_2D)
                for room in self.rooms:
                    room._render()
                gl.glEndList()
            gl.glDeleteLists(1, 1)
            gl.glNewList(1, gl.GL_COMPILE)
            gl.glCallList(self._static_list)
            gl.glEndList()

        def _observe(self, rgb: np.ndarray) -> tuple[dict, dict]:
            depth = self.obs_fb.get_depth_map(Z_NEAR, Z_FAR)  # (S, S, 1) metres, after the render of this step
            pos = self.agent.pos
            info = {"room": self.home.room_at(float(pos[0]), float(pos[2])),
                    "pos": np.array([pos[0], pos[2]], dtype=np.float32), "dir": float(self.agent.dir % (2 * math.pi))}
            if self.low_res is not None:
                info["low_res"] = np.rint(downsample(rgb, self.low_res)).astype(np.uint8)
            return {"rgb": rgb.copy(), "depth": depth.astype(np.float32)}, info

        def reset(self, *, seed: int | None = None, options: dict | None = None):
            room = (options or {}).get("room")
            if room is not None and not 0 <= int(room) < len(self.home.rooms):
                raise ApclabError(f"reset: room {room} out of range (the home has {len(self.home.rooms)})")
            self._start_room = None if room is None else int(room)
            rgb, _ = super().reset(seed=seed)
            return self._observe(rgb)

        def step(self, action):
            if not self.action_space.contains(int(action)):
                raise ApclabError(f"step: action {action!r} is not one of 0..{len(ACTION_NAMES) - 1} "
                                  f"({', '.join(ACTION_NAMES)})")
            rgb, reward, term, trunc, _ = super().step(int(action))
            obs, info = self._observe(rgb)
            return obs, float(reward), term, trunc, info

    return EgoHome


_CLASS = None


def check_turn(turn_degrees: float, name: str = "turn_degrees") -> float:
    """The turn step in degrees, checked: a number in (0, 180] (refused by `name`)."""
    if isinstance(turn_degrees, bool) or not isinstance(turn_degrees, int | float) or \
            not 0 < turn_degrees <= 180:
        raise ApclabError(f"{name}: must be a number of degrees in (0, 180], got {turn_degrees!r}")
    return float(turn_degrees)


def make_home_env(home: Home | str | None = None, size: int = 64, low_res: int | None = 24,
                  max_episode_steps: int = 1000, turn_degrees: float = TURN_DEGREES):
    """The egocentric home env for a Home, a home file path, or None (the built-in home). `low_res`: the side of
    `info["low_res"]`, or None for no such frame (the collection, which stores the full frames only, saves its
    pooling: 0.23 ms a frame). `turn_degrees`: how far a turn action turns (MiniWorld's 15 by default)."""
    global _CLASS
    if not isinstance(home, Home):
        home = load_home(home)
    if _CLASS is None:
        _CLASS = make_env_class()
    return _CLASS(home, size, low_res, max_episode_steps, turn_degrees)


def render_available() -> tuple[bool, str]:
    """(True, "") when a headless frame can be rendered here, else (False, why): for tests to skip by."""
    try:
        env = make_home_env(None, size=16, low_res=8)
        env.reset(seed=0)
        env.close()
    except ApclabError as e:
        return False, str(e)
    return True, ""
