"""The exact ceilings (bayes.py) against brute-force enumeration on small rooms of unequal size, and a case
worked by hand. Rooms of unequal size are what makes the posterior differ from uniform over consistent rooms."""

from __future__ import annotations

import dataclasses
import itertools
from fractions import Fraction

import numpy as np
import pytest

from apclab.bayes import predictive_ceiling, room_ceiling, room_posterior
from apclab.envs.gridworld import Layout, observe
from apclab.envs.layouts import parse_rooms

# Three 3x3 rooms with 9, 7 and 5 free cells.
ROOMS = list(parse_rooms("[open]\n...\n...\n...\n[bar]\n...\n.#.\n#..\n[cross]\n#.#\n...\n#.#\n").values())


def walks(layout: Layout, tau: int, mode: str):
    """Every (room, start cell, action sequence) of `tau` steps, with its probability and observations."""
    rows, probs, slots = [], [], []
    free = layout.free.reshape(layout.n_slots, -1)
    for r in range(layout.n_slots):
        cells = np.flatnonzero(free[r])
        for cell, acts in itertools.product(cells, itertools.product(range(4), repeat=tau)):
            pos = np.array([divmod(int(cell), layout.room_shape[1])])
            slot = np.array([r])
            obs = [observe(layout, slot, pos, mode)[0]]
            for a in acts:
                slot, pos = layout.step(slot, pos, np.array([a]))
                obs.append(observe(layout, slot, pos, mode)[0])
            rows.append((np.stack(obs), np.array(acts, dtype=np.int64)))
            probs.append(Fraction(1, layout.n_slots) / len(cells) / 4**tau)
            slots.append(r)
    obs = np.stack([o for o, _ in rows])
    actions = np.stack([a for _, a in rows]) if tau else np.zeros((len(rows), 0), dtype=np.int64)
    return obs, actions, probs, slots


def brute_posterior(layout: Layout, obs: np.ndarray, actions: np.ndarray, mode: str) -> np.ndarray:
    """P(room | o_0..o_t) by enumerating, one at a time, every start cell of every room."""
    free = layout.free.reshape(layout.n_slots, -1)
    n, t1 = obs.shape[:2]
    out = np.zeros((n, layout.n_slots, t1))
    for i in range(n):
        like = np.zeros((layout.n_slots, t1))
        for r in range(layout.n_slots):
            cells = np.flatnonzero(free[r])
            for cell in cells:
                slot, pos = np.array([r]), np.array([divmod(int(cell), layout.room_shape[1])])
                ok = True
                for t in range(t1):
                    if t:
                        slot, pos = layout.step(slot, pos, actions[i, t - 1 : t])
                    ok = ok and bool((observe(layout, slot, pos, mode)[0] == obs[i, t]).all())
                    like[r, t] += ok / len(cells)
        out[i] = like / like.sum(axis=0)
    return out


@pytest.mark.parametrize("mode", ["position", "patch"])
def test_posterior_equals_brute_force_on_rooms_of_unequal_size(mode):
    layout = Layout.from_rooms(ROOMS)
    obs, actions, probs, _ = walks(layout, 2, mode)
    post = room_posterior(layout, obs, actions, mode)
    np.testing.assert_allclose(post, brute_posterior(layout, obs, actions, mode), atol=1e-12)
    if mode == "position":  # not the uniform posterior over consistent rooms, which these rooms' sizes rule out
        consistent = post > 0
        assert not np.allclose(post, consistent / consistent.sum(axis=1, keepdims=True))


def test_ceiling_is_the_expected_largest_posterior_worked_by_hand():
    # 'open' (9 free cells) and 'cross' (5, all of them free in 'open'): a start cell free in both gives
    # P(open) : P(cross) = 1/9 : 1/5, so max = 9/14; the 4 cells only 'open' has give 1. Expected over the
    # generative distribution: 1/2 (5/9 * 9/14 + 4/9) + 1/2 * 9/14 = 13/18 (a uniform posterior says 11/18).
    layout = Layout.from_rooms([ROOMS[0], ROOMS[2]])
    obs, actions, probs, _ = walks(layout, 0, "position")
    best = room_posterior(layout, obs, actions, "position").max(axis=1)[:, 0]
    expected = sum(float(p) * b for p, b in zip(probs, best, strict=True))
    assert abs(expected - 13 / 18) < 1e-12
    # the ceiling of a data set is that largest posterior averaged over its walks
    assert room_ceiling(room_posterior(layout, obs[:3], actions[:3], "position"))[0] == pytest.approx(best[:3].mean())


def test_predictive_ceiling_equals_brute_force():
    layout = Layout.from_rooms(ROOMS)
    obs, actions, _, _ = walks(layout, 3, "patch")
    rng = np.random.default_rng(0)
    pick = rng.choice(len(obs), size=60, replace=False)
    obs, actions = obs[pick], actions[pick]
    got = predictive_ceiling(layout, obs, actions, "patch", first=1)
    free = layout.free.reshape(layout.n_slots, -1)
    want = []
    for t in range(1, 3):  # predict o_{t+1} from o_0..o_t
        acc = []
        for i in range(len(obs)):
            mass: dict[bytes, float] = {}
            for r in range(layout.n_slots):
                cells = np.flatnonzero(free[r])
                for cell in cells:
                    slot, pos = np.array([r]), np.array([divmod(int(cell), layout.room_shape[1])])
                    ok = bool((observe(layout, slot, pos, "patch")[0] == obs[i, 0]).all())
                    for s in range(1, t + 2):
                        slot, pos = layout.step(slot, pos, actions[i, s - 1 : s])
                        o = observe(layout, slot, pos, "patch")[0]
                        if s <= t:
                            ok = ok and bool((o == obs[i, s]).all())
                    if ok:
                        mass[o.tobytes()] = mass.get(o.tobytes(), 0.0) + 1 / len(cells)
            acc.append(max(mass.values()) / sum(mass.values()))
        want.append(np.mean(acc))
    np.testing.assert_allclose(got, want, atol=1e-12)
    assert got.shape == (2,) and np.all(got <= 1.0) and np.all(got > 0.3)


def test_trivial_baselines_against_the_walks_positions(five_rooms):
    """Copying the last observation is right exactly where the agent bumped into a wall or an edge."""
    from apclab import collect
    from apclab.evaluation import bayes_ceiling, map_labels, trivial_baselines

    train, ev = collect.rooms(five_rooms, 1000, 8, seed=1), collect.rooms(five_rooms, 400, 8, seed=2)
    m = trivial_baselines(train, ev, map_labels(train.label_names, ev), 5, 1000)
    pos = ev.extra["positions"]
    stayed = (pos[:, 1:] == pos[:, :-1]).all(-1)
    assert m["copy_next_state_accuracy"] == pytest.approx(stayed.mean(), abs=1e-6)
    assert 0.2 < m["copy_next_state_accuracy"] < 0.7
    # the first cell alone says little about the room; the whole walk more, but no more than its ceiling allows
    ceiling = bayes_ceiling(ev)
    assert m["raw_first_knn_room_accuracy"] < ceiling[0] + 0.08
    assert m["raw_first_knn_room_accuracy"] < m["raw_walk_knn_room_accuracy"] < ceiling[-1] + 0.05


def test_the_raw_knn_baseline_takes_every_tie_and_does_not_depend_on_the_references_order():
    """Raw one-hot observations tie at every distance. The vote (analysis.knn_accuracy_with_ties) counts every
    reference as near as the k-th, and a tie between labels scores 1/m: against a brute-force loop on integer
    points, the same for the reference set in any order, and scikit-learn's where nothing ties."""
    from apclab.analysis import knn_accuracy, knn_accuracy_with_ties

    rng = np.random.default_rng(0)
    ref, ref_labels = rng.integers(0, 2, (300, 6)).astype(np.float32), rng.integers(0, 4, 300)
    x, labels = rng.integers(0, 2, (120, 6)).astype(np.float32), rng.integers(0, 4, 120)
    by_hand = 0.0
    for q, y in zip(x, labels, strict=True):
        d = ((ref - q) ** 2).sum(1)
        kth = np.sort(d)[4]
        votes = np.bincount(ref_labels[d <= kth], minlength=4)
        top = np.flatnonzero(votes == votes.max())
        by_hand += (y in top) / len(top)
    got = knn_accuracy_with_ties(ref, ref_labels, x, labels, 5, chunk=7)
    assert got == pytest.approx(by_hand / len(x), abs=1e-12)
    for _ in range(3):
        order = rng.permutation(len(ref))
        assert knn_accuracy_with_ties(ref[order], ref_labels[order], x, labels, 5) == pytest.approx(got, abs=1e-12)
    orders = {knn_accuracy(ref[o], ref_labels[o], x, labels, 5) for o in (rng.permutation(300) for _ in range(6))}
    assert len(orders) > 1  # scikit-learn's ties go to the earlier reference: its score moves with the order
    # no ties (continuous points, two labels and an odd k): the same as scikit-learn's
    cont, cont_x, two, two_x = rng.normal(size=(300, 6)), rng.normal(size=(120, 6)), ref_labels % 2, labels % 2
    assert knn_accuracy_with_ties(cont, two, cont_x, two_x, 5) == knn_accuracy(cont, two, cont_x, two_x, 5)


def test_walks_seen_in_training_are_found(five_rooms):
    from apclab import collect
    from apclab.evaluation import seen_in_training

    train = collect.rooms(five_rooms, 2000, 2, seed=1)
    test = collect.rooms(five_rooms, 300, 2, seed=2)
    seen = seen_in_training(train, test)
    # by hand: a test walk is seen when some training walk has its observations and actions
    pairs = {(tr_o.tobytes(), tr_a.tobytes()) for tr_o, tr_a in zip(train.obs, train.actions, strict=True)}
    expected = np.array([(o.tobytes(), a.tobytes()) in pairs for o, a in zip(test.obs, test.actions, strict=True)])
    np.testing.assert_array_equal(seen, expected)
    assert 0.3 < seen.mean() < 1.0  # walks of 2 steps in five 5x5 rooms repeat often
    as_float = dataclasses.replace(test, obs=test.obs.astype(np.float32))  # the same walks stored as float32
    np.testing.assert_array_equal(seen_in_training(train, as_float), expected)
    long_train, long_test = collect.rooms(five_rooms, 50, 15, seed=1), collect.rooms(five_rooms, 50, 15, seed=3)
    assert not seen_in_training(long_train, long_test).any()


def test_unseen_scores_equal_an_evaluation_of_the_unseen_walks_alone(tiny_run, five_rooms):
    from apclab import collect, data
    from apclab.evaluation import evaluate, seen_in_training
    from apclab.training import load_run

    model, cfg, _ = load_run(tiny_run.run)
    train = data.load(tiny_run.data)
    fresh = collect.rooms(five_rooms, 30, 4, seed=9)
    both = collect.concat([train.subset(np.arange(12)), fresh])  # 12 of 42 walks were trained on
    m = evaluate(model, cfg, train, both)
    seen = seen_in_training(train, both)
    assert m["test_walks_in_training_share"] == pytest.approx(seen.mean()) and seen[:12].all()
    alone = evaluate(model, cfg, train, both.subset(np.flatnonzero(~seen)), overlap=False)
    assert m["unseen_n_episodes"] == int((~seen).sum())
    for k in ("room_accuracy", "bayes_room_accuracy", "next_state_accuracy", "future_next_state_accuracy"):
        assert m[f"unseen_{k}"] == pytest.approx(alone[k], abs=1e-6), k

