"""Datasets (src/apclab/data.py): collection, the .npz format and its validation; the Bayes ceiling (bayes.py)."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest

from apclab import collect, data
from apclab.bayes import consistent_rooms, room_ceiling, room_posterior
from apclab.data import DatasetError
from apclab.envs.gridworld import Layout, observe
from apclab.envs.layouts import INFERENCE_ROOMS, Room, load_rooms, load_world, parse_rooms, parse_world
from apclab.errors import ApclabError

BUILTIN = load_rooms()
FIVE = [BUILTIN[n] for n in INFERENCE_ROOMS]


def small(seed: int = 0, episodes: int = 50, length: int = 6, obs: str = "position") -> data.Dataset:
    return collect.rooms(FIVE, episodes, length, seed=seed, obs=obs)


# --- collection -----------------------------------------------------------------------------------------------


def test_collect_shapes_and_dtypes():
    ds = small()
    assert ds.obs.shape == (50, 7, 25) and ds.obs.dtype == np.uint8
    assert ds.actions.shape == (50, 6) and ds.actions.dtype == np.int64
    assert ds.labels.shape == (50,) and ds.labels.dtype == np.int64
    assert ds.future_obs.shape == (50, 6, 25)
    assert ds.future_actions.shape == (50, 6)
    assert ds.extra["positions"].shape == (50, 7, 2)
    assert ds.extra["slots"].shape == (50, 7)
    assert ds.label_names == list(INFERENCE_ROOMS)
    assert (ds.n_episodes, ds.tau, ds.obs_dim, ds.n_actions) == (50, 6, 25, 4)
    assert ds.meta["generator"] == "rooms" and ds.meta["seed"] == 0 and ds.meta["obs_mode"] == "position"
    assert ds.spec == [{"name": "position", "kind": "onehot", "size": 25}]
    assert set(np.unique(ds.actions)) <= {0, 1, 2, 3}
    # every observation is a one-hot
    np.testing.assert_array_equal(ds.obs.sum(axis=2), np.ones((50, 7)))


def test_collect_same_seed_identical_different_seed_differs():
    a, b, c = small(seed=3), small(seed=3), small(seed=4)
    for name in ("obs", "actions", "labels", "future_obs", "future_actions"):
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name))
    np.testing.assert_array_equal(a.extra["positions"], b.extra["positions"])
    assert a.meta == b.meta
    assert not np.array_equal(a.actions, c.actions)
    assert not np.array_equal(a.obs, c.obs)
    assert not np.array_equal(a.labels, c.labels)


def test_labels_balanced():
    np.testing.assert_array_equal(np.bincount(small(episodes=50).labels, minlength=5), [10] * 5)
    np.testing.assert_array_equal(np.bincount(small(episodes=53).labels, minlength=5), [11, 11, 11, 10, 10])
    np.testing.assert_array_equal(np.bincount(small(episodes=3).labels, minlength=5), [1, 1, 1, 0, 0])
    # the label is the room each walk happens in
    ds = small()
    np.testing.assert_array_equal(ds.extra["slots"], np.repeat(ds.labels[:, None], 7, axis=1))


@pytest.mark.parametrize("mode", ["position", "patch", "position+patch"])
def test_obs_follow_the_dynamics(mode):
    ds = small(seed=1, episodes=40, length=8, obs=mode)
    layout = Layout.from_rooms(FIVE)
    slot = ds.labels.copy()
    pos = ds.extra["positions"][:, 0]
    assert layout.free[slot, pos[:, 0], pos[:, 1]].all()
    np.testing.assert_array_equal(ds.obs[:, 0], observe(layout, slot, pos, mode))
    for t in range(ds.tau):
        slot, pos = layout.step(slot, pos, ds.actions[:, t])
        np.testing.assert_array_equal(ds.extra["positions"][:, t + 1], pos)
        np.testing.assert_array_equal(ds.obs[:, t + 1], observe(layout, slot, pos, mode))
    # the continuation starts right after the last observed step
    for t in range(ds.tau):
        slot, pos = layout.step(slot, pos, ds.future_actions[:, t])
        np.testing.assert_array_equal(ds.future_obs[:, t], observe(layout, slot, pos, mode))


def test_future_obs_first_step_after_last_obs():
    ds = small(seed=2)
    layout = Layout.from_rooms(FIVE)
    slot, pos = layout.step(ds.labels, ds.extra["positions"][:, -1], ds.future_actions[:, 0])
    np.testing.assert_array_equal(ds.future_obs[:, 0], observe(layout, slot, pos, "position"))
    # position one-hot: index r * 5 + c
    np.testing.assert_array_equal(ds.future_obs[:, 0].argmax(axis=1), pos[:, 0] * 5 + pos[:, 1])


def test_collect_world_walks_cross_doors():
    rooms = load_rooms()
    world = load_world(None, rooms)
    ds = collect.world(world, 90, 20, seed=0)
    layout = Layout.from_world(world)
    slots = ds.extra["slots"]
    np.testing.assert_array_equal(np.bincount(slots[:, 0], minlength=9), [10] * 9)
    np.testing.assert_array_equal(ds.labels, layout.slot_room[slots[:, 0]])
    assert ds.label_names == ["ring", "cross"]
    assert (slots[:, -1] != slots[:, 0]).any()  # some walks leave their first room
    s, p = slots[:, 0], ds.extra["positions"][:, 0]
    for t in range(20):
        s, p = layout.step(s, p, ds.actions[:, t])
        np.testing.assert_array_equal(slots[:, t + 1], s)
        np.testing.assert_array_equal(ds.obs[:, t + 1], observe(layout, s, p, "position"))
    assert ds.meta["world"] == world.to_text()


@pytest.mark.parametrize("episodes, length, field", [(0, 5, "episodes"), (5, 0, "length"), (-1, 5, "episodes")])
def test_collect_counts_checked(episodes, length, field):
    with pytest.raises(ApclabError, match=f"^{field}: must be an integer >= 1"):
        collect.rooms(FIVE, episodes, length)


# --- save / load ----------------------------------------------------------------------------------------------


def test_save_load_round_trip(tmp_path):
    ds = small(seed=5, obs="position+patch")
    path = tmp_path / "d.npz"
    data.save(ds, path)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["d.npz"]  # no temp file left
    back = data.load(path)
    for name in ("obs", "actions", "labels", "future_obs", "future_actions"):
        np.testing.assert_array_equal(getattr(back, name), getattr(ds, name))
        assert getattr(back, name).dtype == getattr(ds, name).dtype
    assert back.label_names == ds.label_names
    assert back.meta == ds.meta
    assert set(back.extra) == {"positions", "slots"}
    np.testing.assert_array_equal(back.extra["positions"], ds.extra["positions"])
    np.testing.assert_array_equal(back.extra["slots"], ds.extra["slots"])
    # the stored rooms text gives back the rooms
    assert list(parse_rooms(back.meta["rooms"]).values()) == FIVE


def test_save_into_missing_directory(tmp_path):
    with pytest.raises(ApclabError, match="does not exist"):
        data.save(small(), tmp_path / "nope" / "d.npz")
    assert list(tmp_path.iterdir()) == []


def test_subset():
    ds = small()
    sub = ds.subset(np.array([3, 1]))
    np.testing.assert_array_equal(sub.obs, ds.obs[[3, 1]])
    np.testing.assert_array_equal(sub.future_actions, ds.future_actions[[3, 1]])
    np.testing.assert_array_equal(sub.extra["positions"], ds.extra["positions"][[3, 1]])


def _arrays(ds: data.Dataset) -> dict[str, np.ndarray]:
    return {
        "obs": ds.obs,
        "actions": ds.actions,
        "labels": ds.labels,
        "label_names": np.array(ds.label_names),
        "meta": np.array(json.dumps(ds.meta)),
    }


def _write(path: Path, **arrays) -> Path:
    with open(path, "wb") as f:
        np.savez(f, **arrays)
    return path


def _refused(path: Path) -> str:
    with pytest.raises(DatasetError) as e:
        data.load(path)
    msg = str(e.value)
    assert msg.startswith(f"{path}: ")
    assert "\n" not in msg
    return msg


@pytest.fixture(scope="module")
def base() -> dict[str, np.ndarray]:
    return _arrays(small(episodes=10, length=4))


def test_load_minimal_file_without_future(tmp_path, base):
    ds = data.load(_write(tmp_path / "m.npz", **base))
    assert ds.future_obs is None and ds.future_actions is None and ds.extra == {}
    np.testing.assert_array_equal(ds.obs, base["obs"])


def test_load_missing_file(tmp_path):
    msg = _refused(tmp_path / "absent.npz")
    assert msg == f"{tmp_path / 'absent.npz'}: no such file"


def test_load_directory_is_not_a_file(tmp_path):
    assert _refused(tmp_path) == f"{tmp_path}: is a directory, expected a .npz dataset file"


def test_load_corrupt_zip(tmp_path):
    p = tmp_path / "broken.npz"
    p.write_bytes(b"PK\x03\x04" + b"\x00" * 40)
    assert "not a readable .npz dataset" in _refused(p)


def test_load_text_file_is_not_a_zip(tmp_path):
    p = tmp_path / "notes.npz"
    p.write_text("hello, I am not a dataset\n")
    msg = _refused(p)
    assert "not a readable .npz dataset" in msg
    assert "pickled" not in msg


def test_load_npy_file_refused(tmp_path):
    p = tmp_path / "array.npy"
    np.save(p, np.zeros((2, 3)))
    assert "not a readable .npz dataset" in _refused(p)


@pytest.mark.parametrize("missing", ["obs", "actions", "labels", "label_names", "meta"])
def test_load_missing_array(tmp_path, base, missing):
    arrays = {k: v for k, v in base.items() if k != missing}
    p = _write(tmp_path / "d.npz", **arrays)
    assert _refused(p) == f"{p}: missing array {missing!r} (a dataset has obs, actions, labels, label_names, meta)"


def test_load_obs_wrong_ndim(tmp_path, base):
    p = _write(tmp_path / "d.npz", **{**base, "obs": base["obs"][:, :, 0]})
    assert _refused(p) == f"{p}: obs has shape (10, 5), expected (N, T+1, D)"


def test_load_obs_more_dims_are_flattened(tmp_path, base):
    p = _write(tmp_path / "d.npz", **{**base, "obs": base["obs"].reshape(10, 5, 5, 5)})
    ds = data.load(p)
    assert ds.obs.shape == (10, 5, 25)
    np.testing.assert_array_equal(ds.obs, base["obs"])


def test_load_obs_one_step_only(tmp_path, base):
    p = _write(tmp_path / "d.npz", **{**base, "obs": base["obs"][:, :1], "actions": base["actions"][:, :0]})
    assert _refused(p) == f"{p}: obs has 1 steps per episode, need at least 2 (T >= 1)"


def test_load_actions_shape_mismatch(tmp_path, base):
    p = _write(tmp_path / "d.npz", **{**base, "actions": base["actions"][:, :3]})
    assert _refused(p) == f"{p}: actions has shape (10, 3), expected (10, 4) for obs (10, 5, 25)"


def test_load_float_actions(tmp_path, base):
    p = _write(tmp_path / "d.npz", **{**base, "actions": base["actions"].astype(np.float64)})
    assert _refused(p) == f"{p}: actions has dtype float64, expected int64"


def test_load_actions_out_of_range(tmp_path, base):
    actions = base["actions"].copy()
    actions[0, 0] = 4
    p = _write(tmp_path / "d.npz", **{**base, "actions": actions})
    assert _refused(p) == f"{p}: actions must lie in [0, 4), got [0, 4]"


def test_load_labels_shape_and_dtype(tmp_path, base):
    p = _write(tmp_path / "a.npz", **{**base, "labels": base["labels"][:9]})
    assert _refused(p) == f"{p}: labels has shape (9,), expected (10,)"
    p = _write(tmp_path / "b.npz", **{**base, "labels": base["labels"].astype(np.float32)})
    assert _refused(p) == f"{p}: labels has dtype float32, expected int64"


@pytest.mark.parametrize("bad", [5, -1])
def test_load_labels_out_of_range(tmp_path, base, bad):
    labels = base["labels"].copy()
    labels[2] = bad
    p = _write(tmp_path / "d.npz", **{**base, "labels": labels})
    lo, hi = min(bad, 0), max(bad, 4)
    assert _refused(p) == (
        f"{p}: labels must lie in [0, 5) (label_names has 5), got range [{lo}, {hi}]"
    )


def test_load_meta_not_json(tmp_path, base):
    p = _write(tmp_path / "d.npz", **{**base, "meta": np.array("{not json")})
    msg = _refused(p)
    assert msg.startswith(f"{p}: meta is not a JSON string (")


def test_load_meta_not_an_object(tmp_path, base):
    p = _write(tmp_path / "d.npz", **{**base, "meta": np.array("[1, 2]")})
    assert _refused(p) == f"{p}: meta must be a JSON object"


def test_load_meta_n_actions_not_an_integer(tmp_path, base):
    meta = json.loads(str(base["meta"]))
    meta["n_actions"] = "four"
    p = _write(tmp_path / "d.npz", **{**base, "meta": np.array(json.dumps(meta))})
    assert "n_actions" in _refused(p)


def test_load_obs_spec_size_mismatch(tmp_path, base):
    meta = json.loads(str(base["meta"]))
    meta["obs_spec"] = [{"name": "position", "kind": "onehot", "size": 24}]
    p = _write(tmp_path / "d.npz", **{**base, "meta": np.array(json.dumps(meta))})
    assert _refused(p) == f"{p}: meta.obs_spec sizes add up to 24, obs has 25 values per step"


def test_load_future_arrays_come_together(tmp_path, base):
    p = _write(tmp_path / "d.npz", **base, future_obs=base["obs"][:, 1:])
    assert _refused(p) == f"{p}: future_obs and future_actions come together; only one is present"
    p = _write(tmp_path / "e.npz", **base, future_obs=base["obs"][:, 1:], future_actions=base["actions"][:, :2])
    assert _refused(p) == f"{p}: future_actions has shape (10, 2), expected (10, 4)"


class _Boom:
    """Unpickling this creates a marker file: proof that load unpickled something."""

    def __init__(self, marker: str):
        self.marker = marker

    def __reduce__(self):
        return (open, (self.marker, "w"))


def test_load_refuses_object_arrays_without_unpickling(tmp_path, base):
    marker = tmp_path / "unpickled"
    names = np.empty(5, dtype=object)
    names[:] = [_Boom(str(marker))] * 5
    p = tmp_path / "evil.npz"
    with open(p, "wb") as f:
        np.savez(f, **{**base, "label_names": names})  # np.savez pickles object arrays by default
    msg = _refused(p)
    assert msg.startswith(f"{p}: refused: ")
    assert not marker.exists()


def test_dataset_error_is_apclab_error():
    assert issubclass(DatasetError, ApclabError)


# --- Bayes ceiling --------------------------------------------------------------------------------------------


def test_identical_rooms_ceiling_exactly_half():
    free = BUILTIN["kitchen"].free
    twins = [Room("one", free), Room("two", free.copy())]
    ds = collect.rooms(twins, 200, 10, seed=0)
    layout = Layout.from_rooms(twins)
    cons = consistent_rooms(layout, ds.obs, ds.actions, "position")
    assert cons.shape == (200, 2, 11)
    assert cons.all()
    np.testing.assert_array_equal(room_ceiling(room_posterior(layout, ds.obs, ds.actions, "position")),
                                  np.full(11, 0.5))


def test_disjoint_free_cells_ceiling_one_from_start():
    # 2x2 rooms: top row free vs bottom row free; the first position tells them apart
    rooms = list(parse_rooms("[top]\n..\n##\n[bottom]\n##\n..\n").values())
    ds = collect.rooms(rooms, 40, 5, seed=1)
    cons = consistent_rooms(Layout.from_rooms(rooms), ds.obs, ds.actions, "position")
    np.testing.assert_array_equal(cons[np.arange(40), ds.labels], np.ones((40, 6), dtype=bool))
    np.testing.assert_array_equal(cons.sum(axis=1), np.ones((40, 6)))
    post = room_posterior(Layout.from_rooms(rooms), ds.obs, ds.actions, "position")
    np.testing.assert_array_equal(room_ceiling(post), np.ones(6))


def test_ceiling_hand_worked():
    # 1x3 rooms: 'a' all free (3 cells), 'b' wall on the right (2 cells). Start at (0, 1) in 'a' and move right:
    # 'a' lets the agent through to (0, 2), which 'b' cannot explain. Seeing (0, 1) first, P(a) : P(b) =
    # 1/3 : 1/2, so the larger posterior is 0.6 (b's, a room of fewer cells explains a shared cell better).
    rooms = list(parse_rooms("[a]\n...\n[b]\n..#\n").values())
    layout = Layout.from_rooms(rooms)
    obs = np.zeros((2, 2, 3), dtype=np.uint8)
    obs[0, 0, 1] = obs[0, 1, 2] = 1  # episode 0 in a: (0,1) -> right -> (0,2)
    obs[1, 0, 1] = obs[1, 1, 0] = 1  # episode 1 in b: (0,1) -> left -> (0,0)
    actions = np.array([[3], [2]])
    cons = consistent_rooms(layout, obs, actions, "position")
    np.testing.assert_array_equal(cons, [[[1, 1], [1, 0]], [[1, 1], [1, 1]]])
    post = room_posterior(layout, obs, actions, "position")
    np.testing.assert_allclose(post[:, :, 0], [[0.4, 0.6], [0.4, 0.6]], atol=1e-12)
    np.testing.assert_allclose(room_ceiling(post), [0.6, 0.8], atol=1e-12)


def test_ceiling_builtin_rooms_non_decreasing_and_high():
    ds = collect.rooms(FIVE, 1000, 15, seed=0)
    cons = consistent_rooms(Layout.from_rooms(FIVE), ds.obs, ds.actions, "position")
    assert cons[np.arange(1000), ds.labels].all()  # the true room always explains its own walk
    acc = room_ceiling(room_posterior(Layout.from_rooms(FIVE), ds.obs, ds.actions, "position"))
    assert acc.shape == (16,)
    assert np.all(np.diff(acc) >= 0)
    assert acc[-1] >= 0.9
    assert acc[0] < acc[-1]
    assert 0.2 <= acc[0] <= 0.5  # a single position says little: most cells are free in several rooms


def test_ceiling_with_patch_observations_is_at_least_position():
    ds_pos = collect.rooms(FIVE, 300, 5, seed=4, obs="position")
    ds_both = collect.rooms(FIVE, 300, 5, seed=4, obs="position+patch")
    np.testing.assert_array_equal(ds_pos.actions, ds_both.actions)
    layout = Layout.from_rooms(FIVE)
    a = room_ceiling(room_posterior(layout, ds_pos.obs, ds_pos.actions, "position"))
    b = room_ceiling(room_posterior(layout, ds_both.obs, ds_both.actions, "position+patch"))
    assert np.all(b >= a - 1e-12)
    assert b[0] > a[0]


def test_ceiling_world_slots_identical_rooms():
    # a world made of one room type twice: slots are different contexts with the same walls
    rooms = parse_rooms("[a]\n...\n...\n...\n")
    world = parse_world("a a\n", rooms)
    layout = Layout.from_world(world)
    rng = np.random.default_rng(0)
    slot0 = np.array([0, 1] * 10)
    pos = layout.random_starts(rng, slot0)
    obs = observe(layout, slot0, pos, "position")[:, None]  # no transitions
    post = room_posterior(layout, obs, np.zeros((20, 0), dtype=np.int64), "position")
    np.testing.assert_array_equal(room_ceiling(post), [0.5])


def test_meta_rooms_text_matches(tmp_path):
    ds = small()
    assert re.search(r"^\[kitchen\]$", ds.meta["rooms"], re.M)
    assert ds.meta["apclab_version"] == __import__("apclab").__version__
