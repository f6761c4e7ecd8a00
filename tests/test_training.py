"""Learning (eq. 3-4), checkpoints and resume: the loss falls, a tiny problem is learnt to a threshold,
save -> load keeps predictions, a run stopped or killed and resumed ends bitwise equal to an uninterrupted one."""

import json
import os
import random
import signal
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

from apclab import collect, data
from apclab.checkpoint import latest_checkpoint
from apclab.config import parse_set, preset
from apclab.envs.layouts import INFERENCE_ROOMS, load_rooms, select_rooms
from apclab.errors import ApclabError
from apclab.evaluation import evaluate
from apclab.training import load_run, to_tensors, train


@pytest.fixture(scope="module")
def five_room_walks():
    rooms = select_rooms(load_rooms(), INFERENCE_ROOMS, "t")
    return collect.rooms(rooms, 2000, 5, seed=1), collect.rooms(rooms, 400, 5, seed=2)


def test_debug_training_lowers_the_loss_threefold(five_room_walks, tmp_path):
    ds, _ = five_room_walks
    result = train(ds, preset("debug"), tmp_path / "run")
    assert result.first_loss / result.final_loss > 2.5, (result.first_loss, result.final_loss)


def test_learns_two_small_rooms_to_threshold(tmp_path):
    rooms = select_rooms(load_rooms(), ["ring", "cross"], "t")
    ds, ev = collect.rooms(rooms, 2000, 8, seed=1), collect.rooms(rooms, 400, 8, seed=2)
    cfg = parse_set(["model.hyper_hidden=64"], preset("debug"))
    m = evaluate(train(ds, cfg, tmp_path / "run").model, cfg, ds, ev)
    assert m["bayes_room_accuracy"] == 1.0
    assert m["room_accuracy"] >= 0.95
    assert m["next_state_accuracy"] >= 0.85


def test_identity_init_starts_as_copying(five_room_walks):
    """`model.basis_init = "identity"`: before any update the model predicts the cell it was given (the argmax of
    s_hat is s_t's on every transition); with `random` (the default) it does not."""
    from apclab.models.apc import APC

    walks, _ = five_room_walks
    obs, act = to_tensors(walks)
    cfg = preset("debug")
    torch.manual_seed(0)
    copying = APC(replace(cfg.model, basis_init="identity"), walks.obs_dim, 4)
    pred, _ = copying.predict(torch.zeros(len(obs), cfg.model.d), obs[:, :-1], act)
    assert torch.equal(pred.argmax(-1), obs[:, :-1].argmax(-1))
    pred, _ = APC(cfg.model, walks.obs_dim, 4).predict(torch.zeros(len(obs), cfg.model.d), obs[:, :-1], act)
    assert (pred.argmax(-1) == obs[:, :-1].argmax(-1)).float().mean() < 0.5


def test_same_seed_same_metrics(five_room_walks, tmp_path):
    ds, ev = five_room_walks
    cfg = parse_set(["train.episodes=640"], preset("debug"))
    a = evaluate(train(ds, cfg, tmp_path / "a").model, cfg, ds, ev)
    b = evaluate(train(ds, cfg, tmp_path / "b").model, cfg, ds, ev)
    assert a == b
    c = evaluate(train(ds, parse_set(["train.seed=1"], cfg), tmp_path / "c").model, cfg, ds, ev)
    assert c != a


def test_save_load_gives_identical_predictions(five_room_walks, tmp_path):
    ds, ev = five_room_walks
    cfg = parse_set(["train.episodes=640"], preset("debug"))
    model = train(ds, cfg, tmp_path / "run").model
    loaded, loaded_cfg, state = load_run(tmp_path / "run")
    assert loaded_cfg == cfg and state["obs_dim"] == ds.obs_dim
    obs, act = to_tensors(ev)
    s2 = torch.randn(ev.n_episodes, cfg.model.d)
    with torch.no_grad():
        assert torch.equal(model.predict(s2, obs[:, :-1], act)[0], loaded.predict(s2, obs[:, :-1], act)[0])


def test_stopped_and_resumed_run_equals_uninterrupted(five_room_walks, tmp_path):
    ds, _ = five_room_walks
    cfg = parse_set(["train.episodes=1600", "train.checkpoint_every=7"], preset("debug"))
    full = train(ds, cfg, tmp_path / "full").model.state_dict()
    for _ in range(4):  # stop after 13 updates each time (not a checkpoint multiple), then resume
        result = train(ds, cfg, tmp_path / "parts", resume=True, stop_after=13)
    while result.step < cfg.train.updates:
        result = train(ds, cfg, tmp_path / "parts", resume=True)
    parts = load_run(tmp_path / "parts")[0].state_dict()
    for k in full:
        assert torch.equal(full[k], parts[k]), k
    # and the log: the same lines, the loss of a window cut by a stop summed across it (all but the rate)
    logs = [[{k: v for k, v in json.loads(x).items() if k != "train/episodes_per_s"}
             for x in (tmp_path / d / "metrics.jsonl").read_text().splitlines()] for d in ("full", "parts")]
    assert logs[0] == logs[1] and len(logs[0]) == cfg.train.updates // cfg.train.log_every


def test_existing_run_needs_resume_and_the_same_config(five_room_walks, tmp_path):
    ds, _ = five_room_walks
    cfg = parse_set(["train.episodes=320"], preset("debug"))
    train(ds, cfg, tmp_path / "run")
    with pytest.raises(ApclabError, match="--resume"):
        train(ds, cfg, tmp_path / "run")
    with pytest.raises(ApclabError, match="another config"):
        train(ds, replace(cfg, train=replace(cfg.train, lr=0.01)), tmp_path / "run", resume=True)


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "apclab", *args]


def _weights(run: Path) -> dict:
    return load_file(str(latest_checkpoint(run) / "model.safetensors"))


def test_sigkilled_training_resumes_to_identical_weights(tmp_path):
    """Kill `apclab train` with SIGKILL at random moments, resume each time: same weights, no step twice.

    KILLS attempts are killed at a random moment after they have made progress (a newer checkpoint); the next
    one runs to the end. So the test takes the same number of process starts on a fast machine and a slow one.
    """
    path = tmp_path / "d.npz"
    rooms = select_rooms(load_rooms(), INFERENCE_ROOMS, "t")
    data.save(collect.rooms(rooms, 1000, 5, seed=1), path)
    steps_total = 400
    args = ["train", "--data", str(path), "--preset", "debug", "--set", f"train.episodes={32 * steps_total}",
            "--set", "train.checkpoint_every=7", "--set", "train.log_every=5", "--set", "train.threads=1"]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    subprocess.run(_cli(*args, "--out", str(tmp_path / "full")), check=True, capture_output=True, env=env)
    rng = random.Random(0)
    kills, done, KILLS = 0, -1, 5
    for _attempt in range(KILLS + 1):
        proc = subprocess.Popen(_cli(*args, "--out", str(tmp_path / "killed"), "--resume"),
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)
        if kills < KILLS:  # wait until this attempt has made progress, then kill it at a random moment
            while proc.poll() is None:
                ckpt = latest_checkpoint(tmp_path / "killed")
                if ckpt is not None and int(ckpt.name[5:]) > done:
                    break
                time.sleep(0.01)
            if proc.poll() is None:
                time.sleep(rng.uniform(0.0, 0.3))
                proc.send_signal(signal.SIGKILL)
        proc.wait()
        if proc.returncode == 0:
            break
        kills += 1
        done = int(latest_checkpoint(tmp_path / "killed").name[5:])
    assert proc.returncode == 0 and kills >= 3, (kills, proc.returncode)
    full, killed = _weights(tmp_path / "full"), _weights(tmp_path / "killed")
    for k in full:
        assert torch.equal(full[k], killed[k]), k
    steps = [json.loads(line)["step"] for line in (tmp_path / "killed" / "metrics.jsonl").read_text().splitlines()]
    assert steps == sorted(set(steps)) and steps[-1] == steps_total
    full_steps = [json.loads(x)["step"] for x in (tmp_path / "full" / "metrics.jsonl").read_text().splitlines()]
    assert steps == full_steps
    losses = [[json.loads(x)["train/loss"] for x in (tmp_path / d / "metrics.jsonl").read_text().splitlines()]
              for d in ("full", "killed")]
    assert losses[0] == losses[1]  # a window cut by a kill is summed again from the checkpoint's part of it


def test_tensorboard_event_files_beside_the_jsonl_log(five_room_walks, tmp_path):
    ds, _ = five_room_walks
    cfg = parse_set(["train.episodes=320", "train.tensorboard=true"], preset("debug"))
    train(ds, cfg, tmp_path / "run")
    assert list((tmp_path / "run" / "tensorboard").glob("events.out.tfevents.*"))
    lines = (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()
    assert [json.loads(x)["step"] for x in lines] == [10]
    assert set(json.loads(lines[0])) == {"step", "episodes", "train/loss", "train/episodes_per_s"}


def test_evaluate_with_validation_walks_reports_them_beside_the_test_walks(tiny_run, tmp_path, capsys):
    from apclab.cli import main

    rooms = select_rooms(load_rooms(), INFERENCE_ROOMS, "t")
    data.save(collect.rooms(rooms, 20, 4, seed=5), tmp_path / "test.npz")
    data.save(collect.rooms(rooms, 20, 4, seed=2), tmp_path / "val.npz")
    args = ["evaluate", "--run", str(tiny_run.run), "--data", str(tmp_path / "test.npz"), "--json"]
    assert main(args) == 0
    alone = json.loads(capsys.readouterr().out)
    assert main([*args, "--val-data", str(tmp_path / "val.npz")]) == 0
    both = json.loads(capsys.readouterr().out)
    assert {k: v for k, v in both.items() if not k.startswith("val_")} == alone  # the test metrics are unchanged
    assert main(["evaluate", "--run", str(tiny_run.run), "--data", str(tmp_path / "val.npz"), "--json"]) == 0
    val = json.loads(capsys.readouterr().out)
    shown = {k: val[k] for k in ("room_accuracy", "next_state_accuracy", "bayes_room_accuracy", "n_episodes")}
    assert {k: both[f"val_{k}"] for k in shown} == shown  # and the validation ones are the val set's own
