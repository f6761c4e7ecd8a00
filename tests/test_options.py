"""Abstract actions learned as inferred a2 (src/apclab/agents/options.py) and the learned-subgoals experiment."""

import json
from importlib import resources

import numpy as np
import pytest
import torch

from apclab.agents.options import (
    OptionNet,
    exit_segments,
    find_exits,
    fit_options,
    greedy_paths,
    imagine,
    infer_a2,
    offered_actions,
    place_key,
)
from apclab.agents.search import world_table
from apclab.cli import main
from apclab.config import preset
from apclab.envs.gridworld import Layout
from apclab.envs.layouts import load_rooms, parse_rooms, parse_world
from apclab.experiments import run_experiment
from apclab.models.abstract import value_iteration

ROOM = parse_rooms("[r]\n.....\n.#...\n..#..\n...#.\n.....\n")["r"]
W = 5


def room_table() -> np.ndarray:
    """(25, 4) the true table of ROOM (moves off its edge stay)."""
    return world_table(Layout.from_rooms([ROOM]))


EXITS = [(0, 2, 0), (0, 14, 3), (0, 20, 2)]  # (place, cell, move): top middle up, right middle right, corner left


def test_greedy_paths_are_shortest_paths_that_end_with_the_exit_move():
    table = room_table()
    cells, actions, mask = greedy_paths(table, 14, 3)
    dist = value_iteration(table[None], np.array([[14]]))[0, 0]
    assert len(cells) == ROOM.free.sum()  # every free cell reaches the door cell
    for row in range(len(cells)):
        n = int(mask[row].sum())
        assert n == dist[cells[row, 0]] + 1
        cell = cells[row, 0]
        for t in range(n - 1):
            cell = table[cell, actions[row, t]]
            assert cell == cells[row, t + 1]
        assert cell == 14 and actions[row, n - 1] == 3


def test_a2_inferred_for_a_batch_equals_each_segment_alone():
    torch.manual_seed(0)
    net = OptionNet(25, 3, 4)
    table = room_table()
    seg = exit_segments({0: table}, {0: np.zeros(3, dtype=np.float32)}, EXITS)
    together = infer_a2(net, seg, steps=15)
    for i in (0, len(seg) // 2, len(seg) - 1):
        alone = infer_a2(net, seg, np.array([i]), steps=15)
        torch.testing.assert_close(alone[0], together[i], atol=1e-5, rtol=1e-5)


def test_learned_abstract_actions_are_the_exits_and_reach_them():
    table = room_table()
    s2 = {0: np.zeros(3, dtype=np.float32)}
    seg = exit_segments({0: table}, s2, EXITS)
    torch.manual_seed(0)
    net = OptionNet(25, 3, 4)
    fit = fit_options(net, seg, updates=400, seed=0)
    assert fit["option_nll"] < 0.1
    a2 = infer_a2(net, seg, steps=100).numpy()
    exits = {e: (1, 0) for e in EXITS}  # the map: each exit leads somewhere
    offered = offered_actions(net, seg, a2, {0: table}, s2, exits)[0][0]
    assert len(offered) == len(EXITS)  # one abstract action per exit, found from the a2 alone
    free = np.flatnonzero(ROOM.free.reshape(-1))
    reached = set()
    for code in offered:
        end, move, _ = imagine(net, np.repeat(table[None], len(free), 0), np.zeros((len(free), 3), np.float32),
                               np.repeat(code[None], len(free), 0), free, 50)
        outcome, count = np.unique(end * 4 + move, return_counts=True)
        best = int(outcome[count.argmax()])
        assert count.max() >= 0.9 * len(free)
        reached.add((0, best // 4, best % 4))
    assert reached == set(EXITS)


def test_random_walkers_map_each_door_to_where_it_leads():
    rooms = load_rooms()
    world = parse_world("kitchen bedroom\nstudy hall\n[doors]\n0 0 right 0\n0 1 down 1\n1 0 right 2\n", rooms)
    layout = Layout.from_world(world)
    h, w = layout.room_shape
    b = 8
    start = layout.free_cells(0)[0]
    found, seen = find_exits(layout, np.zeros(b, dtype=np.int64), np.tile(start, (b, 1)),
                             np.tile(layout.slot_cell[0], (b, 1)), 2000, np.random.default_rng(0))
    truth = {}
    for s in range(layout.n_slots):
        for r, c, m in zip(*np.nonzero(layout.door_to[s] >= 0), strict=True):
            dest = int(layout.door_to[s, r, c, m])
            slot2, cell2 = divmod(dest, h * w)
            truth[(place_key(layout.slot_cell[s]), int(r * w + c), int(m))] = (place_key(layout.slot_cell[slot2]),
                                                                               cell2)
    assert found == truth  # every door side, and the place and cell it leads to, dead-reckoned
    # what the walkers saw inside rooms is what the true dynamics do there
    slot_of = {place_key(layout.slot_cell[s]): s for s in range(layout.n_slots)}
    slots = np.array([slot_of[int(k)] for k in seen[:, 0]])
    ns, npos = layout.step(slots, np.stack(np.divmod(seen[:, 1], w), 1), seen[:, 2])
    np.testing.assert_array_equal(npos[:, 0] * w + npos[:, 1], seen[:, 3])
    assert (ns == slots).all()


@pytest.fixture(scope="module")
def learned_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("learned-subgoals")
    run_experiment("learned-subgoals", out, preset("debug"), "debug", {})
    return json.loads((out / "metrics.json").read_text()), out


def test_learned_subgoals_debug(learned_run):
    m, out = learned_run
    for arm in ("fixed", "learned"):
        for key in ("success_rate", "path_over_optimal", "apc_cost", "actions_per_room"):
            assert key in m[arm]
    # In the test world the top-left kitchen has no door at an edge middle: the fixed set never leaves it.
    assert m["fixed"]["success_rate"] < 1.0
    assert m["fixed"]["actions_per_room"] <= 4
    assert m["door_sides_found"] <= m["door_sides"]
    assert m["bars"] == {"learned_success_rate": m["learned"]["success_rate"] == 1.0,
                         "fixed_success_rate_below_1": True} and m["meets_bars"] == all(m["bars"].values())
    assert (out / "subgoal_policies.png").is_file() and (out / "subgoal_arms.png").is_file()


def test_fixed_exit_experiments_refuse_a_world_with_doors_off_the_middle(tmp_path, capsys):
    world = resources.files("apclab.assets").joinpath("doors.world")
    code = main(["experiment", "planning", "--preset", "debug", "--world", str(world), "--out", str(tmp_path / "p")])
    assert code == 2
    err = capsys.readouterr().err
    assert "the fixed exits at edge middles" in err and "learned-subgoals" in err
    assert not (tmp_path / "p" / "metrics.json").exists()
