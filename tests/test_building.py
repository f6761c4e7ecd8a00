"""The third level: floors as worlds of one-cell rooms, buildings, the exact posterior over floors, planning by
level (src/apclab/envs/building.py, experiments/three_level.py)."""

import json

import numpy as np

from apclab.collect import floors as floor_walks
from apclab.config import preset
from apclab.envs.building import CELL, Building, distinct_floors, floor_posterior, floor_table, random_floor
from apclab.envs.layouts import parse_world
from apclab.experiments import run_experiment
from apclab.experiments.three_level import execute, grid_neighbours, plan_level2, plan_level3

# A 1x3 floor: places 0 - 1 - 2 joined in a row; HALF is a table (as a model might generate) without 1 - 2.
OPEN = parse_world("p p p\n[doors]\n0 0 right 0\n0 1 right 0\n", CELL)
RIGHT, LEFT = 3, 2
HALF = np.array([[0, 0, 0, 1], [1, 1, 0, 1], [2, 2, 2, 2]])


def test_floor_table_is_the_floor_s_doors():
    np.testing.assert_array_equal(floor_table(OPEN), [[0, 0, 0, 1], [1, 1, 0, 2], [2, 2, 1, 2]])
    corner = parse_world("p p\np p\n[doors]\n0 0 right 0\n0 0 down 0\n1 0 right 0\n", CELL)
    np.testing.assert_array_equal(floor_table(corner), [[0, 2, 0, 1], [1, 1, 0, 1], [0, 2, 2, 3], [3, 3, 2, 3]])


def test_random_floors_are_connected_and_distinct():
    floors = distinct_floors(3, 3, 6, seed=0)
    assert len({tuple(sorted(f.doors)) for f in floors}) == 6
    for f in floors:
        t = floor_table(f)
        reach = np.zeros((9, 9), dtype=bool)  # places reachable from place 0 by the floor's doors
        reach[0, 0] = True
        for _ in range(9):
            reach[0, t[reach[0]].reshape(-1)] = True
        assert reach[0].all()
    assert random_floor(2, 2, np.random.default_rng(0)).grid_shape == (2, 2)


def test_posterior_over_floors_by_hand():
    tables = np.stack([floor_table(OPEN), HALF])
    slots = np.array([[1, 2], [1, 1], [0, 1]])  # through the door HALF lacks; into its wall; the shared door
    actions = np.array([[RIGHT], [RIGHT], [RIGHT]])
    np.testing.assert_allclose(floor_posterior(tables, slots, actions), [[1, 0], [0, 1], [0.5, 0.5]])


def test_floor_walks_follow_each_floor_and_are_balanced():
    ring = parse_world("p p\np p\n", CELL)  # no [doors]: every neighbour joined
    corner = parse_world("p p\np p\n[doors]\n0 0 right 0\n0 0 down 0\n1 0 right 0\n", CELL)
    ds = floor_walks([ring, corner], 40, 6, seed=3)
    assert ds.obs.shape == (40, 7, 4) and np.bincount(ds.labels).tolist() == [20, 20]
    tables = np.stack([floor_table(ring), floor_table(corner)])
    slots = ds.extra["slots"]
    np.testing.assert_array_equal(tables[ds.labels[:, None], slots[:, :-1], ds.actions], slots[:, 1:])
    np.testing.assert_array_equal(ds.obs.argmax(-1), slots)
    again = floor_walks([ring, corner], 40, 6, seed=3)
    np.testing.assert_array_equal(again.obs, ds.obs)


def test_both_levels_plan_shortest_paths_and_the_third_asks_less():
    floors = distinct_floors(3, 3, 3, seed=1)
    tables = np.stack([floor_table(f) for f in floors])
    b = Building((0, 1, 2, 0, 1, 2), (4, 0, 8, 2, 6))
    f2 = tables[list(b.floors)]
    start, goal = (0, 0), (5, 8)
    path2, cost2 = plan_level2(f2, b, start, goal)
    path3, cost3 = plan_level3(f2, b, start, goal)
    assert path2[0] == start and path2[-1] == goal and path3[-1] == goal
    assert len(path3) == len(path2)  # the route over floors is forced: its legs are shortest on each floor
    assert cost3 < cost2


def test_a_door_the_model_ruled_out_is_found_by_going():
    tables = np.stack([floor_table(OPEN)])
    b = Building((0,), ())
    wrong = HALF[None]  # f2 says 1 - 2 is a wall: the goal looks unreachable
    seen = np.zeros(wrong.shape, dtype=bool)
    for plan in (plan_level2, plan_level3):
        reached, evals, steps = execute(plan, wrong, seen, b, tables, (0, 0), (0, 2), grid_neighbours(1, 3))
        assert reached and steps == 2 and evals > 0
        seen_wall = seen.copy()
        seen_wall[0, 1, RIGHT] = True  # but once someone saw the wall there, it is not tried
        reached, _, _ = execute(plan, wrong, seen_wall, b, tables, (0, 0), (0, 2), grid_neighbours(1, 3))
        assert not reached


def test_three_level_debug(tmp_path):
    run_experiment("three-level", tmp_path, preset("debug"), "debug", {})
    m = json.loads((tmp_path / "metrics.json").read_text())
    for key in ("s3_ari", "s3_accuracy", "s3_ceiling", "unseen_floor_next_place_accuracy",
                "unseen_floor_nearest_known_accuracy"):
        assert key in m
    assert 0 < m["s3_ceiling"] <= 1
    assert [r["floors"] for r in m["by_floors"]] == [2, 4]
    for r in m["by_floors"]:
        assert {"floors", "level3_cost", "level2_cost", "level3_success"} <= set(r)
    assert set(m["bars"]) == {"s3_ari", "level3_cheaper_at_largest", "level3_success"}
    assert m["meets_bars"] == all(m["bars"].values()) and m["bars"]["s3_ari"] == (m["s3_ari"] >= 0.8)
    assert (tmp_path / "s3_clusters.png").is_file() and (tmp_path / "three_level_cost.png").is_file()
