"""Gridworld dynamics and observations (src/apclab/envs/gridworld.py), and the Gymnasium envs."""

from __future__ import annotations

import warnings

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import apclab  # noqa: F401  (registers apclab/GridRoom-v0 and apclab/GridWorld-v0)
from apclab.envs.gridworld import (
    MOVES,
    GridEnv,
    Layout,
    make_room_env,
    obs_size,
    obs_spec,
    observe,
    random_walks,
)
from apclab.envs.layouts import load_rooms, load_world, parse_rooms, parse_world
from apclab.errors import ApclabError

UP, DOWN, LEFT, RIGHT = 0, 1, 2, 3

RING = parse_rooms("[ring]\n...\n.#.\n...\n")["ring"]
ROOMS = parse_rooms("[a]\n...\n...\n...\n[b]\n..#\n...\n#..\n")


def step1(layout: Layout, slot: int, pos: tuple[int, int], action: int) -> tuple[int, tuple[int, int]]:
    s, p = layout.step(np.array([slot]), np.array([pos]), np.array([action]))
    return int(s[0]), (int(p[0, 0]), int(p[0, 1]))


def test_moves_table():
    np.testing.assert_array_equal(MOVES, [[-1, 0], [1, 0], [0, -1], [0, 1]])


# --- hand-worked steps in one room ----------------------------------------------------------------------------


def test_single_room_steps():
    layout = Layout.from_rooms([RING])
    assert step1(layout, 0, (0, 1), DOWN) == (0, (0, 1))  # into the centre wall
    assert step1(layout, 0, (0, 0), UP) == (0, (0, 0))  # off the top edge
    assert step1(layout, 0, (0, 0), LEFT) == (0, (0, 0))  # off the left edge
    assert step1(layout, 0, (0, 0), RIGHT) == (0, (0, 1))
    assert step1(layout, 0, (0, 0), DOWN) == (0, (1, 0))
    assert step1(layout, 0, (1, 0), RIGHT) == (0, (1, 0))  # wall
    assert step1(layout, 0, (2, 2), DOWN) == (0, (2, 2))
    assert step1(layout, 0, (2, 2), RIGHT) == (0, (2, 2))
    assert step1(layout, 0, (2, 2), UP) == (0, (1, 2))
    # the middle cells of edges are doors only when a neighbour exists: alone, they are edges
    assert step1(layout, 0, (1, 2), RIGHT) == (0, (1, 2))
    assert step1(layout, 0, (0, 1), UP) == (0, (0, 1))


def test_batched_step_matches_single_steps():
    layout = Layout.from_rooms([RING])
    pos = np.array([[0, 1], [0, 0], [0, 0], [2, 1]])
    act = np.array([DOWN, UP, RIGHT, LEFT])
    slot, new = layout.step(np.zeros(4, dtype=np.int64), pos, act)
    np.testing.assert_array_equal(slot, [0, 0, 0, 0])
    np.testing.assert_array_equal(new, [[0, 1], [0, 0], [0, 1], [2, 0]])


def test_rooms_collection_has_no_doors():
    layout = Layout.from_rooms(list(ROOMS.values()))
    assert layout.n_slots == 2
    assert layout.room_names == ("a", "b")
    np.testing.assert_array_equal(layout.neighbour, -np.ones((2, 4)))
    assert step1(layout, 0, (1, 2), RIGHT) == (0, (1, 2))
    assert step1(layout, 1, (1, 0), LEFT) == (1, (1, 0))
    assert step1(layout, 1, (0, 1), RIGHT) == (1, (0, 1))  # b has a wall at (0, 2)


def test_rooms_of_different_sizes_refused():
    rooms = parse_rooms("[a]\n..\n[b]\n...\n")
    with pytest.raises(ApclabError, match="one size"):
        Layout.from_rooms(list(rooms.values()))


# --- doors between rooms of a world ---------------------------------------------------------------------------


def test_world_side_by_side_door_in_middle_row():
    layout = Layout.from_world(parse_world("a b\n", ROOMS))
    assert layout.n_slots == 2
    np.testing.assert_array_equal(layout.neighbour, [[-1, -1, -1, 1], [-1, -1, 0, -1]])
    np.testing.assert_array_equal(layout.slot_cell, [[0, 0], [0, 1]])
    # right from A's middle-row edge cell enters B at column 0, same row
    assert step1(layout, 0, (1, 2), RIGHT) == (1, (1, 0))
    # and back
    assert step1(layout, 1, (1, 0), LEFT) == (0, (1, 2))
    # non-middle rows at the edge stay
    assert step1(layout, 0, (0, 2), RIGHT) == (0, (0, 2))
    assert step1(layout, 0, (2, 2), RIGHT) == (0, (2, 2))
    assert step1(layout, 1, (2, 1), LEFT) == (1, (2, 1))  # b's (2, 0) is a wall
    # outer edges of the world stay, even at the middle row
    assert step1(layout, 0, (1, 0), LEFT) == (0, (1, 0))
    assert step1(layout, 1, (1, 2), RIGHT) == (1, (1, 2))
    # vertical moves at the middle column have no neighbour here
    assert step1(layout, 0, (0, 1), UP) == (0, (0, 1))
    assert step1(layout, 0, (2, 1), DOWN) == (0, (2, 1))


def test_world_stacked_door_in_middle_column():
    layout = Layout.from_world(parse_world("a\nb\n", ROOMS))
    np.testing.assert_array_equal(layout.neighbour, [[-1, 1, -1, -1], [0, -1, -1, -1]])
    assert step1(layout, 0, (2, 1), DOWN) == (1, (0, 1))
    assert step1(layout, 1, (0, 1), UP) == (0, (2, 1))
    assert step1(layout, 0, (2, 0), DOWN) == (0, (2, 0))
    assert step1(layout, 0, (2, 2), DOWN) == (0, (2, 2))
    assert step1(layout, 1, (0, 0), UP) == (1, (0, 0))
    # horizontal moves at the middle row: no side neighbours
    assert step1(layout, 0, (1, 2), RIGHT) == (0, (1, 2))


def test_world_with_gap_and_grid():
    world = parse_world("a - a\na b a\n", ROOMS)
    layout = Layout.from_world(world)
    assert layout.room_names == ("a", "b")
    np.testing.assert_array_equal(layout.slot_room, [0, 0, 0, 1, 0])
    np.testing.assert_array_equal(layout.slot_cell, [[0, 0], [0, 2], [1, 0], [1, 1], [1, 2]])
    # slot 0 (top left): right is an empty slot, down is slot 2
    np.testing.assert_array_equal(layout.neighbour[0], [-1, 2, -1, -1])
    np.testing.assert_array_equal(layout.neighbour[3], [-1, -1, 2, 4])
    assert step1(layout, 0, (1, 2), RIGHT) == (0, (1, 2))
    assert step1(layout, 0, (2, 1), DOWN) == (2, (0, 1))
    assert step1(layout, 2, (1, 2), RIGHT) == (3, (1, 0))
    assert step1(layout, 3, (1, 2), RIGHT) == (4, (1, 0))
    assert step1(layout, 3, (0, 1), UP) == (3, (0, 1))  # empty slot above b


def _middle_door_step(layout: Layout, slot, pos, action):
    """The step of worlds whose doors sit at edge middles, written out as it was before `[doors]`."""
    h, w = layout.room_shape
    target = pos + MOVES[action]
    inside = (target[:, 0] >= 0) & (target[:, 0] < h) & (target[:, 1] >= 0) & (target[:, 1] < w)
    tr, tc = np.clip(target[:, 0], 0, h - 1), np.clip(target[:, 1], 0, w - 1)
    move_in = inside & layout.free[slot, tr, tc]
    nb = layout.neighbour[slot, action]
    at_door = np.where(action < 2, pos[:, 1] == w // 2, pos[:, 0] == h // 2)
    cross = ~inside & (nb >= 0) & at_door
    return np.where(cross, nb, slot), np.where((move_in | cross)[:, None], target % np.array([h, w]), pos)


def test_middle_door_worlds_step_as_before_on_every_state_and_action():
    world = parse_world("a - a\na b a\n", ROOMS)
    for layout in (Layout.from_world(world), Layout.from_world(load_world(None, load_rooms()))):
        h, w = layout.room_shape
        ids = np.arange(layout.n_slots * h * w).repeat(4)
        slot, rest = np.divmod(ids, h * w)
        pos = np.stack(np.divmod(rest, w), axis=1)
        action = np.tile(np.arange(4), len(ids) // 4)
        for got, want in zip(layout.step(slot, pos, action), _middle_door_step(layout, slot, pos, action),
                             strict=True):
            np.testing.assert_array_equal(got, want)


def test_doors_off_the_middle_join_exactly_the_listed_cells():
    world = parse_world("a b\na a\n[doors]\n0 0 right 0\n0 0 down 2\n1 0 right 1\n", ROOMS)
    layout = Layout.from_world(world)
    assert step1(layout, 0, (0, 2), RIGHT) == (1, (0, 0))  # the door on row 0
    assert step1(layout, 1, (0, 0), LEFT) == (0, (0, 2))  # and back
    assert step1(layout, 0, (1, 2), RIGHT) == (0, (1, 2))  # the middle is a wall now
    assert step1(layout, 0, (2, 2), DOWN) == (2, (0, 2))  # the door on column 2
    assert step1(layout, 0, (2, 1), DOWN) == (0, (2, 1))
    assert step1(layout, 2, (1, 2), RIGHT) == (3, (1, 0))
    assert step1(layout, 1, (2, 1), DOWN) == (1, (2, 1))  # b and the room below it: no door listed
    np.testing.assert_array_equal(layout.neighbour[1], [-1, -1, 0, -1])


def test_rooms_of_different_sizes_are_padded_with_walls_and_join_at_their_doors():
    rooms = parse_rooms("[a]\n...\n...\n...\n[s]\n..\n..\n")
    layout = Layout.from_world(parse_world("a s\n", rooms))  # shared edge: 2 rows, middle door at row 1
    assert layout.room_shape == (3, 3)
    np.testing.assert_array_equal(layout.shape, [[3, 3], [2, 2]])
    np.testing.assert_array_equal(layout.free[1], [[1, 1, 0], [1, 1, 0], [0, 0, 0]])
    assert step1(layout, 0, (1, 2), RIGHT) == (1, (1, 0))
    assert step1(layout, 1, (1, 0), LEFT) == (0, (1, 2))
    assert step1(layout, 1, (1, 1), RIGHT) == (1, (1, 1))  # s's own right edge: no door, no padded cell
    assert step1(layout, 1, (1, 1), DOWN) == (1, (1, 1))
    starts = layout.random_starts(np.random.default_rng(0), np.ones(200, dtype=np.int64))
    assert (starts < 2).all()


def test_random_walks_matches_repeated_steps():
    layout = Layout.from_world(parse_world("a b\nb a\n", ROOMS))
    rng = np.random.default_rng(3)
    slot = rng.integers(0, layout.n_slots, 16)
    pos = layout.random_starts(rng, slot)
    actions = rng.integers(0, 4, (16, 12))
    slots, positions = random_walks(layout, slot, pos, actions)
    assert slots.shape == (16, 13) and positions.shape == (16, 13, 2)
    s, p = slot, pos
    for t in range(12):
        np.testing.assert_array_equal(slots[:, t], s)
        np.testing.assert_array_equal(positions[:, t], p)
        s, p = layout.step(s, p, actions[:, t])
        assert layout.free[s, p[:, 0], p[:, 1]].all()
    np.testing.assert_array_equal(slots[:, 12], s)
    np.testing.assert_array_equal(positions[:, 12], p)


# --- observations ---------------------------------------------------------------------------------------------


def test_position_one_hot_index():
    layout = Layout.from_rooms([ROOMS["b"]])
    pos = np.array([[0, 0], [1, 2], [2, 1], [0, 1]])
    o = observe(layout, np.zeros(4, dtype=np.int64), pos, "position")
    assert o.dtype == np.uint8 and o.shape == (4, 9)
    expected = np.zeros((4, 9), dtype=np.uint8)
    expected[np.arange(4), [0, 5, 7, 1]] = 1
    np.testing.assert_array_equal(o, expected)


def test_position_one_hot_non_square():
    room = parse_rooms("[r]\n....\n....\n")["r"]
    o = observe(Layout.from_rooms([room]), np.array([0]), np.array([[1, 2]]), "position")
    assert o.shape == (1, 8)
    assert o[0].tolist() == [0, 0, 0, 0, 0, 0, 1, 0]


def test_patch_at_corner():
    layout = Layout.from_rooms([ROOMS["b"]])  # ..# / ... / #..
    o = observe(layout, np.array([0, 0, 0]), np.array([[0, 0], [2, 2], [1, 1]]), "patch")
    corner_tl = np.array([[1, 1, 1], [1, 0, 0], [1, 0, 0]])
    corner_br = np.array([[0, 0, 1], [0, 0, 1], [1, 1, 1]])
    centre = np.array([[0, 0, 1], [0, 0, 0], [1, 0, 0]])
    np.testing.assert_array_equal(o[0].reshape(3, 3), corner_tl)
    np.testing.assert_array_equal(o[1].reshape(3, 3), corner_br)
    np.testing.assert_array_equal(o[2].reshape(3, 3), centre)


def test_patch_ring_corner_and_size_5():
    layout = Layout.from_rooms([RING])
    o = observe(layout, np.array([0]), np.array([[0, 0]]), "patch")
    np.testing.assert_array_equal(o[0].reshape(3, 3), [[1, 1, 1], [1, 0, 0], [1, 0, 1]])
    o5 = observe(layout, np.array([0]), np.array([[0, 2]]), "patch", patch=5)
    np.testing.assert_array_equal(
        o5[0].reshape(5, 5),
        [[1, 1, 1, 1, 1], [1, 1, 1, 1, 1], [0, 0, 0, 1, 1], [0, 1, 0, 1, 1], [0, 0, 0, 1, 1]],
    )
    o1 = observe(layout, np.array([0, 0]), np.array([[0, 0], [1, 1]]), "patch", patch=1)
    np.testing.assert_array_equal(o1, [[0], [1]])


def test_patch_size_must_be_odd_positive():
    layout = Layout.from_rooms([RING])
    for k in (0, 2, -1):
        with pytest.raises(ApclabError, match=f"patch size must be odd and >= 1, got {k}"):
            observe(layout, np.array([0]), np.array([[0, 0]]), "patch", patch=k)
    with pytest.raises(ApclabError, match="obs mode 'pixels' unknown"):
        observe(layout, np.array([0]), np.array([[0, 0]]), "pixels")


def test_position_plus_patch_is_concatenation():
    layout = Layout.from_world(parse_world("a b\n", ROOMS))
    rng = np.random.default_rng(0)
    slot = rng.integers(0, 2, 20)
    pos = layout.random_starts(rng, slot)
    both = observe(layout, slot, pos, "position+patch")
    np.testing.assert_array_equal(
        both, np.concatenate([observe(layout, slot, pos, "position"), observe(layout, slot, pos, "patch")], axis=1)
    )
    assert both.shape == (20, 18)


def test_obs_size_and_spec():
    assert obs_size("position", (5, 5), 3) == 25
    assert obs_size("patch", (5, 5), 3) == 9
    assert obs_size("position+patch", (5, 4), 5) == 45
    assert obs_spec("position+patch", (5, 5), 3) == [
        {"name": "position", "kind": "onehot", "size": 25},
        {"name": "patch", "kind": "binary", "size": 9},
    ]
    assert obs_spec("patch", (5, 5), 3) == [{"name": "patch", "kind": "binary", "size": 9}]


# --- random starts --------------------------------------------------------------------------------------------


def test_random_starts_free_cells_and_deterministic():
    rooms = load_rooms()
    names = ["kitchen", "bedroom", "bathroom", "study", "hall"]
    layout = Layout.from_rooms([rooms[n] for n in names])
    slot = np.repeat(np.arange(5), 400)
    a = layout.random_starts(np.random.default_rng(7), slot)
    b = layout.random_starts(np.random.default_rng(7), slot)
    c = layout.random_starts(np.random.default_rng(8), slot)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a, c)
    assert a.shape == (2000, 2)
    assert layout.free[slot, a[:, 0], a[:, 1]].all()
    # every free cell of every room is reached (400 draws over <= 25 cells)
    for s in range(5):
        got = {tuple(x) for x in a[slot == s]}
        assert got == {tuple(x) for x in layout.free_cells(s)}


def test_random_starts_single_free_cell():
    room = parse_rooms("[r]\n##.\n###\n")["r"]
    layout = Layout.from_rooms([room])
    starts = layout.random_starts(np.random.default_rng(0), np.zeros(50, dtype=np.int64))
    np.testing.assert_array_equal(starts, np.tile([0, 2], (50, 1)))
    np.testing.assert_array_equal(layout.free_cells(0), [[0, 2]])


# --- Gymnasium envs -------------------------------------------------------------------------------------------


@pytest.mark.parametrize("env_id", ["apclab/GridRoom-v0", "apclab/GridWorld-v0"])
@pytest.mark.parametrize("kwargs", [{}, {"obs": "position+patch", "render_mode": "ansi"}])
def test_registered_envs_pass_check_env(env_id, kwargs):
    env = gymnasium.make(env_id, **kwargs)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # check_env reports soft problems as warnings: none are expected ...
        warnings.filterwarnings("ignore", message=".*No render fps was declared")  # ... but this cosmetic one
        check_env(env.unwrapped)
    env.close()


@pytest.mark.parametrize(
    "env_id, kwargs",
    [("apclab/GridRoom-v0", {}), ("apclab/GridWorld-v0", {"obs": "position+patch"})],
)
def test_same_seed_same_trajectory(env_id, kwargs):
    def rollout(seed: int):
        env = gymnasium.make(env_id, **kwargs)
        env.action_space.seed(seed)
        obs, info = env.reset(seed=seed)
        traj = [(obs.copy(), info["slot"], info["pos"])]
        for _ in range(30):
            obs, reward, term, trunc, info = env.step(env.action_space.sample())
            traj.append((obs.copy(), info["slot"], info["pos"]))
        env.close()
        return traj

    a, b = rollout(11), rollout(11)
    assert len(a) == len(b) == 31
    for (oa, sa, pa), (ob, sb, pb) in zip(a, b, strict=True):
        np.testing.assert_array_equal(oa, ob)
        assert (sa, pa) == (sb, pb)
    c = rollout(12)
    assert any(x[1:] != y[1:] for x, y in zip(a, c, strict=True))


def test_env_observation_matches_observe():
    env = gymnasium.make("apclab/GridWorld-v0", obs="position+patch").unwrapped
    obs, info = env.reset(seed=5)
    assert obs.dtype == np.float32 and obs.shape == (18,)
    assert env.observation_space.contains(obs)
    expected = observe(env.layout, np.array([info["slot"]]), np.array([info["pos"]]), "position+patch")[0]
    np.testing.assert_array_equal(obs, expected.astype(np.float32))
    assert info["room"] in ("ring", "cross")
    assert info["room"] == env.layout.room_names[env.layout.slot_room[info["slot"]]]


def test_env_step_follows_layout_step():
    env = GridEnv(Layout.from_rooms([RING]), max_steps=5)
    env.reset(seed=0)
    env._slot, env._pos = np.array([0]), np.array([[0, 0]])
    obs, reward, term, trunc, info = env.step(RIGHT)
    assert info["pos"] == (0, 1) and info["slot"] == 0
    assert obs.argmax() == 1
    assert (reward, term, trunc) == (0.0, False, False)
    obs, *_, info = env.step(DOWN)  # wall in the centre
    assert info["pos"] == (0, 1)
    assert env.render() == ".A.\n.#.\n..."


def test_env_goal_reward_and_termination():
    env = GridEnv(Layout.from_rooms([RING]), goal=(0, 0, 2), max_steps=50)
    env.reset(seed=0)
    env._slot, env._pos = np.array([0]), np.array([[0, 0]])
    _, reward, term, trunc, info = env.step(RIGHT)
    assert (reward, term, trunc) == (0.0, False, False)
    _, reward, term, trunc, info = env.step(RIGHT)
    assert info["pos"] == (0, 2)
    assert (reward, term, trunc) == (1.0, True, False)


def test_env_goal_through_gymnasium_make():
    env = gymnasium.make("apclab/GridRoom-v0", room="hall-h", goal=(0, 1, 4), max_steps=200)
    env.reset(seed=1)
    u = env.unwrapped
    u._slot, u._pos = np.array([0]), np.array([[1, 2]])
    results = [env.step(RIGHT)[1:4] for _ in range(2)]
    assert results == [(0.0, False, False), (1.0, True, False)]


def test_env_truncates_after_max_steps():
    env = GridEnv(Layout.from_rooms([RING]), max_steps=3)
    env.reset(seed=0)
    truncs = [env.step(UP)[3] for _ in range(3)]
    assert truncs == [False, False, True]


def test_env_rejects_unknown_obs_mode():
    with pytest.raises(ApclabError, match="obs mode 'rgb' unknown"):
        GridEnv(Layout.from_rooms([RING]), obs="rgb")


def test_make_room_env_default_and_named():
    env = make_room_env()
    assert env.layout.room_names == ("kitchen",)
    assert make_room_env(room="cross").layout.room_names == ("cross",)
    with pytest.raises(ApclabError, match="no room named 'nope'"):
        make_room_env(room="nope")
