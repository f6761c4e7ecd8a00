"""Several training seeds per experiment (experiments/seeds.py): the aggregate, its interval, and a real run."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
from scipy import stats

from apclab.config import preset
from apclab.experiments import run_experiment
from apclab.experiments.seeds import aggregate, interval
from apclab.fileio import strict_json


def test_interval_is_students_t_on_a_hand_worked_case():
    low, high = interval([0.8, 0.9, 1.0])  # mean 0.9, sd 0.1, t(0.975, 2) = 4.3027
    half = stats.t.ppf(0.975, 2) * 0.1 / 3**0.5
    assert (low, high) == pytest.approx((0.9 - half, 0.9 + half), abs=1e-12)
    assert half == pytest.approx(0.24841, abs=1e-5)
    assert interval([0.5]) is None


def test_aggregate_averages_headline_metrics_and_keeps_the_rest():
    m = aggregate([{"acc": 0.5, "rises": True, "n_episodes": 200, "train_x_seconds": 3.0, "by_t": [0.2, 0.5],
                    "alphas": [0.0, 1.0], "names": ["a"]},
                   {"acc": 0.7, "rises": False, "n_episodes": 200, "train_x_seconds": 4.0, "by_t": [0.4, 0.5],
                    "alphas": [0.0, 1.0], "names": ["b"]}])
    assert m["acc"] == pytest.approx(0.6) and m["acc_seeds"] == [0.5, 0.7] and len(m["acc_ci95"]) == 2
    assert m["rises"] is False and m["rises_seeds"] == [True, False]  # a flag holds only if it held for every seed
    assert m["n_episodes"] == 200 and "n_episodes_seeds" not in m and m["train_x_seconds"] == 3.0
    # a curve is aggregated point by point; a list the seeds share (a grid) is kept as it is, and one that differs
    # without a mean (names, a band of one seed's walks) only as each seed's
    assert m["by_t"] == pytest.approx([0.3, 0.5]) and m["by_t_seeds"] == [[0.2, 0.5], [0.4, 0.5]]
    assert m["by_t_ci95"][0] == pytest.approx(interval([0.2, 0.4])) and m["by_t_ci95"][1] == pytest.approx([0.5, 0.5])
    assert m["alphas"] == [0.0, 1.0] and "alphas_seeds" not in m and m["seeds"] == 2
    assert "names" not in m and m["names_seeds"] == [["a"], ["b"]]


def test_an_object_of_objects_is_aggregated_within():
    m = aggregate([{"agents": {"apc": {"ret": 0.9, "curve": [0.1, 0.5]}, "a2c": {"ret": -0.2, "curve": [0.0, 0.1]}}},
                   {"agents": {"apc": {"ret": 0.8, "curve": [0.3, 0.5]}, "a2c": {"ret": 0.4, "curve": [0.0, 0.3]}}}])
    apc = m["agents"]["apc"]
    assert apc["ret"] == pytest.approx(0.85) and apc["ret_seeds"] == [0.9, 0.8] and len(apc["ret_ci95"]) == 2
    assert apc["curve"] == pytest.approx([0.2, 0.5]) and m["agents"]["a2c"]["ret_seeds"] == [-0.2, 0.4]
    assert "agents_seeds" not in m and "seeds" not in m["agents"]


def test_a_metric_a_seed_could_not_compute_leaves_the_mean_null():
    """null (evaluate --json) or NaN on any seed, first or later: the mean and interval are null, every seed's
    value is kept; a flag one seed could not tell is null unless another seed's is false."""
    for values in ([None, 0.5, 0.7], [0.5, None, 0.7], [0.5, 0.7, float("nan")]):
        m = aggregate([{"ari": v, "met": f} for v, f in zip(values, (True, None, True), strict=True)])
        assert math.isnan(m["ari"]) and m["ari_ci95"] is None and m["seeds"] == 3
        assert [x for x in m["ari_seeds"] if not math.isnan(x)] == [v for v in values if v is not None and v == v]
        assert m["met"] is None and m["met_seeds"] == [True, None, True]
        assert json.loads(strict_json(m))["ari"] is None
    assert aggregate([{"met": None}, {"met": False}])["met"] is False
    rows = aggregate([{"by_size": [{"rooms": 9, "repay": None}]}, {"by_size": [{"rooms": 9, "repay": 3.0}]}])
    assert rows["by_size"][0]["rooms"] == 9 and rows["by_size"][0]["repay_seeds"][1] == 3.0
    keyed = aggregate([{"psnr": {"1": 20.0, "10": None}}, {"psnr": {"1": 22.0, "10": None}}])
    assert keyed["psnr"] == {"1": 21.0, "10": None}
    # NaN on every seed (learned-subgoals' fixed arm, which reaches no goal): the metric stays, its mean null
    nan = float("nan")
    every = aggregate([{"x": nan, "y": 1.0, "arm": {"cost": nan, "ok": 0.0}, "rows": [{"tau": 5, "p": nan}]}] * 2)
    assert math.isnan(every["x"]) and every["x_ci95"] is None and len(every["x_seeds"]) == 2
    assert math.isnan(every["arm"]["cost"]) and math.isnan(every["rows"][0]["p"]) and every["rows"][0]["tau"] == 5
    assert json.loads(strict_json(every))["x"] is None


def test_aggregate_averages_an_object_of_numbers_key_by_key():
    m = aggregate([{"rollout_psnr": {"1": 20.0, "5": 18.0}, "bars": {"ari": True}},
                   {"rollout_psnr": {"1": 22.0, "5": 17.0}, "bars": {"ari": False}}])
    assert m["rollout_psnr"] == pytest.approx({"1": 21.0, "5": 17.5})  # the object keeps only its keys
    assert m["rollout_psnr_seeds"] == {"1": [20.0, 22.0], "5": [18.0, 17.0]}
    assert m["rollout_psnr_ci95"]["5"] == pytest.approx(interval([18.0, 17.0]))
    assert m["bars"] == {"ari": False} and m["bars_seeds"] == {"ari": [True, False]}


def test_an_experiment_over_three_seeds(tmp_path):
    m = run_experiment("sweep-length", tmp_path, preset("debug"), "debug", {"taus": "2"}, seeds=3)
    on_disk = json.loads((tmp_path / "metrics.json").read_text())
    assert on_disk["seeds"] == 3 and on_disk["seed_dirs"] == ["seed-0", "seed-1", "seed-2"]
    per_seed = [json.loads((tmp_path / f"seed-{k}" / "metrics.json").read_text()) for k in range(3)]
    assert [p["config"]["train"]["seed"] for p in per_seed] == [0, 1, 2]
    # seed 0 is the one-seed run; the seeds train different models
    one = run_experiment("sweep-length", tmp_path / "one", preset("debug"), "debug", {"taus": "2"})
    untimed = [{k: v for k, v in r.items() if not k.endswith("_seconds")} for r in per_seed[0]["by_tau"]]
    assert untimed == [{k: v for k, v in r.items() if not k.endswith("_seconds")} for r in one["by_tau"]]
    accs = [p["by_tau"][0]["next_state_accuracy"] for p in per_seed]
    assert len(set(accs)) == 3  # three seeds, three models
    row = on_disk["by_tau"][0]  # the table's rows are aggregated too
    assert row["tau"] == 2 and "tau_seeds" not in row and row["next_state_accuracy_seeds"] == accs
    assert row["next_state_accuracy"] == pytest.approx(sum(accs) / 3)
    low, high = row["next_state_accuracy_ci95"]
    assert low < row["next_state_accuracy"] < high
    assert (tmp_path / "sweep_length.png").stat().st_size != (tmp_path / "seed-0" / "sweep_length.png").stat().st_size
    # ... drawn again over the seeds (plot_seeds: error bars), in place of seed 0's
    assert m == {k: v for k, v in on_disk.items() if k in m}


def test_the_number_of_seeds_is_part_of_reproduces_key():
    from apclab.reproduce import code_version, command, experiment_key

    code, cfg = code_version(), preset("debug")
    assert experiment_key("clusters", "debug", cfg, code, 3) != experiment_key("clusters", "debug", cfg, code, 1)
    assert command("clusters", Path("out"), "small", 3).endswith("--preset small --seeds 3")


def test_seeds_of_an_experiment_that_runs_its_own_are_its_parameter(tmp_path, monkeypatch):
    """context-rl's seeds are PPO's on one APC model: `--seeds 3` sets `ppo_seeds` and runs it once (three runs
    would repeat the two agents without s2 on the same seeds: intervals of width 0)."""
    from apclab.experiments import context_rl

    calls = []
    monkeypatch.setattr(context_rl, "run", lambda ctx: calls.append(ctx.params) or {"x": 1.0})
    run_experiment("context-rl", tmp_path, preset("debug"), "debug", {}, seeds=3)
    assert len(calls) == 1 and calls[0].ppo_seeds == 3
    run_experiment("context-rl", tmp_path / "one", preset("debug"), "debug", {}, seeds=1)
    assert calls[1].ppo_seeds == context_rl.params_for("debug").ppo_seeds


def test_seeds_beyond_the_seed_range_are_refused_before_any_runs(tmp_path, monkeypatch):
    """Seed K trains with train.seed + K: a last seed past 2^63 - 1 is refused before seed 0 trains."""
    from dataclasses import replace

    from apclab.errors import ApclabError
    from apclab.experiments import clusters

    monkeypatch.setattr(clusters, "run", lambda ctx: pytest.fail("a seed ran"))
    cfg = preset("debug")
    cfg = replace(cfg, train=replace(cfg.train, seed=2**63 - 1))
    with pytest.raises(ApclabError, match=r"the last, train.seed \+ 1, is beyond 2\^63 - 1"):
        run_experiment("clusters", tmp_path, cfg, "debug", {}, seeds=2)


def test_sweep_dims_choice_over_seeds_is_one_d_chosen_on_the_mean_validation_scores():
    """Two seeds that choose d = 8 and d = 16 on their own validation walks: the aggregate's choice is the d
    of the best mean validation score (never their mean, 12), its test scores that d's seeds, mean and
    interval; each seed's own choice is kept as `_seeds`."""
    from apclab.experiments.sweep_dim import _best, choose_over_seeds

    def seed(val_ari_8, val_ari_16, ari_8, ari_16):
        rows = [{"d": 8, "ari": ari_8, "prediction_mse": 0.1, "val_ari": val_ari_8, "val_prediction_mse": 0.1},
                {"d": 16, "ari": ari_16, "prediction_mse": 0.2, "val_ari": val_ari_16, "val_prediction_mse": 0.1}]
        return {"by_d": rows, **_best(rows)}

    per_seed = [seed(0.9, 0.5, 0.88, 0.52), seed(0.6, 0.7, 0.61, 0.69)]
    assert [m["best_d_by_ari_minus_mse"] for m in per_seed] == [8, 16]
    naive = aggregate(per_seed)
    assert naive["best_d_by_ari_minus_mse"] == 12  # what a plain mean makes of two choices
    m = choose_over_seeds(naive)
    assert m["best_d_by_ari_minus_mse"] == 8  # mean validation ARI 0.75 against 0.6
    assert m["best_d_by_ari_minus_mse_seeds"] == [8, 16] and "best_d_by_ari_minus_mse_ci95" not in m
    assert m["best_d_test_ari"] == pytest.approx((0.88 + 0.61) / 2)
    assert m["best_d_test_ari_seeds"] == [0.88, 0.61]
    assert m["best_d_test_ari_ci95"] == interval([0.88, 0.61])
    assert m["best_d_test_prediction_mse"] == pytest.approx(0.1)
