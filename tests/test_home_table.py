"""scripts/home_table.py: home-clusters runs grouped by home, their seeds' means and intervals; mixed configs
refused."""

from __future__ import annotations

import importlib.util
import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

SCRIPT = Path(__file__).parents[1] / "scripts" / "home_table.py"
spec = importlib.util.spec_from_file_location("home_table", SCRIPT)
home_table = importlib.util.module_from_spec(spec)
spec.loader.exec_module(home_table)


def run_dir(root: Path, name: str, home: str | None, seed: int, ari: float, margin: float, meets: bool,
            vicreg: float = 16.0) -> Path:
    d = root / name
    d.mkdir()
    (d / "home.json").write_text(json.dumps({"home": home, "rooms": ["a", "b"]}))
    metrics = {"ari": ari, "room_accuracy": 0.9, "psnr_causal": 20.0 + margin, "psnr_copy_last_frame": 20.0,
               "rollout_psnr": {"5": 18.5}, "rollout_psnr_copy": {"5": 18.0}, "room_accuracy_raw_colours": 0.95,
               "room_accuracy_raw_first_frame": 0.93, "ari_raw_colours": 0.3, "ari_raw_first_frame": 0.4,
               "meets_bars": meets,
               "config": {"train": {"seed": seed, "threads": 1}, "vision": {"vicreg_weight": vicreg}}}
    (d / "metrics.json").write_text(json.dumps(metrics))
    return d


def test_seeds_of_a_home_give_their_mean_and_t_interval(tmp_path):
    runs = [run_dir(tmp_path, f"c{s}", "examples/cottage.home.toml", s, ari, m, s != 1)
            for s, ari, m in ((0, 0.8, 1.0), (1, 0.9, 2.0), (2, 1.0, 3.0))]
    runs.append(run_dir(tmp_path, "b0", "builtin", 0, 0.5, 0.5, False))
    rows = home_table.homes(runs)
    assert set(rows) == {"cottage", "built-in"}
    cottage = rows["cottage"]
    assert cottage["role"] == "test" and rows["built-in"]["role"] == "validation"
    assert cottage["ari"]["mean"] == pytest.approx(0.9)
    half = 4.302652729911275 * 0.1 / math.sqrt(3)  # t(0.975, 2) x sd / sqrt(n)
    assert cottage["ari"]["ci95"] == pytest.approx([0.9 - half, 0.9 + half])
    assert cottage["next_frame_margin_db"]["seeds"] == pytest.approx([1.0, 2.0, 3.0])
    assert cottage["rollout_5_margin_db"]["mean"] == pytest.approx(0.5)
    assert cottage["raw_ari"]["mean"] == pytest.approx(0.4)  # the better of the two raw descriptions
    assert cottage["raw_room_accuracy"]["mean"] == pytest.approx(0.95)
    assert rows["built-in"]["ari"]["ci95"] is None  # one seed: no interval
    text = home_table.table(rows)
    assert "| cottage (test) | 3 | 0.900 [" in text and "| 2 of 3 |" in text
    assert text.index("built-in (validation)") < text.index("cottage (test)")


def test_runs_of_a_home_that_differ_beyond_the_seed_are_refused(tmp_path):
    a = run_dir(tmp_path, "a", "examples/flat.home.toml", 0, 0.5, 1.0, False)
    b = run_dir(tmp_path, "b", "examples/flat.home.toml", 1, 0.5, 1.0, False, vicreg=0.0)
    out = subprocess.run([sys.executable, str(SCRIPT), str(a), str(b)], capture_output=True, text=True)
    assert out.returncode == 1 and "vision.vicreg_weight differs" in out.stderr
    c = run_dir(tmp_path, "c", "examples/flat.home.toml", 0, 0.6, 1.0, False)
    out = subprocess.run([sys.executable, str(SCRIPT), str(a), str(c)], capture_output=True, text=True)
    assert out.returncode == 1 and "seed [0, 0] given twice" in out.stderr
    out = subprocess.run([sys.executable, str(SCRIPT), str(tmp_path)], capture_output=True, text=True)
    assert out.returncode == 1 and "no metrics.json" in out.stderr
