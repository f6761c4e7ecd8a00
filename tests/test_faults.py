"""Faults from outside the process (docs/reliability.md): a second trainer on one run directory, SIGTERM and
SIGINT, a damaged newest checkpoint, a finished run resumed, a state.json with a bad step, an empty dataset."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from apclab import collect, data
from apclab.checkpoint import latest_checkpoint
from apclab.cli import main

ARGS = ["--preset", "debug", "--set", "train.threads=1", "--set", "train.checkpoint_every=5"]


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-m", "apclab", *args]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory, five_rooms) -> Path:
    path = tmp_path_factory.mktemp("faults") / "d.npz"
    data.save(collect.rooms(five_rooms, 300, 5, seed=1), path)
    return path


def _train(dataset: Path, out: Path, *more: str) -> list[str]:
    return _cli("train", "--data", str(dataset), *ARGS, *more, "--out", str(out))


def _wait_for_checkpoint(out: Path, proc: subprocess.Popen, timeout: float = 120.0) -> None:
    t0 = time.monotonic()
    while latest_checkpoint(out) is None and proc.poll() is None and time.monotonic() - t0 < timeout:
        time.sleep(0.02)


def test_a_second_trainer_on_the_same_directory_is_refused_naming_the_first(dataset, tmp_path):
    out = tmp_path / "run"
    first = subprocess.Popen(_train(dataset, out, "--set", "train.episodes=64000"), stdout=subprocess.DEVNULL,
                             stderr=subprocess.DEVNULL, env={**os.environ, "OMP_NUM_THREADS": "1"})
    try:
        _wait_for_checkpoint(out, first)
        assert first.poll() is None, "the first trainer ended before the second could be tried"
        t0 = time.monotonic()
        second = subprocess.run(_train(dataset, out, "--set", "train.episodes=64000", "--resume"),
                                capture_output=True, text=True)
        assert second.returncode == 2
        assert second.stderr == (f"apclab: error: {out}: another apclab process (pid {first.pid}) is training "
                                 f"into this run directory; wait for it to end or choose another --out\n")
        assert time.monotonic() - t0 < 30  # refused at once (most of this is the interpreter starting)
    finally:
        first.kill()
        first.wait()
    # the killed trainer's lock does not block a resume: the next refusal is the config check behind the lock
    done = subprocess.run(_train(dataset, out, "--set", "train.episodes=640", "--resume"), capture_output=True,
                          text=True)
    assert done.returncode == 2 and "another apclab process" not in done.stderr
    assert "the run was made with another config" in done.stderr


SIGNAL_RUN = ("--set", "train.episodes=32000", "--set", "train.checkpoint_every=400")  # 1,000 updates


@pytest.fixture(scope="module")
def uninterrupted(dataset, tmp_path_factory) -> Path:
    """The run the interrupted ones must end equal to (shared by both signals)."""
    full = tmp_path_factory.mktemp("full") / "run"
    subprocess.run(_train(dataset, full, *SIGNAL_RUN), check=True, capture_output=True,
                   env={**os.environ, "OMP_NUM_THREADS": "1"})
    return full


@pytest.mark.xdist_group("uninterrupted")  # one worker trains the shared run (make test: --dist loadgroup)
@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT])
def test_a_signal_leaves_a_checkpoint_at_the_update_reached_and_resume_matches(dataset, tmp_path, signum,
                                                                              uninterrupted):
    full, cut = uninterrupted, tmp_path / "cut"
    more = SIGNAL_RUN
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.Popen(_train(dataset, cut, *more), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, env=env)
    t0 = time.monotonic()
    while not (cut / "metrics.jsonl").exists() and proc.poll() is None and time.monotonic() - t0 < 120:
        time.sleep(0.02)
    time.sleep(0.3)
    proc.send_signal(signum)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 128 + signum, err
    ckpt = latest_checkpoint(cut)
    step = int(ckpt.name.removeprefix("step-"))
    assert 0 < step < 1000 and step % 400 != 0  # written at the update it had reached, not at a scheduled one
    name = signal.Signals(signum).name
    assert err.strip().splitlines()[-1] == (f"apclab: train: stopped by {name} at update {step} of 1000; "
                                            f"checkpoint {ckpt} kept; continue with the same command and --resume")
    resumed = subprocess.run(_train(dataset, cut, *more, "--resume"), capture_output=True, env=env)
    assert resumed.returncode == 0
    a, b = (load_file(str(latest_checkpoint(d) / "model.safetensors")) for d in (full, cut))
    assert all(torch.equal(a[k], b[k]) for k in a)
    steps = [json.loads(x)["step"] for x in (cut / "metrics.jsonl").read_text().splitlines()]
    assert steps == sorted(set(steps)) and steps[-1] == 1000


def test_a_damaged_newest_checkpoint_is_passed_over_with_a_warning(dataset, tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["train", "--data", str(dataset), *ARGS, "--set", "train.episodes=320", "--out", str(out)]) == 0
    newest = latest_checkpoint(out)  # step-00000010; step-00000005 before it
    weights = newest / "model.safetensors"
    weights.write_bytes(weights.read_bytes()[:100])
    capsys.readouterr()
    assert main(["evaluate", "--run", str(out), "--data", str(dataset), "--json"]) == 0
    captured = capsys.readouterr()
    warning = captured.err.strip().splitlines()
    assert len(warning) == 1 and warning[0].startswith(f"apclab: warning: {weights}: not a readable safetensors")
    assert warning[0].endswith("; passed over for the checkpoint before it")
    assert json.loads(captured.out)["n_episodes"] == 300
    # --resume continues from step 5 and rewrites step 10 whole
    assert main(["train", "--data", str(dataset), *ARGS, "--set", "train.episodes=320", "--out", str(out),
                 "--resume"]) == 0
    assert load_file(str(weights))  # readable again
    # with the older one damaged too, nothing is loaded
    for ckpt in (out / "checkpoints").iterdir():
        (ckpt / "state.json").write_text("{")
    capsys.readouterr()
    assert main(["evaluate", "--run", str(out), "--data", str(dataset)]) == 2
    assert capsys.readouterr().err.startswith(f"apclab: error: {out}: no valid checkpoint (")


def test_resuming_a_finished_run_changes_nothing(dataset, tmp_path, capsys):
    out = tmp_path / "run"
    argv = ["train", "--data", str(dataset), *ARGS, "--set", "train.episodes=320", "--out", str(out)]
    assert main(argv) == 0
    before = {p: p.read_bytes() for p in out.rglob("*") if p.is_file()}
    capsys.readouterr()
    assert main([*argv, "--resume"]) == 0
    assert capsys.readouterr().out == f"{out}: the run is already complete (update 10 of 10); nothing was changed\n"
    assert {p: p.read_bytes() for p in out.rglob("*") if p.is_file()} == before


@pytest.mark.parametrize("step", [-5, "abc", 3.5, True])
def test_a_state_json_with_a_bad_step_is_refused_and_the_log_is_kept(dataset, tmp_path, capsys, step):
    out = tmp_path / "run"
    argv = ["train", "--data", str(dataset), *ARGS, "--set", "train.episodes=640", "--out", str(out)]
    assert main([*argv, "--set", "train.checkpoint_every=20"]) == 0  # one checkpoint, at update 20
    ckpt = latest_checkpoint(out)
    state = json.loads((ckpt / "state.json").read_text())
    (ckpt / "state.json").write_text(json.dumps({**state, "step": step}))
    log = (out / "metrics.jsonl").read_text()
    capsys.readouterr()
    assert main([*argv, "--set", "train.checkpoint_every=20", "--resume"]) == 2
    assert capsys.readouterr().err == (f"apclab: error: {ckpt}/state.json: step must be an integer >= 0, got "
                                       f"{step!r}\n")
    assert (out / "metrics.jsonl").read_text() == log  # the run's log is intact


def test_a_dataset_with_no_episodes_is_refused(tmp_path, capsys, five_rooms):
    ds = collect.rooms(five_rooms, 5, 3, seed=0)
    arrays = {"obs": ds.obs[:0], "actions": ds.actions[:0], "labels": ds.labels[:0],
              "label_names": np.array(ds.label_names), "meta": np.array(json.dumps(ds.meta))}
    np.savez(tmp_path / "empty.npz", **arrays)
    assert main(["train", "--data", str(tmp_path / "empty.npz"), "--preset", "debug", "--out",
                 str(tmp_path / "run")]) == 2
    assert capsys.readouterr().err == (f"apclab: error: {tmp_path / 'empty.npz'}: holds no episodes (obs has shape "
                                       f"(0, 4, 25)); collect at least one\n")
    assert not (tmp_path / "run").exists()


def test_the_lock_file_is_gone_after_a_run(dataset, tmp_path):
    out = tmp_path / "run"
    assert main(["train", "--data", str(dataset), *ARGS, "--set", "train.episodes=64", "--out", str(out)]) == 0
    assert not (out / ".lock").exists()
    shutil.rmtree(out)


def test_a_rooms_file_with_a_utf8_bom_reads_as_without(tmp_path):
    from apclab.envs.layouts import load_rooms

    text = "[a]\n...\n.#.\n...\n"
    (tmp_path / "plain.rooms").write_text(text, encoding="utf-8")
    (tmp_path / "bom.rooms").write_bytes(b"\xef\xbb\xbf" + text.encode())
    assert load_rooms(tmp_path / "bom.rooms") == load_rooms(tmp_path / "plain.rooms")


def test_evaluating_on_contexts_never_trained_on_warns_that_room_accuracy_is_null(tiny_run, tmp_path, capsys):
    from apclab.envs.layouts import load_rooms

    office = list(load_rooms(None, builtin="office.rooms").values())
    data.save(collect.rooms(office, 20, 4, seed=3), tmp_path / "office.npz")
    capsys.readouterr()
    assert main(["evaluate", "--run", str(tiny_run.run), "--data", str(tmp_path / "office.npz"), "--json"]) == 0
    out = capsys.readouterr()
    assert out.err.strip() == ("apclab: warning: evaluate: none of the dataset's contexts (corridor, kitchenette, "
                               "lobby, meeting, storage) was trained on; room_accuracy is null (the other metrics "
                               "hold)")
    assert json.loads(out.out)["room_accuracy"] is None


def test_an_npz_given_as_a_frames_dataset_is_named_for_what_it_is(tmp_path):
    from apclab.vision.frames import FramesError, open_frames

    (tmp_path / "d.npz").write_bytes(b"PK\x03\x04")
    with pytest.raises(FramesError, match=r"d.npz: a file, not a frames dataset \(a directory with dataset.json\)"):
        open_frames(tmp_path / "d.npz")


def _mount_tmpfs(path: Path, size: str) -> bool:
    path.mkdir()
    return subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)],
                          capture_output=True).returncode == 0


def test_a_full_disk_stops_training_in_one_line_and_resume_elsewhere_is_exact(dataset, tmp_path):
    """A tmpfs that holds two debug checkpoints (about 270 KiB each) but not three: the third cannot be written."""
    disk = tmp_path / "small-disk"
    if not _mount_tmpfs(disk, "600k"):
        pytest.skip("cannot mount a tmpfs here (needs root and a kernel that allows it)")
    try:
        argv = ["--set", "train.episodes=3200", "--set", "train.checkpoint_every=10"]
        full = subprocess.run(_train(dataset, disk / "run", *argv), capture_output=True, text=True)
        assert full.returncode == 2, full.stderr
        line = full.stderr.strip().splitlines()[-1]
        assert line.startswith(f"apclab: error: {disk / 'run' / 'checkpoints'}/step-") and "the disk is full" in line
        names = sorted(p.name for p in (disk / "run" / "checkpoints").iterdir())
        assert names == ["step-00000010", "step-00000020"]  # only complete checkpoints, no temporary one
        moved = tmp_path / "big-disk-run"
        shutil.copytree(disk / "run", moved)
    finally:
        subprocess.run(["umount", str(disk)], check=False)
    assert subprocess.run(_train(dataset, moved, *argv, "--resume"), capture_output=True).returncode == 0
    subprocess.run(_train(dataset, tmp_path / "whole", *argv), check=True, capture_output=True)
    a, b = (load_file(str(latest_checkpoint(d) / "model.safetensors")) for d in (moved, tmp_path / "whole"))
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_reproduce_refuses_a_second_run_on_its_directory(tmp_path):
    from apclab.errors import ApclabError
    from apclab.reproduce import reproduce
    from apclab.runloop import RunLock

    out = tmp_path / "out"
    out.mkdir()
    with RunLock(out, "running reproduce into this directory"):  # what a live reproduce holds
        with pytest.raises(ApclabError, match=rf"^{out}: another apclab process \(pid {os.getpid()}\) is running "
                                              r"reproduce into this directory; wait for it to end"):
            reproduce(out, "debug", ["sweep-length"])
    assert not (out / "sweep-length").exists()


def test_sigterm_during_reproduce_keeps_the_experiment_resumable(tmp_path):
    """SIGTERM while an experiment trains: its checkpoint is written, its stamp stays `running`, the report says
    interrupted, and the next run continues it in place and finishes it."""
    out = tmp_path / "out"
    cmd = _cli("reproduce", "--preset", "debug", "--only", "clusters", "--out", str(out))
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "OMP_NUM_THREADS": "1"})
    runs = out / "clusters" / "runs" / "tau10"
    _wait_for_checkpoint(runs, proc)
    assert proc.poll() is None, "clusters finished before it could be interrupted"
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 128 + signal.SIGTERM, err  # 143, as a scheduler expects
    assert err.rstrip("\n").split("\n")[-1] == "apclab: interrupted by SIGTERM"
    stamp = json.loads((out / "clusters" / "stamp.json").read_text())
    assert stamp["status"] == "running"
    assert 'class="status status-failed">interrupted' in (out / "index.html").read_text()
    again = subprocess.run(cmd, capture_output=True, text=True)
    assert again.returncode == 0, again.stderr
    stamp = json.loads((out / "clusters" / "stamp.json").read_text())
    assert stamp["status"] == "ok" and stamp["resumed"] is True


def test_a_model_too_large_for_memory_is_refused_before_it_is_built():
    from apclab.config import preset
    from apclab.errors import ApclabError
    from apclab.training import build

    with pytest.raises(ApclabError, match=r"^model: the basis transition \(model.n_basis 32 x 4 actions x 40000 x "
                                          r"40000 values per observation\) needs about 3051.8 GiB"):
        build(preset("small"), 40_000, 4)  # a 200x200 room, one-hot positions
    model, _ = build(preset("small"), 25, 4)  # a 5x5 room still builds
    assert model.obs_dim == 25


def test_inputs_on_a_read_only_filesystem_are_read_and_evaluated(tiny_run, tmp_path):
    """A dataset, a rooms file and a run directory on a read-only mount: evaluate and collect read them and write
    nothing beside them (the directory is bind-mounted read-only over itself)."""
    ro = tmp_path / "ro"
    ro.mkdir()
    shutil.copy(tiny_run.data, ro / "d.npz")
    shutil.copytree(tiny_run.run, ro / "run")
    for ckpt in (ro / "run" / "checkpoints").iterdir():  # the run's training dataset is the copy
        state = json.loads((ckpt / "state.json").read_text())
        (ckpt / "state.json").write_text(json.dumps({**state, "dataset_path": str(ro / "d.npz")}))
    (ro / "a.rooms").write_text("[a]\n...\n.#.\n...\n")
    if subprocess.run(["mount", "--bind", str(ro), str(ro)], capture_output=True).returncode != 0:
        pytest.skip("cannot bind-mount here")
    try:
        if subprocess.run(["mount", "-o", "remount,ro,bind", str(ro)], capture_output=True).returncode != 0:
            pytest.skip("cannot remount read-only here")
        with pytest.raises(OSError):
            (ro / "probe").write_text("x")
        ev = subprocess.run(_cli("evaluate", "--run", str(ro / "run"), "--data", str(ro / "d.npz"), "--json"),
                            capture_output=True, text=True)
        assert ev.returncode == 0, ev.stderr
        assert json.loads(ev.stdout)["n_episodes"] == 20
        co = subprocess.run(_cli("collect", "--rooms", str(ro / "a.rooms"), "--episodes", "5", "--length", "3",
                                 "--out", str(tmp_path / "out.npz")), capture_output=True, text=True)
        assert co.returncode == 0, co.stderr
    finally:
        subprocess.run(["umount", str(ro)], check=False)


def test_a_full_disk_during_collect_keeps_the_previous_dataset(tmp_path):
    disk = tmp_path / "small-disk"
    if not _mount_tmpfs(disk, "300k"):
        pytest.skip("cannot mount a tmpfs here (needs root and a kernel that allows it)")
    try:
        out = disk / "d.npz"
        small = subprocess.run(_cli("collect", "--episodes", "50", "--length", "4", "--seed", "1", "--out", str(out)),
                               capture_output=True, text=True)
        assert small.returncode == 0, small.stderr
        before = out.read_bytes()
        big = subprocess.run(_cli("collect", "--episodes", "20000", "--length", "15", "--out", str(out), "--force"),
                             capture_output=True, text=True)
        assert big.returncode == 2
        assert big.stderr.strip().splitlines()[-1] == f"apclab: error: {out}: cannot write (No space left on device)"
        assert out.read_bytes() == before and data.load(out).n_episodes == 50  # the previous dataset, intact
        assert sorted(p.name for p in disk.iterdir()) == ["d.npz"]  # no temporary file left behind
    finally:
        subprocess.run(["umount", str(disk)], check=False)


def test_sigterm_during_reproduce_with_jobs_stops_every_worker_and_the_rerun_continues(tmp_path):
    """`--jobs 2`: the SIGTERM a scheduler sends the main process is handed on to the workers; each experiment that
    was training checkpoints and keeps its `running` stamp; reproduce exits 143 within seconds; the rerun finishes
    them in place."""
    out = tmp_path / "out"
    cmd = _cli("reproduce", "--preset", "debug", "--only", "clusters", "one-shot", "--jobs", "2",
               "--out", str(out))
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    runs = out / "clusters" / "runs" / "tau10"
    _wait_for_checkpoint(runs, proc, timeout=180)
    assert proc.poll() is None, "clusters finished before it could be interrupted"
    proc.send_signal(signal.SIGTERM)
    t0 = time.monotonic()
    _, err = proc.communicate(timeout=120)
    assert time.monotonic() - t0 < 30, "the workers were waited for, not stopped"
    assert proc.returncode == 128 + signal.SIGTERM, err
    assert json.loads((out / "clusters" / "stamp.json").read_text())["status"] == "running"
    assert latest_checkpoint(runs) is not None
    again = subprocess.run(cmd, capture_output=True, text=True)
    assert again.returncode == 0, again.stderr
    stamps = {n: json.loads((out / n / "stamp.json").read_text()) for n in ("clusters", "one-shot")}
    assert all(st["status"] == "ok" for st in stamps.values())
    assert stamps["clusters"]["resumed"] is True


def test_a_full_disk_during_reproduce_is_one_line_and_the_rerun_on_a_larger_disk_continues(tmp_path):
    """A 400 KiB tmpfs holds one debug checkpoint (272 KiB) of `clusters` but not two: exit 2 with the disk-full
    line; only complete files, no temporary one; the experiment's stamp stays `running`; moved to a larger disk,
    the rerun continues it in place and finishes."""
    disk = tmp_path / "small-disk"
    if not _mount_tmpfs(disk, "400k"):
        pytest.skip("cannot mount a tmpfs here (needs root and a kernel that allows it)")
    cmd = ("reproduce", "--preset", "debug", "--only", "clusters", "--out")
    try:
        full = subprocess.run(_cli(*cmd, str(disk / "out")), capture_output=True, text=True)
        assert full.returncode == 2, full.stderr
        line = full.stderr.strip().splitlines()[-1]
        assert line.startswith(f"apclab: error: {disk / 'out' / 'clusters' / 'runs' / 'tau10' / 'checkpoints'}/step-")
        assert "the disk is full" in line
        left = [p for p in disk.rglob(".*") if p != disk / "out" / ".models"]  # .models: what experiments share
        assert not left, "a temporary file was left behind"
        assert json.loads((disk / "out" / "clusters" / "stamp.json").read_text())["status"] == "running"
        moved = tmp_path / "big-disk-out"
        shutil.copytree(disk / "out", moved)
    finally:
        subprocess.run(["umount", str(disk)], check=False)
    again = subprocess.run(_cli(*cmd, str(moved)), capture_output=True, text=True)
    assert again.returncode == 0, again.stderr
    stamp = json.loads((moved / "clusters" / "stamp.json").read_text())
    assert stamp["status"] == "ok" and stamp["resumed"] is True


def test_a_full_disk_while_writing_frames_keeps_the_previous_dataset(tmp_path, capsys):
    """The frames writer (collect --home) on a 300 KiB tmpfs that holds a one-episode dataset but not a 20-episode
    one: one line, the previous dataset intact and still loadable, no temporary directory."""
    from apclab.vision.frames import frames_hash, open_frames

    disk = tmp_path / "small-disk"
    if not _mount_tmpfs(disk, "300k"):
        pytest.skip("cannot mount a tmpfs here (needs root and a kernel that allows it)")
    try:
        out = disk / "frames"
        assert main(["collect", "--home", "builtin", "--episodes", "1", "--length", "2", "--out", str(out)]) == 0
        before = frames_hash(out)
        capsys.readouterr()
        argv = ["collect", "--home", "builtin", "--episodes", "20", "--length", "10", "--out", str(out)]
        assert main(argv) == 2  # without --force: refused, the dataset is an input of runs
        assert "pass --force to replace it" in capsys.readouterr().err
        assert main([*argv, "--force"]) == 2
        line = capsys.readouterr().err.strip().splitlines()[-1]
        assert line.startswith(f"apclab: error: {disk}/") and "the disk is full" in line
        assert frames_hash(out) == before and open_frames(out, verify=True).n_episodes == 1
        assert sorted(p.name for p in disk.iterdir()) == ["frames"]  # no temporary directory left behind
    finally:
        subprocess.run(["umount", str(disk)], check=False)


def test_collect_refuses_to_replace_a_dataset_unless_forced(tmp_path, capsys):
    """A dataset is an input of the runs trained on it: `collect --out` over one asks for --force and touches
    nothing; with --force it is replaced."""
    out = tmp_path / "d.npz"
    assert main(["collect", "--episodes", "5", "--length", "3", "--out", str(out)]) == 0
    before = out.read_bytes()
    capsys.readouterr()
    assert main(["collect", "--episodes", "7", "--length", "3", "--out", str(out)]) == 2
    assert capsys.readouterr().err == (
        f"apclab: error: --out {out}: a dataset is already there; runs trained on it would no longer match their "
        f"data (evaluate checks its sha256); pass --force to replace it, or choose another path\n")
    assert out.read_bytes() == before
    assert main(["collect", "--episodes", "7", "--length", "3", "--out", str(out), "--force"]) == 0
    assert data.load(out).n_episodes == 7
