"""The higher level: subgoals read off a transition table, primitive planners' costs, the actor-critic, and the
three hierarchy experiments on the debug preset (one learned lower level shared between them)."""

import json
import shutil

import numpy as np
import pytest

from apclab.agents.actor_critic import A2CAgent, A2CConfig
from apclab.agents.learn import true_subgoals
from apclab.agents.search import (
    distances_to,
    graph_search,
    state_id,
    tree_search,
    tree_search_cost,
    world_table,
)
from apclab.cli import main
from apclab.config import preset
from apclab.envs.gridworld import Layout
from apclab.envs.layouts import load_rooms, load_world
from apclab.experiments import run_experiment
from apclab.models.abstract import reachable, subgoal_cells, value_iteration

pytestmark = pytest.mark.filterwarnings("ignore::FutureWarning")
ROOMS = load_rooms()


def _room_table(name):
    return world_table(Layout.from_rooms([ROOMS[name]]))[None]  # (1, 9, 4)


@pytest.mark.parametrize("name", ["ring", "cross"])
def test_subgoals_and_steps_from_the_true_table(name):
    table = _room_table(name)
    room = ROOMS[name]
    free = room.free.reshape(-1)
    assert (reachable(table, np.array([1]))[0] == free).all()  # the door cell (0, 1) reaches every free cell
    targets = subgoal_cells(table, room.shape)
    assert (targets[0] == true_subgoals(room)).all()
    v = value_iteration(table, targets)[0]
    for g, cell in enumerate(targets[0]):
        if cell >= 0:
            assert (v[g][free] == distances_to(table[0], int(cell))[free]).all()
    # ring: corners are the goal cells; the centre is a wall, so (1, 0) -> (1, 2) takes 4 steps round it
    if name == "ring":
        assert list(targets[0, 4:]) == [0, 2, 6, 8]
        assert distances_to(table[0], 5)[3] == 4


def test_tree_search_cost_counts_what_the_enumerated_tree_search_does():
    layout = Layout.from_world(load_world(None, ROOMS))
    table = world_table(layout)
    rng = np.random.default_rng(0)
    free = np.flatnonzero(np.concatenate([layout.free[s].reshape(-1) for s in range(layout.n_slots)]))
    checked = 0
    while checked < 25:
        a, b = (int(x) for x in rng.choice(free, 2))
        d = int(distances_to(table, b)[a])
        if d > 7:
            continue
        assert tree_search_cost(table, a, b) == tree_search(table, a, b, max_depth=8)
        dist, evals, actions = graph_search(table, a, b)
        assert dist == d and len(actions) == d and evals <= 4 * len(free)
        x = a
        for act in actions:
            x = int(table[x, act])
        assert x == b
        checked += 1
    # far goals: the tree's cost is at least every node above the goal's depth
    a, b = state_id(layout, 0, (0, 0)), state_id(layout, 8, (2, 2))
    depth, cost = tree_search_cost(table, a, b)
    assert depth == graph_search(table, a, b)[0] and cost > sum(4**k for k in range(1, depth))


def test_actor_critic_learns_a_fixed_goal_in_one_room():
    layout = Layout.from_rooms([ROOMS["ring"]])
    table = world_table(layout)
    agent = A2CAgent(table, A2CConfig(envs=8, lr=3e-3), seed=0)
    start, goal = state_id(layout, 0, (0, 0)), state_id(layout, 0, (2, 2))
    best = 1.0 - 0.01 * int(distances_to(table, goal)[start])
    returns = [agent.episode(start, goal, 40) for _ in range(150)]
    assert np.mean(returns[:5]) < 0.9 * best  # a random policy is far from optimal ...
    assert np.mean(returns[-10:]) >= 0.9 * best  # ... and learning gets it within 10%


@pytest.fixture(scope="module")
def hierarchy_runs(tmp_path_factory):
    """Run the three experiments on debug, sharing the trained lower-level model (runs/rooms)."""
    root = tmp_path_factory.mktemp("hierarchy")
    out = {}
    for name in ("planning", "changing-goals", "new-world"):
        if out:
            shutil.copytree(root / "planning" / "runs", root / name / "runs")
        metrics = run_experiment(name, root / name, preset("debug"), "debug", {})
        on_disk = json.loads((root / name / "metrics.json").read_text())
        assert set(metrics) <= set(on_disk) and list((root / name).glob("*.png"))
        out[name] = metrics
    return out


def test_planning_debug(hierarchy_runs):
    m = hierarchy_runs["planning"]
    assert m["policy_success_rate"] >= 0.95  # the learned policy reaches each subgoal of both 3x3 rooms
    assert m["success_rate"] == 1.0
    assert m["apc_path_over_optimal"] <= 1.1
    far = m["by_distance"][-1]
    assert far["distance_rooms"] == 4 and far["mpc_tree_cost"] >= 100 * far["apc_cost"]
    assert m["places_found"] == 9 and m["f2_open_accuracy"] >= 0.9
    for row in m["by_distance"]:
        assert set(row) >= {"distance_rooms", "apc_cost", "mpc_tree_cost", "mpc_graph_cost", "apc_path_steps",
                            "optimal_path_steps"}
        assert row["apc_path_steps"] >= row["optimal_path_steps"]


def test_changing_goals_debug(hierarchy_runs):
    m = hierarchy_runs["changing-goals"]
    assert m["apc_recovery_max"] <= 2
    assert m["apc_mean_return_after_changes"] >= 0.9 * m["optimal_mean_return_after_changes"]
    assert m["ac_mean_return_after_changes"] <= m["optimal_mean_return_after_changes"]
    assert len(m["apc_returns"]) == len(m["ac_returns"]) == 12


def test_new_world_debug(hierarchy_runs):
    m = hierarchy_runs["new-world"]
    assert m["final_success_rate"] == 1.0
    assert m["reuse_primitive_steps_to_solve"] < m["scratch_primitive_steps_to_solve"]


def test_experiment_world_file_errors(tmp_path, capsys):
    assert main(["experiment", "planning", "--preset", "debug", "--world", str(tmp_path / "none.world"),
                 "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "none.world" in err[0]
    bad = tmp_path / "bad.world"
    bad.write_text("ring kitchen\n")
    assert main(["experiment", "planning", "--preset", "debug", "--world", str(bad),
                 "--out", str(tmp_path / "out2")]) == 2
    assert "bad.world" in capsys.readouterr().err
