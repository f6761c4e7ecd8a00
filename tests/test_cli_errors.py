"""The CLI's error contract (DESIGN.md): one line `apclab: error: ...` on stderr naming the file, line or field,
exit status 2, no traceback, nothing half-written left behind. Plus `--help`."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from apclab.cli import main


def fails(capsys, argv: list[str]) -> str:
    """Run the CLI in-process; it must exit 2 with exactly one `apclab: error:` line on stderr. Returns it."""
    capsys.readouterr()
    rc = main(argv)
    out, err = capsys.readouterr()
    assert rc == 2, (out, err)
    lines = err.splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("apclab: error: ")
    assert "Traceback" not in err
    assert out == ""
    return lines[0]


def run_cli(args: list[str], cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "apclab", *args], cwd=cwd, capture_output=True, text=True, timeout=120)


def assert_one_error_line(proc: subprocess.CompletedProcess) -> str:
    assert proc.returncode == 2, (proc.stdout, proc.stderr)
    assert "Traceback" not in proc.stderr
    lines = proc.stderr.splitlines()
    assert len(lines) == 1, proc.stderr
    assert lines[0].startswith("apclab: error: ")
    return lines[0]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory) -> Path:
    """A tiny dataset, written by the CLI itself."""
    path = tmp_path_factory.mktemp("data") / "tiny.npz"
    assert main(["collect", "--episodes", "20", "--length", "3", "--out", str(path)]) == 0
    assert path.is_file()
    return path


def listing(d: Path) -> list[str]:
    return sorted(p.name for p in d.iterdir())


# --- collect --------------------------------------------------------------------------------------------------


def test_collect_malformed_rooms_file(capsys, tmp_path):
    rooms = tmp_path / "bad.rooms"
    rooms.write_text("; mine\n[a]\n.....\n.....\n......\n", encoding="utf-8")
    out = tmp_path / "d.npz"
    line = fails(capsys, ["collect", "--rooms", str(rooms), "--episodes", "5", "--length", "3", "--out", str(out)])
    assert line == f"apclab: error: {rooms}:5: row has 6 cells, expected 5"
    assert listing(tmp_path) == ["bad.rooms"]


def test_collect_unknown_room_builtin(capsys, tmp_path):
    out = tmp_path / "d.npz"
    line = fails(capsys, ["collect", "--room", "garage", "--episodes", "5", "--length", "3", "--out", str(out)])
    assert line.startswith("apclab: error: <builtin rooms>: no room named 'garage' (has: kitchen, bedroom")
    assert listing(tmp_path) == []


def test_collect_unknown_room_in_file(capsys, tmp_path):
    rooms = tmp_path / "my.rooms"
    rooms.write_text("[a]\n..\n[b]\n.#\n", encoding="utf-8")
    out = tmp_path / "d.npz"
    argv = ["collect", "--rooms", str(rooms), "--room", "a", "--room", "c", "--episodes", "5", "--length", "3",
            "--out", str(out)]
    assert fails(capsys, argv) == f"apclab: error: {rooms}: no room named 'c' (has: a, b)"
    assert listing(tmp_path) == ["my.rooms"]


def test_collect_zero_episodes(capsys, tmp_path):
    out = tmp_path / "d.npz"
    line = fails(capsys, ["collect", "--episodes", "0", "--length", "3", "--out", str(out)])
    assert line == "apclab: error: --episodes: must be >= 1, got 0"
    assert listing(tmp_path) == []


def test_collect_zero_length(capsys, tmp_path):
    out = tmp_path / "d.npz"
    line = fails(capsys, ["collect", "--episodes", "5", "--length", "0", "--out", str(out)])
    assert line == "apclab: error: --length: must be >= 1, got 0"
    assert listing(tmp_path) == []


def test_collect_out_in_missing_directory(capsys, tmp_path):
    out = tmp_path / "missing" / "d.npz"
    line = fails(capsys, ["collect", "--episodes", "5", "--length", "3", "--out", str(out)])
    assert line == f"apclab: error: --out {out}: directory {out.parent} does not exist"
    assert listing(tmp_path) == []


def test_collect_out_is_a_directory(capsys, tmp_path):
    line = fails(capsys, ["collect", "--episodes", "5", "--length", "3", "--out", str(tmp_path)])
    assert line == f"apclab: error: --out {tmp_path}: is a directory, expected a file path"


def test_collect_missing_rooms_file(capsys, tmp_path):
    rooms = tmp_path / "nope.rooms"
    line = fails(capsys, ["collect", "--rooms", str(rooms), "--episodes", "5", "--length", "3",
                          "--out", str(tmp_path / "d.npz")])
    assert line == f"apclab: error: {rooms}: no such file"
    assert listing(tmp_path) == []


def test_collect_world_without_door(capsys, tmp_path):
    world = tmp_path / "w.world"
    world.write_text("; two hallways side by side\nhall-v hall-v\n", encoding="utf-8")
    line = fails(capsys, ["collect", "--world", str(world), "--episodes", "5", "--length", "3",
                          "--out", str(tmp_path / "d.npz")])
    assert line.startswith(f"apclab: error: {world}:2: no door possible between 'hall-v' and 'hall-v'")
    assert listing(tmp_path) == ["w.world"]


def test_collect_rooms_of_different_sizes(capsys, tmp_path):
    rooms = tmp_path / "mixed.rooms"
    rooms.write_text("[a]\n..\n[b]\n...\n", encoding="utf-8")
    line = fails(capsys, ["collect", "--rooms", str(rooms), "--episodes", "5", "--length", "3",
                          "--out", str(tmp_path / "d.npz")])
    assert line.startswith("apclab: error: ")
    assert "one size" in line
    assert listing(tmp_path) == ["mixed.rooms"]


def test_collect_rooms_of_different_sizes_names_file(capsys, tmp_path):
    rooms = tmp_path / "mixed.rooms"
    rooms.write_text("[a]\n..\n[b]\n...\n", encoding="utf-8")
    line = fails(capsys, ["collect", "--rooms", str(rooms), "--episodes", "5", "--length", "3",
                          "--out", str(tmp_path / "d.npz")])
    assert str(rooms) in line


def test_collect_bad_patch_size(capsys, tmp_path):
    line = fails(capsys, ["collect", "--episodes", "5", "--length", "3", "--obs", "patch", "--patch", "2",
                          "--out", str(tmp_path / "d.npz")])
    assert line == "apclab: error: patch size must be odd and >= 1, got 2"
    assert listing(tmp_path) == []


def test_collect_success_prints_summary(capsys, tmp_path):
    out = tmp_path / "ok.npz"
    assert main(["collect", "--episodes", "10", "--length", "2", "--out", str(out)]) == 0
    stdout = capsys.readouterr().out
    names = "kitchen, bedroom, bathroom, study, hall"
    assert stdout.startswith(f"wrote {out}: 10 episodes x 2 steps, 5 contexts ({names}), obs 25 values, ")
    assert listing(tmp_path) == ["ok.npz"]


# --- train ----------------------------------------------------------------------------------------------------


def train_argv(dataset: Path, out: Path, *extra: str) -> list[str]:
    return ["train", "--data", str(dataset), "--preset", "debug", "--out", str(out), *extra]


def test_train_missing_dataset(capsys, tmp_path):
    data = tmp_path / "absent.npz"
    line = fails(capsys, train_argv(data, tmp_path / "run"))
    assert line == f"apclab: error: {data}: no such file"
    assert listing(tmp_path) == []


def test_train_dataset_not_npz(capsys, tmp_path):
    data = tmp_path / "bad.npz"
    data.write_bytes(b"PK\x03\x04garbage")
    line = fails(capsys, train_argv(data, tmp_path / "run"))
    assert line.startswith(f"apclab: error: {data}: not a readable .npz dataset")
    assert listing(tmp_path) == ["bad.npz"]


def test_train_dataset_is_npy(capsys, tmp_path):
    import numpy as np

    data = tmp_path / "array.npy"
    np.save(data, np.zeros(3))
    fails(capsys, train_argv(data, tmp_path / "run"))


@pytest.mark.parametrize(
    "setting, expected",
    [
        ("train.lr=-1", "apclab: error: train.lr: must be > 0, got -1.0"),
        ("model.d=0", "apclab: error: model.d: must be > 0, got 0"),
        ("inference.eta=0", "apclab: error: inference.eta: must be > 0, got 0.0"),
        ("train.bogus=1", "apclab: error: --set: unknown key train.bogus (known: lr, batch_size, episodes, "
                          "log_every, checkpoint_every, seed, tensorboard, threads)"),
        ("model.d=abc", "apclab: error: --set: model.d: expected int, got str 'abc'"),
        ("model.d=1.5", "apclab: error: --set: model.d: expected int, got float 1.5"),
        ("nosection.x=1", "apclab: error: --set: unknown section [nosection] (known: model, inference, train, eval)"),
        ("train.lr", "apclab: error: --set 'train.lr': expected section.key=value"),
        ("model.variant=lstm", "apclab: error: model.variant: must be one of basis, rnn, got 'lstm'"),
    ],
)
def test_train_bad_set(capsys, tmp_path, dataset, setting, expected):
    run = tmp_path / "run"
    assert fails(capsys, train_argv(dataset, run, "--set", setting)) == expected
    assert not run.exists()


def test_train_config_unknown_section(capsys, tmp_path, dataset):
    cfg = tmp_path / "c.toml"
    cfg.write_text("[model]\nd = 8\n\n[optimizer]\nlr = 0.1\n", encoding="utf-8")
    run = tmp_path / "run"
    argv = ["train", "--data", str(dataset), "--config", str(cfg), "--out", str(run)]
    line = fails(capsys, argv)
    assert line == f"apclab: error: {cfg}: unknown section [optimizer] (known: model, inference, train, eval)"
    assert not run.exists()


def test_train_config_unknown_key_and_bad_toml(capsys, tmp_path, dataset):
    cfg = tmp_path / "c.toml"
    cfg.write_text("[inference]\netaa = 0.1\n", encoding="utf-8")
    run = tmp_path / "run"
    argv = ["train", "--data", str(dataset), "--config", str(cfg), "--out", str(run)]
    assert fails(capsys, argv).startswith(f"apclab: error: {cfg}: unknown key inference.etaa (known: eta, lam")
    cfg.write_text("[model\nd = 8\n", encoding="utf-8")
    assert fails(capsys, argv).startswith(f"apclab: error: {cfg}: not valid TOML (")
    assert not run.exists()


def test_train_preset_and_config_together(capsys, tmp_path, dataset):
    cfg = tmp_path / "c.toml"
    cfg.write_text("", encoding="utf-8")
    run = tmp_path / "run"
    line = fails(capsys, train_argv(dataset, run, "--config", str(cfg)))
    assert line == "apclab: error: --preset and --config: give one, not both"
    assert not run.exists()


def test_train_negative_seed(capsys, tmp_path, dataset):
    run = tmp_path / "run"
    assert fails(capsys, train_argv(dataset, run, "--seed", "-3")) == "apclab: error: --seed: must be >= 0, got -3"
    assert not run.exists()


def test_train_out_parent_missing(capsys, tmp_path, dataset):
    run = tmp_path / "a" / "run"
    line = fails(capsys, train_argv(dataset, run))
    assert line == f"apclab: error: --out {run}: directory {run.parent} does not exist"
    assert listing(tmp_path) == []


# --- evaluate -------------------------------------------------------------------------------------------------


def test_evaluate_missing_run(capsys, tmp_path, dataset):
    run = tmp_path / "norun"
    line = fails(capsys, ["evaluate", "--run", str(run), "--data", str(dataset)])
    assert line == f"apclab: error: {run}: no such run directory"


def test_evaluate_run_without_checkpoint(capsys, tmp_path, dataset):
    run = tmp_path / "run"
    run.mkdir()
    (run / "checkpoints").mkdir()
    line = fails(capsys, ["evaluate", "--run", str(run), "--data", str(dataset), "--json"])
    assert line == f"apclab: error: {run}: no checkpoint (checkpoints/step-*/) in this run directory"
    assert listing(run) == ["checkpoints"]


# --- through a real process -----------------------------------------------------------------------------------


def test_subprocess_malformed_rooms(tmp_path):
    rooms = tmp_path / "bad.rooms"
    rooms.write_text("[a]\n..\n.?\n", encoding="utf-8")
    out = tmp_path / "d.npz"
    proc = run_cli(["collect", "--rooms", str(rooms), "--episodes", "5", "--length", "3", "--out", str(out)],
                   tmp_path)
    line = assert_one_error_line(proc)
    assert line == f"apclab: error: {rooms}:3: unknown character '?' in room [a] (use '.' free, '#' wall)"
    assert proc.stdout == ""
    assert listing(tmp_path) == ["bad.rooms"]


def test_subprocess_train_bad_lr(tmp_path, dataset):
    run = tmp_path / "run"
    proc = run_cli(train_argv(dataset, run, "--set", "train.lr=-1"), tmp_path)
    assert assert_one_error_line(proc) == "apclab: error: train.lr: must be > 0, got -1.0"
    assert listing(tmp_path) == []


def test_subprocess_evaluate_missing_run(tmp_path, dataset):
    proc = run_cli(["evaluate", "--run", "nowhere", "--data", str(dataset)], tmp_path)
    assert assert_one_error_line(proc) == "apclab: error: nowhere: no such run directory"
    assert listing(tmp_path) == []


# --- help -----------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("argv", [["--help"], ["collect", "--help"], ["train", "--help"], ["evaluate", "--help"]])
def test_help_exits_zero(capsys, argv):
    with pytest.raises(SystemExit) as e:
        main(argv)
    assert e.value.code == 0
    out = capsys.readouterr().out
    assert out.startswith("usage: apclab")


def test_help_contents(capsys):
    with pytest.raises(SystemExit):
        main(["--help"])
    top = capsys.readouterr().out
    for command in ("demo", "collect", "train", "evaluate"):
        assert command in top
    with pytest.raises(SystemExit):
        main(["collect", "--help"])
    collect = capsys.readouterr().out
    for flag in ("--rooms", "--room", "--world", "--gym-env", "--episodes", "--length", "--seed", "--out"):
        assert flag in collect
    with pytest.raises(SystemExit):
        main(["train", "--help"])
    train = capsys.readouterr().out
    assert "inference.eta (default 0.1)" in train
    for key in ("model.d", "train.lr", "inference.steps_per_transition", "inference.window", "eval.knn_k"):
        assert f"  {key} (default" in train


def test_subprocess_help():
    proc = subprocess.run([sys.executable, "-m", "apclab", "train", "--help"], capture_output=True, text=True,
                          timeout=60)
    assert proc.returncode == 0
    assert "inference.eta" in proc.stdout
    assert proc.stderr == ""
