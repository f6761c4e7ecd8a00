"""Experiment `home-clusters` on the debug preset: it collects, trains, evaluates and writes its metrics (each
within its bounds), its three figures and summary.md; a second run reuses the datasets and the trained run."""

import importlib.util
import json
import math
from pathlib import Path

import numpy as np
import pytest

from apclab.config import preset
from apclab.envs.egocentric import render_available
from apclab.experiments import EXPERIMENTS, run_experiment
from apclab.vision.evaluation import evaluate_vision, raw_baselines
from apclab.vision.frames import open_frames
from apclab.vision.training import load_vision_run

SCRIPT = Path(__file__).parents[1] / "scripts" / "home_supervised.py"
_spec = importlib.util.spec_from_file_location("home_supervised", SCRIPT)
supervised = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(supervised)

OK, WHY = render_available()
pytestmark = pytest.mark.skipif(not OK, reason=f"no headless OpenGL (EGL/Mesa): {WHY}")


def test_home_clusters_debug_writes_metrics_figures_and_summary(tmp_path):
    assert "home-clusters" in EXPERIMENTS
    out = tmp_path / "exp"
    m = run_experiment("home-clusters", out, preset("debug"), "debug", {})
    for key in ("ari", "room_accuracy", "silhouette"):
        assert -1.0 <= m[key] <= 1.0, key
    for key in ("ari_pe", "room_accuracy_pe", "ari_pe_refined", "room_accuracy_pe_refined",
                "ari_amortized_same_episodes", "room_accuracy_amortized_same_episodes",
                "room_accuracy_raw_first_frame", "ari_raw_first_frame", "room_accuracy_raw_colours",
                "ari_raw_colours", "ari_raw_colours_spectral"):
        assert -1.0 <= m[key] <= 1.0, key
    for key in ("psnr_causal", "psnr_in_sample", "psnr_copy_last_frame", "psnr_in_sample_pe",
                "psnr_in_sample_pe_refined", "psnr_causal_depth", "psnr_copy_last_frame_depth",
                "psnr_causal_other_room_s2", "psnr_in_sample_other_room_s2"):
        assert 0.0 < m[key] < 100.0 and math.isfinite(m[key]), key
    for key in ("rollout_psnr", "rollout_psnr_copy", "rollout_ssim", "rollout_ssim_copy"):
        assert list(m[key]) == ["1", "2", "3", "4"], key  # tau = 4: every k up to it
    assert m["rollout_psnr"]["1"] == pytest.approx(m["psnr_causal"], abs=1e-4)  # one step imagined = causal
    assert m["rollout_psnr_copy"]["1"] == pytest.approx(m["psnr_copy_last_frame"], abs=1e-9)
    assert set(m["bars"]) == {"ari", "psnr_causal", "rollout_5"} and 1 <= m["s2_dims_95"] <= 8
    assert (m["n_episodes"], m["pe_n_episodes"], m["n_reference_episodes"]) == (20, 10, 20)
    assert m["rooms"] == ["kitchen", "living", "bedroom", "bathroom", "study"]
    assert m["train_updates"] == 10  # 2 epochs x 40 episodes / batch 8
    assert isinstance(m["meets_bars"], bool)
    assert 0.0 <= m["share_episodes_leaving_start_room"] <= 1.0
    assert 0.0 <= m["heading_span_deg_median"] <= m["heading_span_deg_p90"] <= 15.0 * 4  # 4 turns of 15 at most
    saved = json.loads((out / "metrics.json").read_text())
    assert saved["ari"] == m["ari"] and saved["preset"] == "debug" and saved["params"]["tau"] == 4
    for f in ("home_predictions.png", "home_rollouts.png", "home_s2_pca.png", "summary.md"):
        assert (out / f).stat().st_size > 1000, f
    assert "psnr_copy_last_frame" in (out / "summary.md").read_text()
    # a second run reuses the collected datasets and the finished training run
    again = run_experiment("home-clusters", out, preset("debug"), "debug", {})
    assert "collect_train_seconds" not in again and again["ari"] == m["ari"]
    assert again["psnr_causal"] == m["psnr_causal"]
    # the prediction-error pass skips the forecasts it does not report: the scores it keeps are the full pass's
    model, cfg, _ = load_vision_run(out / "runs" / "model")
    train, held = open_frames(out / "data" / "train.frames"), open_frames(out / "data" / "heldout.frames")
    full = evaluate_vision(model, cfg, train, held, episodes=6, reference=6, prediction_errors=False)
    few = evaluate_vision(model, cfg, train, held, episodes=6, reference=6, prediction_errors=False,
                          forecasts=False)
    assert few == {k: full[k] for k in few} and "psnr_in_sample" in few
    # the raw baselines from the frames the evaluation read are those of the episodes read again
    again_raw = raw_baselines(train, held, np.arange(6), np.arange(6), cfg)
    assert again_raw == {k: full[k] for k in again_raw}
    assert not {"psnr_causal", "psnr_copy_last_frame", "rollout_psnr", "psnr_causal_other_room_s2"} & set(few)
    # scripts/home_supervised.py on the run: the labels' reference, the same numbers for the same seed
    first, second = (supervised.supervised(out, epochs=2, val_share=0.1, seed=0) for _ in range(2))
    assert first == {**second, "seconds": first["seconds"]}
    assert (first["fit_episodes"], first["val_episodes"], first["test_episodes"]) == (36, 4, 20)
    assert len(first["val_accuracy_by_epoch"]) == 2 and first["best_epoch"] in (1, 2)
    for key in ("supervised_accuracy", "supervised_s2_room_accuracy", "raw_colours_logistic_accuracy",
                "fit_accuracy_at_best_epoch"):
        assert 0.0 <= first[key] <= 1.0, key
    assert (first["unsupervised_s2_ari"], first["unsupervised_s2_room_accuracy"]) == (m["ari"], m["room_accuracy"])


def test_seeds_in_a_reproduce_share_one_collection_linked_into_each(tmp_path):
    """With a models directory (reproduce's OUT/.models), the seeds' runs collect the home once: each seed's
    data/ holds hard links to the one collection (no second copy on disk), and no collection time of its own."""
    from apclab.experiments import home_clusters
    from apclab.experiments.common import Context

    p = home_clusters.params_for("debug")
    models = tmp_path / "models"
    got = []
    for k in range(2):
        ctx = Context(preset("debug"), "debug", tmp_path / f"seed-{k}", p, models=models)
        ds = home_clusters._dataset(ctx, "heldout", p, 6, p.seed + 1)
        got.append((ds, ctx.timings))
    (a, ta), (b, tb) = got
    assert "collect_heldout_seconds" in ta and "collect_heldout_seconds" not in tb
    assert a.path != b.path and a.n_episodes == b.n_episodes == 6
    files = sorted(f.name for f in a.path.iterdir())
    assert files == sorted(f.name for f in b.path.iterdir())
    assert all((a.path / f).stat().st_ino == (b.path / f).stat().st_ino for f in files)
    assert (a.read(list(range(6)))["rgb"] == b.read(list(range(6)))["rgb"]).all()
