"""Rooms as a distribution (layouts.random_rooms / sampled_rooms / layout_split), the exact Bayes ceiling over
the room generator (bayes.generator_layouts / generator_predictive), `apclab rooms --random`, `collect
--random-rooms`, and the `unseen-rooms` experiment at the debug preset."""

from __future__ import annotations

import json

import numpy as np
import pytest

from apclab import bayes, collect
from apclab.cli import main
from apclab.config import preset
from apclab.envs.gridworld import Layout
from apclab.envs.layouts import LayoutError, layout_split, load_rooms, random_rooms, sampled_rooms


def test_generator_layouts_of_side_3_are_the_16_corner_patterns_with_their_probabilities():
    free, prior = bayes.generator_layouts(3, 0.25)
    assert free.shape == (16, 3, 3)  # only the corners are drawn, and every pattern is connected
    walls = (~free).sum(axis=(1, 2))
    np.testing.assert_allclose(prior, 0.25 ** walls * 0.75 ** (4 - walls), rtol=1e-12)
    assert prior.sum() == pytest.approx(1.0, abs=1e-12)


def test_connected_all_agrees_with_the_one_layout_check():
    from apclab.envs.layouts import _connected, connected_all

    free = np.random.default_rng(0).random((500, 5, 5)) >= 0.4
    free[:, 0, 0] = True  # every layout has a free cell (_connected needs one)
    assert connected_all(free).tolist() == [_connected(f) for f in free]
    assert 0 < connected_all(free).sum() < len(free)  # both kinds occur


def test_generator_layouts_of_side_5_match_the_frequencies_of_the_sampler():
    free, prior = bayes.generator_layouts(5, 0.2)
    assert len(free) == 54_800  # the connected ones of the 2^17 patterns
    index = {f.tobytes(): i for i, f in enumerate(free)}
    drawn = np.array([index[r.free.tobytes()] for r in sampled_rooms(5, 4000, seed=9)])  # every draw is listed
    top = np.argsort(-prior)[:5]
    freq = np.array([(drawn == i).mean() for i in top])
    se = np.sqrt(prior[top] * (1 - prior[top]) / len(drawn))
    assert np.all(np.abs(freq - prior[top]) < 4 * se + 1e-3)


def test_generator_predictive_equals_brute_force_enumeration_over_rooms_of_unequal_size():
    rooms = list(random_rooms(5, 6, seed=4, wall_share=0.3).values())
    assert len({int(r.free.sum()) for r in rooms}) > 1  # unequal sizes: the 1 / n_free factor matters
    ds = collect.rooms(rooms, 300, 6, seed=1)
    obs = np.concatenate([ds.obs, ds.future_obs], axis=1)
    actions = np.concatenate([ds.actions, ds.future_actions], axis=1)
    brute = bayes.predictive_ceiling(Layout.from_rooms(rooms), obs, actions, "position")
    free = np.stack([r.free for r in rooms])
    exact = bayes.generator_predictive(free, np.full(len(rooms), 1 / len(rooms)), obs.argmax(-1), actions)
    np.testing.assert_allclose(exact.mean(0), brute, atol=1e-9)


def test_generator_predictive_of_a_hand_worked_walk():
    # side 3, wall share 0.5: the 16 corner patterns equally likely a priori. Standing at the top middle, moving
    # left onto the top-left corner: the start cell weighs each layout by 1 / n_free, n_free = 5 + free corners,
    # so layouts with the corner a wall weigh more: P(wall) = B / (A + B) with
    # A = sum_j C(3, j) / (6 + j) (corner free, j other corners free), B = sum_j C(3, j) / (5 + j).
    free, prior = bayes.generator_layouts(3, 0.5)
    a = 1 / 6 + 3 / 7 + 3 / 8 + 1 / 9
    b = 1 / 5 + 3 / 6 + 3 / 7 + 1 / 8
    cells = np.array([[1, 1]])  # (0, 1) twice: the move was blocked (the value of cell 1 does not matter here)
    acc = bayes.generator_predictive(free, prior, cells, np.array([[2]]))  # action 2: left
    assert acc[0, 0] == pytest.approx(b / (a + b), abs=1e-12)
    known = bayes.generator_predictive(free, prior, np.array([[1, 0, 1]]), np.array([[2, 3]]))
    assert known[0, 1] == 1.0  # back right onto a cell already stood on: certain


def test_random_rooms_restricted_to_parts_are_distinct_nested_and_from_those_parts():
    big = random_rooms(5, 40, seed=7, parts=(2, 3, 4))
    small = random_rooms(5, 10, seed=7, parts=(2, 3, 4))
    assert list(small) == list(big)[:10] and all(np.array_equal(small[k].free, big[k].free) for k in small)
    assert set(layout_split(np.stack([r.free for r in big.values()])).tolist()) <= {2, 3, 4}
    assert len({r.free.tobytes() for r in big.values()}) == 40
    test = sampled_rooms(5, 50, seed=3, parts=(0,))
    assert set(layout_split(np.stack([r.free for r in test])).tolist()) == {0}
    with pytest.raises(LayoutError, match="found only 16 distinct"):
        random_rooms(3, 17, seed=0)


def test_rooms_command_writes_the_set_that_collect_random_rooms_walks(tmp_path, capsys):
    assert main(["rooms", "--random", "7", "--seed", "3", "--out", str(tmp_path / "r.rooms")]) == 0
    written = load_rooms(tmp_path / "r.rooms")
    expected = random_rooms(5, 7, seed=3)
    assert list(written) == list(expected)
    assert all(np.array_equal(written[k].free, expected[k].free) for k in written)
    assert main(["collect", "--random-rooms", "7", "--room-seed", "3", "--episodes", "14", "--length", "4",
                 "--out", str(tmp_path / "d.npz")]) == 0
    d = np.load(tmp_path / "d.npz")
    assert list(d["label_names"]) == list(expected)
    assert "14 episodes x 4 steps, 7 contexts" in capsys.readouterr().out


@pytest.fixture(scope="module")
def debug_run(tmp_path_factory):
    from apclab.experiments import run_experiment

    out = tmp_path_factory.mktemp("unseen")
    run_experiment("unseen-rooms", out, preset("debug"), "debug", {})
    return out, json.loads((out / "metrics.json").read_text())


@pytest.mark.xdist_group("unseen-rooms")  # one worker builds the module's debug run (make test: --dist loadgroup)
def test_debug_run_has_by_k_rows_for_every_model_with_intervals_and_the_ceiling_above(debug_run):
    out, m = debug_run
    ks, taus = [int(k) for k in m["params"]["ks"].split(",")], m["params"]["tau_obs"]
    assert [(r["k"], r["tau_obs"]) for r in m["by_k"]] == [(k, t) for k in ks for t in taus]
    for row in m["by_k"] + m["val_by_k"]:
        for model in ("apc", "gru", "no_context", "copy"):
            assert len(row[f"{model}_seeds"]) == m["n_seeds"] and row[model] == pytest.approx(
                np.mean(row[f"{model}_seeds"]))
            lo, hi = row[f"{model}_ci95"]
            assert lo <= row[model] <= hi
            assert row[model] <= row["bayes"] + 0.03  # the exact ceiling, up to sampling on 60 walks
    assert m["apc_params"] == pytest.approx(m["gru_params"], rel=0.2)
    assert (out / "unseen_rooms_by_k.png").stat().st_size > 10_000


@pytest.mark.xdist_group("unseen-rooms")
def test_debug_run_rows_are_the_scores_of_one_run_trained_alone(debug_run, tmp_path):
    from apclab.experiments.common import apply_params
    from apclab.experiments.unseen_rooms import params_for, train_and_score

    out, m = debug_run
    p = apply_params(params_for("debug"), {}, "unseen-rooms")
    k = int(p.ks.split(",")[0])
    alone = {m: train_and_score(preset("debug"), p, k, 1, tmp_path / "alone", m)["test"] for m in ("apc", "gru")}
    row = next(r for r in m["by_k"] if r["k"] == k and r["tau_obs"] == p.tau_obs[-1])
    for model in ("apc", "gru", "no_context", "copy"):
        score = alone["apc" if model == "apc" else "gru"][model][p.tau_obs[-1]]
        assert score == pytest.approx(row[f"{model}_seeds"][1], abs=1e-6)


def test_seeds_of_an_experiment_that_runs_its_own_set_its_parameter(monkeypatch, tmp_path):
    from apclab.experiments import run_experiment, unseen_rooms

    seen = []
    monkeypatch.setattr(unseen_rooms, "run", lambda ctx: seen.append(ctx.params.seeds) or {})
    run_experiment("unseen-rooms", tmp_path / "a", preset("debug"), "debug", {}, seeds=5)
    run_experiment("unseen-rooms", tmp_path / "b", preset("debug"), "debug", {}, seeds=1)
    assert seen == [5, 2]  # --seeds 5 sets exp.seeds; one seed (the default) keeps the preset's value
    assert not (tmp_path / "a" / "seed-0").exists()  # not run once per seed by seeds.run_seeds
