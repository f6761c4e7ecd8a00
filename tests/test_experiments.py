"""Every experiment runs on the debug preset: metrics keys, sane ranges, and one number per experiment."""

import json

import numpy as np
import pytest
import torch

from apclab.cli import main
from apclab.config import preset
from apclab.envs.gridworld import Layout
from apclab.envs.layouts import load_rooms
from apclab.experiments import names, run_experiment
from apclab.experiments.zero_shot_transfer import reconstruct
from apclab.models.apc import APC

pytestmark = pytest.mark.filterwarnings("ignore::FutureWarning")


def _run(name, tmp_path):
    out = tmp_path / name
    metrics = run_experiment(name, out, preset("debug"), "debug", {})
    on_disk = json.loads((out / "metrics.json").read_text())
    assert (out / "summary.md").is_file()
    assert list(out.glob("*.png"))
    for key in metrics:
        assert key in on_disk
    return metrics


def test_inference_trajectories(tmp_path):
    m = _run("inference-trajectories", tmp_path)
    ceiling = np.array(m["bayes_room_accuracy_by_t"])
    assert len(ceiling) == len(m["room_accuracy_by_t"]) == 15
    assert np.all(np.diff(ceiling) >= -1e-12) and ceiling[-1] >= 0.9  # the built-in rooms' ceiling at tau = 15
    acc = np.array(m["room_accuracy_by_t"])
    assert acc[-1] > 0.2 + 0.1  # five rooms: chance is 0.2 (the debug model: 0.42 at t = 15)
    band = np.array(m["room_accuracy_by_t_binomial_ci95"])  # (15, 2): each t's interval holds its accuracy
    assert band.shape == (15, 2) and np.all(band[:, 0] <= acc) and np.all(acc <= band[:, 1])
    assert m["within_ceiling"] is True and np.all(band[:, 0] <= ceiling + 1e-12)
    assert 0.0 <= m["test_walks_in_training_share"] < 0.1  # walks of 15 steps rarely repeat
    assert len(m["val_room_accuracy_by_t"]) == 15 and 0.9 <= m["val_bayes_room_accuracy"] <= 1.0
    assert m["val_room_accuracy"] != m["room_accuracy"] or m["val_room_accuracy_by_t"] != m["room_accuracy_by_t"]


def test_within_ceiling_is_false_for_a_curve_above_the_ceiling_beyond_its_noise():
    from apclab.analysis import wilson_ci95
    from apclab.experiments.inference_trajectories import within_ceiling

    ceiling = [0.5, 0.8, 0.9]
    assert within_ceiling([wilson_ci95(a, 200) for a in (0.5, 0.82, 0.9)], ceiling)  # 0.82 of 200: noise
    assert not within_ceiling([wilson_ci95(a, 2000) for a in (0.5, 0.86, 0.9)], ceiling)  # beyond it
    assert wilson_ci95(0.5, 100) == pytest.approx([0.40383, 0.59617], abs=1e-5)  # a worked Wilson interval


def test_rises_is_false_for_a_model_whose_s2_does_not_move(tmp_path, monkeypatch):
    """`rises` on a broken model: an inference whose s2 is noise that ignores the walk gives a flat curve at
    chance, and `rises` False."""
    from apclab.experiments import inference_trajectories as it

    assert it.rises([0.3, 0.35, 0.4, 0.45, 0.5, 0.55], 200) and not it.rises([0.3, 0.31, 0.29, 0.3, 0.31, 0.3], 200)
    rng = np.random.default_rng(0)
    monkeypatch.setattr(it, "infer_dataset", lambda model, ds, cfg, trajectory=False: rng.normal(
        size=(ds.n_episodes, ds.tau + 1, cfg.model.d)).astype(np.float32))
    m = run_experiment("inference-trajectories", tmp_path, preset("debug"), "debug", {})
    assert m["rises"] is False and max(m["room_accuracy_by_t"]) < 0.3
    assert m["meets_bars"] is False  # far from the ceiling at t = tau


def test_the_bars_of_clusters_and_planning_scale_fail_for_a_broken_model():
    """The flags the report judges a claim by: a model whose s2 is noise (room accuracy at chance, ARI 0) fails
    clusters' bars; a planner that never reaches its goal fails planning-scale's, though its costs are low and
    the saving grows (what the growth flags alone would call a success)."""
    from apclab.experiments import clusters, planning_scale
    from apclab.reproduce.report import bar_status

    assert clusters.bars({"room_accuracy_ratio": 0.99, "ari": 0.85}) == {"room_accuracy_ratio": True, "ari": True}
    assert clusters.bars({"room_accuracy_ratio": 0.21, "ari": 0.0}) == {"room_accuracy_ratio": False, "ari": False}
    assert not any(clusters.bars({"room_accuracy_ratio": float("nan"), "ari": float("nan")}).values())
    rows = [{"rooms": n, "room_side": side, "success_rate": 0.0, "path_over_optimal": float("nan"),
             "graph_over_apc": 2.0 * n * side} for n in (9, 16) for side in (5, 7)]
    b = planning_scale.bars(rows)
    assert b == {"success_every_size": False, "path_over_optimal_largest": False, "graph_over_apc_largest": True}
    assert planning_scale._grows(rows, "room_side", "rooms") and planning_scale._grows(rows, "rooms", "room_side")
    assert bar_status({"meets_bars": all(b.values()), "ratio_grows_with_rooms": True}) == "bar missed"
    fine = [{**r, "success_rate": 1.0, "path_over_optimal": 1.01} for r in rows]
    assert all(planning_scale.bars(fine).values())


def test_clusters(tmp_path):
    m = _run("clusters", tmp_path)
    assert m["n_episodes"] == 200
    assert m["ari"] > 0.03  # clusters of s2 agree with the rooms beyond chance (ARI 0; the debug model: 0.09)
    assert 0.9 <= m["bayes_room_accuracy"] <= 1.0  # tau = 10 in the built-in rooms
    assert m["room_accuracy"] > 0.3  # above chance (0.2) even for the debug model
    assert m["meets_bars"] == (m["room_accuracy_ratio"] >= 0.95 and m["ari"] >= 0.8)


def test_one_shot(tmp_path):
    m = _run("one-shot", tmp_path)
    assert m["n_trials"] == 40
    assert 0.5 < m["bayes_room_accuracy"] < 0.95  # tau = 5 walks often leave two rooms possible
    assert m["one_shot_accuracy"] > 0.2  # above chance in five rooms (the debug model: 0.30 of 40 trials)
    assert m["one_shot_accuracy"] <= m["bayes_room_accuracy"]


def test_zero_shot_transfer(tmp_path):
    m = _run("zero-shot-transfer", tmp_path)
    assert m["points"] == 9 and len(m["rooms"]) == 9
    assert m["reconstruction_accuracy_hall_v"] > 0.7  # the debug model reads 22 of 25 cells back (0.88)
    assert 0 <= m["novel_valid_rooms"] <= m["distinct_valid_rooms"] <= m["points"]


def test_reconstruct_recovers_a_room_from_its_true_transition_table():
    room = load_rooms()["study"]
    layout = Layout.from_rooms([room])
    n = room.free.size
    cfg = preset("debug").model
    model = APC(cfg, n, 4)
    with torch.no_grad():
        model.transition.M.zero_()
        for a in range(4):
            for i in range(n):
                r, c = divmod(i, room.shape[1])
                if not room.free[r, c]:
                    continue  # rows of wall cells stay 0: predictions from walls carry nothing
                _, pos = layout.step(np.array([0]), np.array([[r, c]]), np.array([a]))
                model.transition.M[0, a, i, pos[0, 0] * room.shape[1] + pos[0, 1]] = 1.0
        last = model.hypernet.net[-1]
        last.weight.zero_()
        last.bias.zero_()
        last.bias[0] = 1.0  # w = (1, 0, ..., 0) whatever s2 is
    free = reconstruct(model, np.zeros((2, cfg.d), dtype=np.float32), room.shape)
    assert np.array_equal(free[0], room.free) and np.array_equal(free[1], room.free)


def test_sweep_dim(tmp_path):
    m = _run("sweep-dim", tmp_path)
    assert [r["d"] for r in m["by_d"]] == [2, 8]
    best = max(m["by_d"], key=lambda r: r["val_ari"] - r["val_prediction_mse"])  # chosen on validation walks
    assert m["best_d_by_ari_minus_mse"] == best["d"] and m["best_d_test_ari"] == best["ari"]
    for r in m["by_d"]:
        assert r["state_action_dependence"] > 0.01  # the tabular form cannot ignore s_t
        assert r["next_state_accuracy"] > 0.2  # 25 cells: chance 0.04 (the debug models: 0.30, 0.33)


def test_sweep_length(tmp_path):
    m = _run("sweep-length", tmp_path)
    rows = m["by_tau"]
    assert [r["tau"] for r in rows] == [2, 5]
    assert rows[1]["bayes_room_accuracy"] > rows[0]["bayes_room_accuracy"]  # more evidence, higher ceiling
    assert rows[0]["test_walks_in_training_share"] > 0.9  # tau = 2 walks in 5x5 rooms: nearly all seen in training
    assert all(0 <= r["val_room_accuracy"] <= 1 for r in rows)


def test_variants(tmp_path):
    m = _run("variants", tmp_path)
    assert m["basis_bayes_room_accuracy"] == m["rnn_bayes_room_accuracy"]  # the same held-out data
    assert m["basis_params"] > 0 and m["rnn_params"] > 0


def test_experiment_list_and_unknown(capsys):
    assert main(["experiment", "--list"]) == 0
    listed = capsys.readouterr().out
    for name in names():
        assert name in listed
    assert main(["experiment", "nope", "--out", "x"]) == 2
    assert "unknown experiment" in capsys.readouterr().err


def test_experiments_asking_for_the_same_model_share_one_training(tmp_path):
    """With a models directory (reproduce's OUT/.models), the first experiment trains in its own runs/, the second
    asking for the same model gets that run as hard links and loads it; another seed is another model."""
    from apclab.experiments.common import Context, train_rooms
    from apclab.training import load_run

    cfg = preset("debug")
    rooms = list(load_rooms().values())[:2]
    models = tmp_path / "models"
    trained = []
    for name in ("first", "second"):
        ctx = Context(cfg, "debug", tmp_path / name, None, models=models)
        model, _, _ = train_rooms(ctx, "rooms", rooms, 5, 64)
        trained.append(model)
    entries = [d for d in models.iterdir() if d.name != "locks"]
    assert len(entries) == 1
    first, second = (load_run(tmp_path / n / "runs" / "rooms")[0].state_dict() for n in ("first", "second"))
    assert first.keys() == second.keys() and all(torch.equal(first[k], second[k]) for k in first)
    assert all(torch.equal(a, b) for a, b in zip(trained[0].state_dict().values(),
                                                 trained[1].state_dict().values(), strict=True))
    assert not list(tmp_path.glob("*/runs/*.partial"))
    ours, theirs = (sorted(f for f in (tmp_path / n / "runs" / "rooms").rglob("*") if f.is_file())
                    for n in ("first", "second"))
    assert [f.name for f in ours] == [f.name for f in theirs] and ours  # the first trained in its own runs/
    assert all(a.stat().st_ino == b.stat().st_ino for a, b in zip(ours, theirs, strict=True))  # hard links
    ctx = Context(cfg, "debug", tmp_path / "third", None, models=models)
    train_rooms(ctx, "rooms", rooms, 5, 64, seed=2)
    assert len([d for d in models.iterdir() if d.name != "locks"]) == 2
