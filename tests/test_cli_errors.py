"""The CLI's error contract (docs/errors.md) through real processes, the summary line of a success, and `--help`.

Every kind of bad input, with its exact message, is a row of tests/test_errors.py (the table of docs/errors.md);
here a few of them run as real processes: one line `apclab: error: ...` on stderr, exit status 2, no traceback."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

from apclab.cli import main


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


# --- success ---------------------------------------------------------------------------------------------------


def test_collect_success_prints_summary(capsys, tmp_path):
    out = tmp_path / "ok.npz"
    assert main(["collect", "--episodes", "10", "--length", "2", "--out", str(out)]) == 0
    stdout = capsys.readouterr().out
    names = "kitchen, bedroom, bathroom, study, hall"
    assert stdout.startswith(f"wrote {out}: 10 episodes x 2 steps, 5 contexts ({names}), obs 25 values, ")
    assert listing(tmp_path) == ["ok.npz"]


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
    proc = run_cli(["train", "--data", str(dataset), "--preset", "debug", "--out", str(run), "--set", "train.lr=-1"],
                   tmp_path)
    assert assert_one_error_line(proc) == "apclab: error: --set: train.lr: must be > 0, got -1.0"
    assert listing(tmp_path) == []


def test_subprocess_usage_error_is_one_line(tmp_path):
    proc = run_cli(["collect", "--episodes", "many", "--length", "3", "--out", "d.npz"], tmp_path)
    assert assert_one_error_line(proc) == ("apclab: error: argument --episodes: invalid int value: 'many' "
                                           "(see apclab collect --help)")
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


def test_json_output_is_strict_json():
    """`--json` and the experiment summary are strict JSON: a metric that could not be computed is null."""
    from apclab.fileio import strict_json

    text = strict_json({"room_accuracy": float("nan"), "x": [1.0, float("inf")], "n": 3})
    assert json.loads(text, parse_constant=lambda c: pytest.fail(f"non-strict constant {c}")) == {
        "room_accuracy": None, "x": [1.0, None], "n": 3}


def test_an_allocation_that_fails_during_a_run_is_one_line_and_leaves_no_run(tiny_run, tmp_path, monkeypatch,
                                                                              capsys):
    """torch's CPU allocator fails inside the first update (its RuntimeError, and CUDA's OutOfMemoryError): one
    line, exit status 2, and the run directory the run had begun (config.toml, run.json) is gone."""
    import shutil

    import torch

    from apclab import training
    from apclab.cli import main

    shutil.copy(tiny_run.data, tmp_path / "d.npz")
    monkeypatch.chdir(tmp_path)
    for error in (RuntimeError("[enforce fail at alloc_cpu.cpp:121] DefaultCPUAllocator: can't allocate memory: "
                               "you tried to allocate 400000000000000 bytes"),
                  torch.OutOfMemoryError("CUDA out of memory. Tried to allocate 20.00 GiB")):
        def fail(self, step, error=error):
            raise error

        monkeypatch.setattr(training.APCTrainer, "step", fail)
        capsys.readouterr()
        assert main(["train", "--data", "d.npz", "--preset", "debug", "--out", "run"]) == 2
        err = capsys.readouterr().err
        errors = [x for x in re.split(r"[\r\n]", err) if x.startswith("apclab: error:")]
        assert "Traceback" not in err and len(errors) == 1 and err.rstrip("\n").endswith(errors[0]), err
        assert errors[0].startswith("apclab: error: out of memory (")  # the progress bar, then this line
        assert not (tmp_path / "run").exists()


def test_a_size_beyond_memory_is_one_line(tmp_path):
    """A hypernet width no machine holds (about 400 GB of weights): torch's allocator fails while the model is
    built; the CLI says so in one line, exit status 2, and writes nothing."""
    assert run_cli(["collect", "--episodes", "20", "--length", "3", "--out", "d.npz"], tmp_path).returncode == 0
    proc = run_cli(["train", "--data", "d.npz", "--preset", "debug", "--set", "model.hyper_hidden=10000000",
                    "--out", "run"], tmp_path)
    assert proc.returncode == 2 and "Traceback" not in proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("apclab: error: out of memory ("), proc.stderr
    assert not (tmp_path / "run").exists()
