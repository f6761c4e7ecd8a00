"""Frames datasets (vision/frames.py, collect.home): collection is a pure function of the seed, whatever the number
of worker processes; the chunked files round-trip exactly; reading a minibatch touches only its episodes;
damaged or inconsistent datasets are refused by name."""

import json
import subprocess
import sys
import tracemalloc

import numpy as np
import pytest

from apclab import collect
from apclab.collect import home_episode as episode
from apclab.envs.egocentric import make_home_env, render_available
from apclab.errors import ApclabError
from apclab.vision.frames import ARRAYS, FramesDataset, FramesError, chunk_name, frames_hash, open_frames

OK, WHY = render_available()
pytestmark = pytest.mark.skipif(not OK, reason=f"no headless OpenGL (EGL/Mesa): {WHY}")


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    path = tmp_path_factory.mktemp("frames") / "d.frames"
    collect.home(None, 12, 3, path, seed=3, chunk_size=5)
    return path


def test_chunked_round_trip_equals_the_episodes(small):
    ds = open_frames(small, verify=True)
    assert (ds.n_episodes, ds.tau, ds.size, ds.chunk_size, ds.n_actions) == (12, 3, 64, 5, 3)
    assert [c["episodes"] for c in ds.meta["chunks"]] == [5, 5, 2]
    env = make_home_env(None, max_episode_steps=4)
    try:
        for i in (0, 6, 11):  # one episode from each chunk, made again directly
            direct = episode(env, i, 5, 3, seed=3)
            got = ds.read(np.array([i]), tuple(ARRAYS))
            for k in ARRAYS:
                np.testing.assert_array_equal(got[k][0], direct[k], err_msg=k)
    finally:
        env.close()
    batch = ds.read(np.array([11, 0, 6, 0]))
    assert batch["rgb"].shape == (4, 4, 64, 64, 3) and batch["depth"].dtype == np.uint16
    np.testing.assert_array_equal(batch["rgb"][1], batch["rgb"][3])
    again = FramesDataset(ds.path, ds.meta).read(np.array([11, 0, 6, 0]))  # offsets found on first read
    assert all(np.array_equal(again[k], batch[k]) for k in batch)
    # labels: episode i starts in room i % n_rooms, and the recorded room at t = 0 agrees
    np.testing.assert_array_equal(ds.read(np.arange(12))["rooms"][:, 0], ds.labels)
    depth_m = ds.read(np.arange(12))["depth"] / 1000  # stored in mm
    assert 0.04 <= depth_m.min() and depth_m.max() < 15  # between the near plane and the farthest wall


def test_same_seed_same_dataset_for_any_number_of_workers(small, tmp_path):
    collect.home(None, 12, 3, tmp_path / "w2.frames", seed=3, chunk_size=5, workers=2)
    assert frames_hash(tmp_path / "w2.frames") == frames_hash(small)
    collect.home(None, 12, 3, tmp_path / "s4.frames", seed=4, chunk_size=5)
    assert frames_hash(tmp_path / "s4.frames") != frames_hash(small)


def test_one_process_collects_each_home_and_turn_it_is_asked_for(small, tmp_path):
    """The env a process keeps between collections is made again for another home or turn step: the cottage
    collected here after the built-in home (`small`, in this process) is the one fresh worker processes collect,
    and a turn step of 45 degrees turns the agent by 45 degrees, written in the dataset's meta."""
    cottage = "examples/cottage.home.toml"
    collect.home(cottage, 6, 3, tmp_path / "workers.frames", seed=3, chunk_size=3, workers=2)
    collect.home(cottage, 6, 3, tmp_path / "here.frames", seed=3, chunk_size=3)
    assert frames_hash(tmp_path / "here.frames") == frames_hash(tmp_path / "workers.frames")
    assert open_frames(tmp_path / "here.frames").label_names == ["hall", "den", "pool", "greenhouse"]
    collect.home(None, 12, 3, tmp_path / "turn45.frames", seed=3, chunk_size=5, turn_degrees=45)
    wide, default = open_frames(tmp_path / "turn45.frames"), open_frames(small)
    assert wide.meta["turn_degrees"] == 45.0 and "turn_degrees" not in default.meta
    for ds, degrees in ((wide, 45.0), (default, 15.0)):
        got = ds.read(np.arange(12), ("actions", "pose"))
        turned = np.degrees(np.diff(got["pose"][..., 2], axis=1)) % 360  # heading change of each step
        turns = got["actions"] < 2  # 0 left, 1 right
        assert turns.any() and not turns.all()
        want = np.where(got["actions"] == 0, degrees, 360 - degrees)
        assert np.allclose(turned[turns], want[turns], atol=1e-3)
        assert np.allclose(np.minimum(turned[~turns], 360 - turned[~turns]), 0, atol=1e-3)  # forward: no turn
    with pytest.raises(ApclabError, match=r"turn_degrees: must be a number of degrees in \(0, 180\], got 0"):
        collect.home(None, 2, 2, tmp_path / "bad.frames", turn_degrees=0)
    assert not (tmp_path / "bad.frames").exists()


def test_reading_a_batch_holds_only_the_batch(small):
    ds = open_frames(small)
    per_episode = sum(np.dtype(d).itemsize * int(np.prod(s(ds.tau, ds.size))) for d, s in ARRAYS.values())
    tracemalloc.start()
    ds.read(np.array([1, 7]))
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    assert peak < 3 * per_episode  # two episodes' arrays (plus bookkeeping), not the twelve on disk
    assert ds.nbytes > 10 * per_episode


def test_damaged_datasets_are_refused(small, tmp_path):
    import shutil

    bad = tmp_path / "bad.frames"
    shutil.copytree(small, bad)
    (bad / chunk_name(1, "rgb")).unlink()
    with pytest.raises(FramesError, match=r"chunk-00001.rgb.npy: missing \(the dataset is incomplete\)"):
        open_frames(bad)
    shutil.copy(small / chunk_name(0, "rgb"), bad / chunk_name(1, "rgb"))
    with pytest.raises(FramesError, match=r"sha256 differs"):
        open_frames(bad, verify=True)
    np.save(bad / chunk_name(1, "rgb"), np.zeros((5, 4, 64, 64), np.uint8))
    with pytest.raises(FramesError, match=r"chunk-00001.rgb.npy: uint8 \(5, 4, 64, 64\), expected uint8 "
                                          r"\(5, 4, 64, 64, 3\)"):
        open_frames(bad)
    np.save(bad / chunk_name(1, "rgb"), np.asfortranarray(np.zeros((5, 4, 64, 64, 3), np.uint8)))
    with pytest.raises(FramesError, match=r"chunk-00001.rgb.npy: an array in Fortran order"):
        open_frames(bad)
    shutil.copy(small / chunk_name(1, "rgb"), bad / chunk_name(1, "rgb"))
    opened = open_frames(bad)  # then damaged under the reader: refused by the episode it cannot read
    whole = (bad / chunk_name(1, "rgb")).read_bytes()
    (bad / chunk_name(1, "rgb")).write_bytes(whole[:-1000])
    assert opened.read(np.array([5, 8]), ("depth",))["depth"].shape == (2, 4, 64, 64)  # the other arrays read
    with pytest.raises(FramesError, match=r"chunk-00001.rgb.npy: episode 9 ends after \d+ of its 49152 bytes "
                                          r"\(the file was truncated\)"):
        opened.read(np.array([5, 9]))
    (bad / chunk_name(1, "rgb")).write_bytes(whole)
    meta = json.loads((small / "dataset.json").read_text())
    (bad / "dataset.json").write_text(json.dumps({**meta, "version": 9}))
    with pytest.raises(FramesError, match="version 9, this apclab reads version 1"):
        open_frames(bad)
    for change, message in [({"chunks": 5}, r"chunks must be a non-empty list of objects, got 5"),
                            ({"chunks": [{"episodes": 5}]}, r"chunks\[0\] must be an object with an integer index"),
                            ({"chunks": [{"index": 0, "episodes": "x"}]}, r"chunks\[0\] must be an object"),
                            ({"tau": "3"}, r"tau must be an integer >= 1, got '3'"),
                            ({"label_names": [1, 2]}, r"label_names must be a non-empty list of strings")]:
        (bad / "dataset.json").write_text(json.dumps({**meta, **change}))  # edited by hand: refused by field
        with pytest.raises(FramesError, match=message):
            open_frames(bad)
    (bad / "dataset.json").write_text("{")
    with pytest.raises(FramesError, match="dataset.json: not valid JSON"):
        open_frames(bad)
    with pytest.raises(FramesError, match="no such dataset directory"):
        open_frames(tmp_path / "nothing")
    with pytest.raises(ApclabError, match="exists and is a file that is not a frames dataset"):
        (tmp_path / "f").write_text("x")
        collect.home(None, 2, 2, tmp_path / "f")


def test_cli_collect_reports_frames_per_second(tmp_path):
    out = tmp_path / "c.frames"
    r = subprocess.run([sys.executable, "-m", "apclab", "collect", "--home", "builtin", "--episodes", "4",
                        "--length", "2", "--seed", "1", "--out", str(out)], capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0, r.stderr
    assert "4 episodes x 2 steps in 5 rooms" in r.stdout and "frames/s with 1 worker(s)" in r.stdout
    assert "episodes" in r.stderr  # the progress bar
    assert open_frames(out, verify=True).n_episodes == 4
    r = subprocess.run([sys.executable, "-m", "apclab", "collect", "--home", "builtin", "--rooms", "x.rooms",
                        "--episodes", "4", "--length", "2", "--out", str(tmp_path / "x")], capture_output=True,
                       text=True, timeout=300)
    assert r.returncode == 2 and r.stderr.strip() == ("apclab: error: collect: --home and --rooms are different "
                                                      "sources; give one")
