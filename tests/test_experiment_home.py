"""Experiment `home-clusters` on the debug preset: it collects, trains, evaluates and writes its metrics (each
within its bounds), its two figures and summary.md; a second run reuses the datasets and the trained run."""

import json
import math

import pytest

from apclab.config import preset
from apclab.envs.egocentric import render_available
from apclab.experiments import EXPERIMENTS, run_experiment

OK, WHY = render_available()
pytestmark = pytest.mark.skipif(not OK, reason=f"no headless OpenGL (EGL/Mesa): {WHY}")


def test_home_clusters_debug_writes_metrics_figures_and_summary(tmp_path):
    assert "home-clusters" in EXPERIMENTS
    out = tmp_path / "exp"
    m = run_experiment("home-clusters", out, preset("debug"), "debug", {})
    for key in ("ari", "room_accuracy", "silhouette"):
        assert -1.0 <= m[key] <= 1.0, key
    for key in ("ari_pe", "room_accuracy_pe", "ari_amortized_same_episodes", "room_accuracy_amortized_same_episodes"):
        assert -1.0 <= m[key] <= 1.0, key
    for key in ("psnr_model", "psnr_copy_last_frame", "psnr_model_pe", "psnr_model_depth",
                "psnr_copy_last_frame_depth", "psnr_model_other_room_s2"):
        assert 0.0 < m[key] < 100.0 and math.isfinite(m[key]), key
    assert (m["n_episodes"], m["pe_n_episodes"], m["n_reference_episodes"]) == (20, 10, 20)
    assert m["rooms"] == ["kitchen", "living", "bedroom", "bathroom", "study"]
    assert m["train_updates"] == 10  # 2 epochs x 40 episodes / batch 8
    assert isinstance(m["meets_bars"], bool)
    assert 0.0 <= m["share_episodes_leaving_start_room"] <= 1.0
    saved = json.loads((out / "metrics.json").read_text())
    assert saved["ari"] == m["ari"] and saved["preset"] == "debug" and saved["params"]["tau"] == 4
    for f in ("home_predictions.png", "home_s2_pca.png", "summary.md"):
        assert (out / f).stat().st_size > 1000, f
    assert "psnr_copy_last_frame" in (out / "summary.md").read_text()
    # a second run reuses the collected datasets and the finished training run
    again = run_experiment("home-clusters", out, preset("debug"), "debug", {})
    assert "collect_train_seconds" not in again and again["ari"] == m["ari"]
    assert again["psnr_model"] == m["psnr_model"]
