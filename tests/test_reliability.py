"""Reliability and security (docs/reliability.md): a killed `collect` leaves no dataset that looks complete;
same seed and config give bitwise identical results, with 1 or 2 torch threads; a non-finite s2, loss or weight
stops training at once and keeps the last good checkpoint; nothing a user may have been sent is unpickled.

(The kill-and-resume test of `train` is in test_training.py.)
"""

from __future__ import annotations

import errno
import glob
import hashlib
import json
import os
import pickle
import random
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from apclab import collect, data, runloop, training
from apclab.checkpoint import latest_checkpoint, list_checkpoints
from apclab.cli import main
from apclab.config import parse_set, preset
from apclab.data import DatasetError
from apclab.envs.layouts import INFERENCE_ROOMS, load_rooms, select_rooms
from apclab.evaluation import evaluate
from apclab.training import load_run, train

ROOT = Path(__file__).parents[1]
FIVE = select_rooms(load_rooms(), INFERENCE_ROOMS, "t")


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "apclab", *args]


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


# --- crash safety of collect ----------------------------------------------------------------------------------


def test_sigkilled_collect_leaves_no_dataset_that_looks_complete(tmp_path):
    """SIGKILL `apclab collect` while it walks and while it writes: --out is absent (or still the previous good
    dataset), and a temporary file left behind is refused by `load` and removed by the next write."""
    out = tmp_path / "d.npz"
    rng = random.Random(0)

    def strays() -> list[str]:
        return glob.glob(str(tmp_path / ".d.npz.*.tmp"))

    def killed(seed: int, while_writing: bool) -> None:
        proc = subprocess.Popen(_cli("collect", "--episodes", "40000", "--length", "15", "--seed", str(seed), "--force",
                                     "--out", str(out)), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        before = set(strays())
        deadline = time.monotonic() + 60
        if while_writing:  # the temporary file is there: the dataset is being written
            while not set(strays()) - before and proc.poll() is None and time.monotonic() < deadline:
                time.sleep(0.002)
            time.sleep(rng.uniform(0.0, 0.3))
        else:
            time.sleep(rng.uniform(0.0, 0.35))
        proc.send_signal(signal.SIGKILL)
        assert proc.wait(timeout=60) == -signal.SIGKILL, "collect finished before it was killed"
        if while_writing:
            assert set(strays()) - before, "the kill did not land while the dataset was written"

    def no_complete_stray() -> None:
        for stray in strays():
            with pytest.raises(DatasetError, match="not a readable .npz dataset"):
                data.load(stray)

    for while_writing in (False, False, True, True):  # no dataset yet
        killed(0, while_writing)
        assert not out.exists()
        no_complete_stray()
    subprocess.run(_cli("collect", "--episodes", "40000", "--length", "15", "--out", str(out)), check=True,
                   capture_output=True, timeout=120)
    good = _sha(out)
    assert strays() == []  # the writer removed what the killed ones left
    assert data.load(out).n_episodes == 40000
    for _ in range(3):  # a good dataset there: it survives killed rewrites
        killed(1, while_writing=True)
        assert _sha(out) == good
        no_complete_stray()
    np.testing.assert_array_equal(data.load(out).obs, collect.rooms(FIVE, 40000, 15, seed=0).obs)


def test_dataset_file_gets_the_usual_mode(tmp_path):
    """Written through a temporary file, a dataset still gets the mode `open` gives (not mkstemp's 0600)."""
    data.save(collect.rooms(FIVE, 5, 2), tmp_path / "d.npz")
    (tmp_path / "plain").write_bytes(b"")
    assert (tmp_path / "d.npz").stat().st_mode == (tmp_path / "plain").stat().st_mode


# --- determinism ----------------------------------------------------------------------------------------------

# The keys of an experiment's metrics.json that measure time, not results: the only ones allowed to differ.
TIMING_KEYS = {"train_tau10_seconds"}


def test_experiment_twice_gives_bitwise_identical_metrics(tmp_path, capsys):
    for name in ("a", "b"):
        assert main(["experiment", "clusters", "--preset", "debug", "--out", str(tmp_path / name)]) == 0
    capsys.readouterr()
    a, b = (json.loads((tmp_path / n / "metrics.json").read_text()) for n in ("a", "b"))
    assert TIMING_KEYS <= set(a) and set(a) == set(b)
    assert {k for k in a if a[k] != b[k]} <= TIMING_KEYS
    text = [(tmp_path / n / "metrics.json").read_text() for n in ("a", "b")]
    drop = re.compile(rf'^ "({"|".join(TIMING_KEYS)})": .*\n', re.M)
    assert drop.sub("", text[0]) == drop.sub("", text[1])  # the file itself, bit for bit
    assert a["room_accuracy"] > 0.3  # it learnt something: equal is not trivially equal
    wa, wb = (load_file(str(latest_checkpoint(tmp_path / n / "runs" / "tau10") / "model.safetensors"))
              for n in ("a", "b"))
    assert all(torch.equal(wa[k], wb[k]) for k in wa)


@pytest.mark.parametrize("variant", ["basis", "rnn"])
def test_one_and_two_threads_train_bitwise_identical(variant, tmp_path):
    """The paper's model size (its matrix products are large enough for torch to split them over threads)."""
    ds, ev = collect.rooms(FIVE, 500, 5, seed=1), collect.rooms(FIVE, 100, 5, seed=2)
    before = torch.get_num_threads()
    results = {}
    try:
        for threads in (1, 2):
            cfg = parse_set([f"model.variant={variant}", "train.episodes=128", f"train.threads={threads}"],
                            preset("paper"))
            model = train(ds, cfg, tmp_path / f"t{threads}").model
            assert torch.get_num_threads() == threads
            results[threads] = (model.state_dict(), evaluate(model, cfg, ds, ev),
                                (tmp_path / f"t{threads}" / "metrics.jsonl").read_text().splitlines())
    finally:
        torch.set_num_threads(before)
    (w1, m1, log1), (w2, m2, log2) = results[1], results[2]
    assert all(torch.equal(w1[k], w2[k]) for k in w1)
    assert m1 == m2
    # the log's lines agree but for the speed, which is timing
    strip = [[{k: v for k, v in json.loads(x).items() if k != "train/episodes_per_s"} for x in log]
             for log in (log1, log2)]
    assert strip[0] == strip[1] and len(strip[0]) == 1


# --- numerical faults -----------------------------------------------------------------------------------------


@pytest.fixture()
def run_dir(tmp_path, monkeypatch):
    """A dataset `d.npz` in the working directory; runs go to `run` (relative, so messages are exact)."""
    data.save(collect.rooms(FIVE, 400, 5, seed=1), tmp_path / "d.npz")
    monkeypatch.chdir(tmp_path)
    return tmp_path


# The messages of docs/errors.md's "Faults during a run" (test_docs_list_the_fault_messages keeps them there).
FAULTS = {
    "s2": "train: s2 became non-finite (in 3 of 32 episodes) at update 12; stopped, last good checkpoint "
          "run/checkpoints/step-00000010 kept",
    "loss": "train: loss became inf at update 13; stopped, last good checkpoint run/checkpoints/step-00000010 kept",
    "weights": "train: weights became non-finite (transition.M) at update 10; stopped, last good checkpoint "
               "run/checkpoints/step-00000005 kept",
    "first": "train: s2 became non-finite (in 32 of 32 episodes) at update 1; stopped, no checkpoint was written yet",
    "disk full": "d.npz: cannot write (No space left on device)",
    "io": "run/checkpoints/step-00000010: the disk is full (no space left on device); what was complete before is "
          "kept: free space or move the directory to a larger disk, then run the command again (train: with "
          "--resume)",
}


def test_docs_list_the_fault_messages():
    page = (ROOT / "docs" / "errors.md").read_text()
    for message in FAULTS.values():
        assert f"`{message}`" in page, message


TRAIN = ["train", "--data", "d.npz", "--preset", "debug", "--set", "train.episodes=640",
         "--set", "train.checkpoint_every=5", "--out", "run"]


def _fails(capsys, argv: list[str]) -> str:
    capsys.readouterr()
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err
    errors = [x for x in re.split(r"[\r\n]", err) if x.startswith("apclab: error:")]
    assert len(errors) == 1 and err.rstrip("\n").endswith(errors[0]), err  # the progress bar, then the error
    return errors[0]


def _finite_checkpoint_equals_clean_run(tmp_path: Path, step: int) -> None:
    """The checkpoint kept loads, is finite and equals that of an uninterrupted run at the same step."""
    model, _, state = load_run(tmp_path / "run")
    assert state["step"] == step
    assert all(torch.isfinite(p).all() for p in model.parameters())
    cfg = parse_set(["train.episodes=640", "train.checkpoint_every=5"], preset("debug"))
    clean = train(data.load(tmp_path / "d.npz"), cfg, tmp_path / "clean", stop_after=step).model.state_dict()
    assert all(torch.equal(clean[k], v) for k, v in model.state_dict().items())


def _inject_on_update(monkeypatch, name: str, update: int, spoil) -> None:
    """Replace `training.<name>` by a wrapper that spoils its result on the `update`-th call."""
    real = getattr(training, name)
    calls = [0]

    def wrapper(*args, **kwargs):
        calls[0] += 1
        result = real(*args, **kwargs)
        return spoil(result, *args) if calls[0] == update else result

    monkeypatch.setattr(training, name, wrapper)


def test_nan_s2_stops_training_and_keeps_last_good_checkpoint(run_dir, monkeypatch, capsys):
    def spoil(s2, *args):
        s2 = s2.clone()
        s2[[1, 4, 9], 0] = float("nan")
        return s2

    _inject_on_update(monkeypatch, "infer", 12, spoil)
    assert _fails(capsys, TRAIN) == "apclab: error: " + FAULTS["s2"]
    assert [p.name for p in list_checkpoints(run_dir / "run")] == ["step-00000005", "step-00000010"]
    _finite_checkpoint_equals_clean_run(run_dir, 10)
    monkeypatch.undo()  # the fault gone, the run resumes from its last good checkpoint to the end
    monkeypatch.chdir(run_dir)
    assert main([*TRAIN, "--resume"]) == 0
    assert load_run(run_dir / "run")[2]["step"] == 20


def test_infinite_loss_stops_training(run_dir, monkeypatch, capsys):
    _inject_on_update(monkeypatch, "learning_loss", 13, lambda loss, *args: loss * float("inf"))
    assert _fails(capsys, TRAIN) == "apclab: error: " + FAULTS["loss"]
    _finite_checkpoint_equals_clean_run(run_dir, 10)
    logged = [json.loads(x) for x in (run_dir / "run" / "metrics.jsonl").read_text().splitlines()]
    assert [x["step"] for x in logged] == [10] and np.isfinite(logged[0]["train/loss"])  # debug logs every 10


def test_non_finite_weights_never_reach_a_checkpoint(run_dir, monkeypatch, capsys):
    """An infinite gradient can spoil the weights after a finite loss: the checkpoint of that update is refused."""

    def spoil(result, model, *args):
        with torch.no_grad():
            model.transition.M[0, 0, 0, 0] = float("inf")
        return result

    _inject_on_update(monkeypatch, "train_step", 10, spoil)
    assert _fails(capsys, TRAIN) == "apclab: error: " + FAULTS["weights"]
    assert latest_checkpoint(run_dir / "run").name == "step-00000005"
    _finite_checkpoint_equals_clean_run(run_dir, 5)


def test_overflowing_dataset_stops_a_real_process_with_exit_status_2(tmp_path):
    """No mock: observations of 1e20 (finite) overflow float32 in the squared errors; `apclab train` stops at
    update 1 with one line and exit status 2."""
    ds = collect.rooms(FIVE, 100, 4, seed=1)
    ds.obs = ds.obs.astype(np.float32) * np.float32(1e20)
    ds.future_obs = None
    ds.future_actions = None
    data.save(ds, tmp_path / "big.npz")
    proc = subprocess.run(_cli("train", "--data", "big.npz", "--preset", "debug", "--out", "run"), cwd=tmp_path,
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr
    # inference meets the overflow first: its gradient on s2 is infinite
    assert proc.stderr.rstrip("\n").split("\n")[-1] == "apclab: error: " + FAULTS["first"]
    assert not (tmp_path / "run").exists()  # nothing kept: no config.toml, run.json or log of a run that never was


def test_disk_full_while_writing_a_dataset_leaves_nothing(tmp_path, monkeypatch, capsys):
    def full(*args, **kwargs):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(np, "savez_compressed", full)
    assert _fails(capsys, ["collect", "--episodes", "5", "--length", "3", "--out", "d.npz"]) == (
        "apclab: error: " + FAULTS["disk full"])
    assert list(tmp_path.iterdir()) == []


def test_io_fault_during_training_is_one_line(run_dir, monkeypatch, capsys):
    """An OSError no check foresaw (here: the disk fills while a checkpoint is written) still ends in one line."""
    real = runloop.save_checkpoint

    def save(run, step, *args):
        if step == 10:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(run / "checkpoints" / "step-00000010"))
        return real(run, step, *args)

    monkeypatch.setattr(runloop, "save_checkpoint", save)
    assert _fails(capsys, TRAIN) == "apclab: error: " + FAULTS["io"]
    assert latest_checkpoint(run_dir / "run").name == "step-00000005"


# --- unsafe loading -------------------------------------------------------------------------------------------


class Boom:
    """Unpickling this creates a marker file: proof that something unpickled it."""

    def __init__(self, marker: str):
        self.marker = marker

    def __reduce__(self):
        return (open, (self.marker, "w"))


def _torch_save_bytes(obj) -> bytes:
    import io

    buf = io.BytesIO()
    torch.save(obj, buf)
    return buf.getvalue()


@pytest.mark.parametrize("fmt", ["pickle", "torch.save"])
@pytest.mark.parametrize("command", ["evaluate", "resume"])
def test_pickle_in_place_of_weights_is_refused_not_run(tiny_run, tmp_path, fmt, command, capsys):
    import shutil

    run = tmp_path / "run"
    shutil.copytree(tiny_run.run, run)
    for older in sorted((run / "checkpoints").iterdir())[:-1]:  # no valid checkpoint to fall back to
        shutil.rmtree(older)
    marker = tmp_path / "unpickled"
    payload = {"weights": Boom(str(marker))}
    evil = pickle.dumps(payload) if fmt == "pickle" else _torch_save_bytes(payload)
    ckpt = latest_checkpoint(run)
    (ckpt / "model.safetensors").write_bytes(evil)
    argv = (["evaluate", "--run", str(run), "--data", str(tiny_run.data)] if command == "evaluate" else
            ["train", "--data", str(tiny_run.data), "--preset", "debug", "--set", "train.episodes=64",
             "--set", "train.checkpoint_every=1", "--out", str(run), "--resume"])
    assert _fails(capsys, argv).startswith(
        f"apclab: error: {ckpt}/model.safetensors: not a readable safetensors file (")
    assert not marker.exists()
    # the payload is live: unpickled, it does create its marker
    if fmt == "pickle":
        pickle.loads(evil)
    else:
        import io

        torch.load(io.BytesIO(evil), weights_only=False)
    assert marker.exists()


def test_weights_under_another_name_are_not_looked_at(tiny_run, tmp_path, capsys):
    """A checkpoint with `model.pt` (a pickle) and no model.safetensors: refused as missing; nothing unpickled."""
    import shutil

    run = tmp_path / "run"
    shutil.copytree(tiny_run.run, run)
    for older in sorted((run / "checkpoints").iterdir())[:-1]:  # no valid checkpoint to fall back to
        shutil.rmtree(older)
    marker = tmp_path / "unpickled"
    ckpt = latest_checkpoint(run)
    (ckpt / "model.safetensors").unlink()
    (ckpt / "model.pt").write_bytes(pickle.dumps(Boom(str(marker))))
    capsys.readouterr()
    assert main(["evaluate", "--run", str(run), "--data", str(tiny_run.data)]) == 2
    assert capsys.readouterr().err == f"apclab: error: {ckpt}/model.safetensors: missing\n"
    assert not marker.exists()


UNSAFE = re.compile(r"\bimport pickle\b|\bfrom pickle\b|\bpickle\.\w+\(|\bcloudpickle\b|\bdill\b|\bjoblib\b"
                    r"|\bshelve\b|\bmarshal\.load|torch\.load\(|allow_pickle\s*=\s*True|weights_only\s*=\s*False")


def test_no_pickle_anywhere_a_file_is_read():
    """The library never unpickles: no pickle-family module, no torch.load, every np.load with allow_pickle=False."""
    sources = sorted((ROOT / "src" / "apclab").rglob("*.py"))
    assert len(sources) > 20
    for path in sources:
        text = path.read_text()
        hits = [m.group(0) for m in UNSAFE.finditer(text)]
        assert not hits, f"{path}: {hits}"
        for call in re.finditer(r"np\.load\(", text):
            args = _call_arguments(text, call.end())
            assert "allow_pickle=False" in args, f"{path}: np.load({args}) without allow_pickle=False"


def _call_arguments(text: str, start: int) -> str:
    """The text between the `(` just before `start` and its matching `)`."""
    depth = 1
    for i in range(start, len(text)):
        depth += {"(": 1, ")": -1}.get(text[i], 0)
        if depth == 0:
            return text[start:i]
    raise AssertionError("unbalanced call")


def test_a_waiting_run_lock_blocks_until_the_holder_ends(tmp_path):
    """RunLock(wait=True) (a model shared between experiments) waits for the holder instead of refusing."""
    import threading

    from apclab.runloop import RunLock

    events = []
    holder = RunLock(tmp_path)
    holder.__enter__()

    def waiter():
        with RunLock(tmp_path, wait=True):
            events.append("waiter")

    t = threading.Thread(target=waiter)
    t.start()
    t.join(timeout=0.5)
    assert t.is_alive() and events == []  # blocked while the holder holds it
    events.append("holder ends")
    holder.__exit__(None, None, None)
    t.join(timeout=10)
    assert not t.is_alive() and events == ["holder ends", "waiter"]
    from apclab.errors import ApclabError

    with pytest.raises(ApclabError, match="another apclab process"), RunLock(tmp_path), RunLock(tmp_path):
        pass


def test_a_log_line_cut_short_does_not_block_resume(tiny_run, tmp_path, monkeypatch, capsys):
    """A crash in the middle of writing metrics.jsonl leaves half a line; a hand-edited log may hold anything.
    The checkpoint is what a run resumes from: --resume drops the unreadable lines and goes on."""
    import shutil

    shutil.copy(tiny_run.data, tmp_path / "d.npz")
    shutil.copytree(tiny_run.run, tmp_path / "run")
    shutil.rmtree(tmp_path / "run" / "checkpoints" / "step-00000002")  # resume from update 1
    log = tmp_path / "run" / "metrics.jsonl"
    log.write_text(log.read_text() + '{"step": 2, "train/lo\nnot json\n{"no_step": 1}\n')
    monkeypatch.chdir(tmp_path)
    assert main(["train", "--data", "d.npz", "--preset", "debug", "--set", "train.episodes=64", "--set",
                 "train.checkpoint_every=1", "--out", "run", "--resume"]) == 0
    steps = [json.loads(line)["step"] for line in log.read_text().splitlines()]
    assert steps == sorted(set(steps)) and steps[-1] == 2
