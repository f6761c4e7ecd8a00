"""torch.distributed training and multi-process collection (docs/distributed.md).

2 ranks on CPU (gloo, loopback only) with global batch B train to the weights of 1 process with batch B; a
2-process run killed (its launcher, or one rank) resumes, also on another number of processes, to the weights
of an uninterrupted run; `collect --workers 2` writes the dataset `--workers 1` writes.
"""

import json
import os
import random
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from apclab import cli, collect, data, distributed
from apclab.checkpoint import latest_checkpoint
from apclab.config import parse_set, preset
from apclab.envs.layouts import INFERENCE_ROOMS, load_rooms, load_world, select_rooms
from apclab.fileio import sha256_file
from apclab.training import load_run, train

TIMEOUT = 180  # seconds for any one launch: a hang fails the test instead of stalling the suite
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "GLOO_SOCKET_IFNAME": "lo", "MASTER_ADDR": "127.0.0.1"}


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    path = tmp_path_factory.mktemp("dist") / "d.npz"
    rooms = select_rooms(load_rooms(), INFERENCE_ROOMS, "t")
    data.save(collect.rooms(rooms, 1000, 5, seed=1), path)
    return path


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    """In-process training on 1 torch thread beside the ranks (2 threads on 2 shared cores were measured 50x
    slower on a first update); restored after."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _max_difference(a: dict, b: dict) -> float:
    assert a.keys() == b.keys()
    return max(float((a[k] - b[k]).abs().max()) for k in a)


def _weights(run: Path) -> dict:
    return load_file(str(latest_checkpoint(run) / "model.safetensors"))


def _steps(run: Path) -> list[int]:
    return [json.loads(x)["step"] for x in (run / "metrics.jsonl").read_text().splitlines()]


def test_shards_of_a_batch_cover_it_in_order():
    idx = np.random.default_rng(0).permutation(33)
    shards = [distributed.shard(idx, distributed.Ranks(r, 2, 2, torch.device("cpu"))) for r in range(2)]
    assert [len(s) for s in shards] == [17, 16]
    assert np.array_equal(np.concatenate(shards), idx)
    assert distributed.shard(idx, None) is idx


def test_two_ranks_train_to_the_weights_of_one_process(dataset, tmp_path):
    """torchrun, 2 ranks, static rendezvous on 127.0.0.1 and a free port; B = 33 (shards of 17 and 16)."""
    sets = ["train.episodes=660", "train.batch_size=33"]  # 20 updates
    cfg = parse_set(sets, preset("debug"))
    one = train(data.load(dataset), cfg, tmp_path / "one")
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nnodes", "1", "--nproc-per-node", "2",
           "--master-addr", "127.0.0.1", "--master-port", str(_free_port()), "-m", "apclab", "train",
           "--data", str(dataset), "--preset", "debug", "--out", str(tmp_path / "two")]
    for s in sets:
        cmd += ["--set", s]
    proc = subprocess.run(cmd, capture_output=True, text=True, env=ENV, timeout=TIMEOUT)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "on 2 processes" in proc.stdout and proc.stdout.count("trained 20 updates") == 1  # rank 0 alone prints
    assert _max_difference(_weights(tmp_path / "two"), one.model.state_dict()) < 1e-5
    # Rank 0 alone writes: each step logged once, the global batch's mean loss, the global episode count.
    logs = [(tmp_path / r / "metrics.jsonl").read_text().splitlines() for r in ("one", "two")]
    assert _steps(tmp_path / "two") == _steps(tmp_path / "one") == [10, 20]
    for a, b in zip(*logs, strict=True):
        a, b = json.loads(a), json.loads(b)
        assert a["episodes"] == b["episodes"] and abs(a["train/loss"] - b["train/loss"]) < 1e-5
    assert sorted(p.name for p in (tmp_path / "two").iterdir()) == ["checkpoints", "config.toml", "metrics.jsonl",
                                                                     "run.json"]
    state = json.loads((latest_checkpoint(tmp_path / "two") / "state.json").read_text())
    assert state["step"] == 20 and state["episodes"] == 660 and state["processes"] == 2


def _children(pid: int) -> list[int]:
    kids = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except (OSError, IndexError):
            continue
        if int(fields[1]) == pid and fields[0] != "Z":
            kids.append(int(stat.parent.name))
    return kids


def _alive(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def _step_of(run: Path) -> int:
    ckpt = latest_checkpoint(run)
    return -1 if ckpt is None else int(ckpt.name[5:])


def test_killed_two_process_run_resumes_on_any_number_of_processes(dataset, tmp_path):
    """1 process trains 30 updates; `apclab train --nproc 2 --resume` goes on and is SIGKILLed at a random moment,
    first its launcher (the ranks must die with it), then one rank (torchrun stops the other); 1 process finishes.
    The weights equal an uninterrupted 1-process run's, no step is logged twice."""
    # 100 updates: rounding differences between 1 and 2 ranks (1e-7 per update: batched products of other sizes,
    # sums in another order) grow, to 1e-6 after 100 updates and past 1e-5 after about 150.
    sets = ["train.episodes=3200", "train.checkpoint_every=5", "train.log_every=5", "train.threads=1"]
    cfg = parse_set(sets, preset("debug"))
    ds = data.load(dataset)
    full = train(ds, cfg, tmp_path / "full").model.state_dict()
    run = tmp_path / "run"
    h = sha256_file(dataset)
    train(ds, cfg, run, stop_after=30, data_hash=h, data_path=str(dataset))
    args = ["train", "--data", str(dataset), "--preset", "debug", "--out", str(run), "--resume", "--nproc", "2"]
    for s in sets:
        args += ["--set", s]
    rng = random.Random(0)
    kills = []
    for attempt in range(2):
        before = _step_of(run)
        proc = subprocess.Popen([sys.executable, "-m", "apclab", *args], stdout=subprocess.DEVNULL,
                                stderr=subprocess.PIPE, text=True, env=ENV)
        deadline = time.monotonic() + TIMEOUT
        while proc.poll() is None and _step_of(run) <= before and time.monotonic() < deadline:
            time.sleep(0.01)  # until the ranks have made progress: a newer checkpoint
        assert proc.poll() is None, proc.communicate()[1][-3000:]
        time.sleep(rng.uniform(0.0, 0.1))
        ranks = _children(proc.pid)
        assert len(ranks) == 2, ranks
        if attempt % 2 == 0:
            proc.kill()  # the launcher: its ranks get SIGKILL from the kernel (PR_SET_PDEATHSIG)
        else:
            os.kill(rng.choice(ranks), signal.SIGKILL)  # one rank: torchrun stops the other and fails
        _, err = proc.communicate(timeout=TIMEOUT)
        assert proc.returncode != 0
        if attempt % 2 == 1:
            assert "was killed by SIGKILL; every rank was stopped" in err.splitlines()[-1], err[-3000:]
        deadline = time.monotonic() + 30
        while any(_alive(p) for p in ranks) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not any(_alive(p) for p in ranks), "a rank outlived its run"
        kills.append(_step_of(run))
    assert kills == sorted(kills) and kills[0] > 30 and kills[-1] < 100, kills
    while _step_of(run) < cfg.train.updates:
        train(ds, cfg, run, resume=True, data_hash=h, data_path=str(dataset))
    assert _max_difference(load_run(run)[0].state_dict(), full) < 1e-5
    steps = _steps(run)
    assert steps == sorted(set(steps)) == _steps(tmp_path / "full")
    assert np.isfinite([json.loads(x)["train/loss"] for x in (run / "metrics.jsonl").read_text().splitlines()]).all()


@pytest.mark.parametrize("argv, message", [
    (["--nproc", "0"], "--nproc: must be >= 1, got 0"),
    (["--nproc", "33"], "33 processes: more than the episodes per update (train.batch_size = 32)"),
    (["--device", "cuda"], "--device cuda: no CUDA device is visible"),
])
def test_train_refuses_a_bad_process_count_or_device(dataset, tmp_path, capsys, argv, message):
    if argv[0] == "--device" and torch.cuda.is_available():
        pytest.skip("a CUDA device is visible")
    code = cli.main(["train", "--data", str(dataset), "--preset", "debug", "--out", str(tmp_path / "r"), *argv])
    err = capsys.readouterr().err
    assert code == 2 and err.startswith(f"apclab: error: {message}") and err.count("\n") == 1, err
    assert not (tmp_path / "r").exists()


def test_train_refuses_before_launching_what_every_rank_would_refuse(dataset, tmp_path, capsys):
    train(data.load(dataset), parse_set(["train.episodes=64"], preset("debug")), tmp_path / "r")
    code = cli.main(["train", "--data", str(dataset), "--preset", "debug", "--out", str(tmp_path / "r"),
                     "--nproc", "2"])
    err = capsys.readouterr().err
    assert code == 2 and "already holds a run" in err and err.count("\n") == 1, err


def test_nproc_must_agree_with_torchrun(dataset, tmp_path, capsys, monkeypatch):
    for k, v in {"RANK": "0", "WORLD_SIZE": "2", "LOCAL_RANK": "0", "LOCAL_WORLD_SIZE": "2",
                 "MASTER_ADDR": "127.0.0.1", "MASTER_PORT": "1"}.items():
        monkeypatch.setenv(k, v)
    code = cli.main(["train", "--data", str(dataset), "--preset", "debug", "--out", str(tmp_path / "r"),
                     "--nproc", "3"])
    err = capsys.readouterr().err
    assert code == 2 and "--nproc 3: this process was started by torchrun with 2 processes per node" in err, err


def _arrays(path: Path) -> dict:
    with np.load(path) as z:
        return {k: z[k] for k in z.files}


@pytest.mark.parametrize("source", [[], ["--world", "WORLD", "--rooms", "ROOMS"]])
def test_collect_with_two_workers_writes_the_one_worker_dataset(tmp_path, source):
    rooms_file = tmp_path / "r.rooms"
    rooms_file.write_text("[a]\n.....\n.#.#.\n.....\n.#.#.\n.....\n\n[b]\n.....\n.....\n..#..\n.....\n.....\n")
    (tmp_path / "w.world").write_text("a b\nb -\n")
    source = [{"WORLD": str(tmp_path / "w.world"), "ROOMS": str(rooms_file)}.get(x, x) for x in source]
    outs = []
    for workers in (1, 2):
        outs.append(tmp_path / f"w{workers}.npz")
        cmd = [sys.executable, "-m", "apclab", "collect", *source, "--episodes", "301", "--length", "7",
               "--seed", "3", "--obs", "position+patch", "--workers", str(workers), "--out", str(outs[-1])]
        subprocess.run(cmd, check=True, capture_output=True, env=ENV, timeout=TIMEOUT)
    a, b = _arrays(outs[0]), _arrays(outs[1])
    assert a.keys() == b.keys() and len(a["labels"]) == 301
    for k in a:
        assert np.array_equal(a[k], b[k]), k
    assert outs[0].read_bytes() == outs[1].read_bytes()


def test_a_part_of_a_dataset_equals_those_episodes_of_the_whole():
    rooms = select_rooms(load_rooms(), INFERENCE_ROOMS, "t")
    whole = collect.rooms(rooms, 100, 6, seed=4, obs="patch")
    parts = [collect.rooms(rooms, 100, 6, seed=4, obs="patch", part=p) for p in collect.split(100, 3)]
    joined = collect.concat(parts)
    for k in ("obs", "actions", "labels", "future_obs", "future_actions"):
        assert np.array_equal(getattr(joined, k), getattr(whole, k)), k
    assert np.array_equal(joined.extra["positions"], whole.extra["positions"])
    assert collect.split(10, 3) == [(0, 3), (3, 7), (7, 10)] and collect.split(2, 5) == [(0, 1), (1, 2)]


def test_gym_collection_with_retries_is_the_same_for_any_number_of_workers():
    """MiniGrid-Empty-5x5: random walks of 2 x 10 steps often reach the goal, so episodes are redrawn."""
    kwargs = {"env_ids": ["MiniGrid-Empty-5x5-v0"], "length": 10, "seed": 5}
    one = collect.in_parts(collect.gym, kwargs, 60, workers=1)
    two = collect.in_parts(collect.gym, kwargs, 60, workers=2, parts=3)
    for k in ("obs", "actions", "labels", "future_obs", "future_actions"):
        assert np.array_equal(getattr(one, k), getattr(two, k)), k
    first_draws = np.random.default_rng(5)
    first_draws.permutation(60)
    drawn = first_draws.integers(0, 7, size=(60, 20))
    retried = (np.concatenate([one.actions, one.future_actions], 1) != drawn).any(1)
    assert 0 < retried.sum() < 60  # some episodes were redrawn, from their own streams


def test_collect_refuses_zero_workers(tmp_path, capsys):
    code = cli.main(["collect", "--episodes", "10", "--length", "3", "--workers", "0", "--out",
                     str(tmp_path / "d.npz")])
    err = capsys.readouterr().err
    assert code == 2 and err == "apclab: error: --workers: must be >= 1, got 0\n"
    assert not (tmp_path / "d.npz").exists()


def test_world_part_equals_the_whole(tmp_path):
    rooms_file = tmp_path / "r.rooms"
    rooms_file.write_text("[a]\n.....\n.#.#.\n.....\n.#.#.\n.....\n\n[b]\n.....\n.....\n..#..\n.....\n.....\n")
    (tmp_path / "w.world").write_text("a b\nb a\n")
    world = load_world(tmp_path / "w.world", load_rooms(rooms_file))
    whole = collect.world(world, 50, 4, seed=2)
    part = collect.world(world, 50, 4, seed=2, part=(20, 37))
    assert np.array_equal(part.obs, whole.obs[20:37]) and np.array_equal(part.labels, whole.labels[20:37])
