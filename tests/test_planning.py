"""The higher level: subgoals read off a transition table, primitive planners' costs, the actor-critic, generated
rooms and worlds, and the hierarchy experiments on the debug preset (one learned lower level shared between the
three on the built-in world; planning-scale learns its own)."""

import json
import shutil

import numpy as np
import pytest

from apclab.agents.actor_critic import A2CAgent, A2CConfig
from apclab.agents.hierarchy import _legs, consistent_walls
from apclab.agents.learn import true_subgoals
from apclab.agents.search import (
    astar_search,
    distances_to,
    graph_search,
    state_id,
    tree_search,
    tree_search_cost,
    world_coords,
    world_table,
)
from apclab.cli import main
from apclab.config import preset
from apclab.envs.gridworld import Layout
from apclab.envs.layouts import LayoutError, _connected, load_rooms, load_world, random_rooms, random_world
from apclab.experiments import run_experiment
from apclab.experiments.planning_scale import _grows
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


def test_astar_and_room_legs_find_shortest_paths():
    rooms = random_rooms(7, 3, seed=4)
    layout = Layout.from_world(random_world(rooms, 3, 4, seed=4))
    table, coords = world_table(layout), world_coords(layout)
    rng = np.random.default_rng(1)
    free = np.flatnonzero(np.concatenate([layout.free[s].reshape(-1) for s in range(layout.n_slots)]))
    for _ in range(30):
        a, b = (int(x) for x in rng.choice(free, 2))
        dist, graph_cost, _ = graph_search(table, a, b)
        astar_dist, astar_cost = astar_search(table, coords, a, b)
        assert astar_dist == dist == distances_to(table, b)[a]
        assert astar_cost <= 4 * len(free)
    # A* expands only towards the goal: far cheaper than breadth-first search on a long query
    last = layout.n_slots - 1
    a = state_id(layout, 0, tuple(int(v) for v in layout.free_cells(0)[0]))
    b = state_id(layout, last, tuple(int(v) for v in layout.free_cells(last)[-1]))
    assert astar_search(table, coords, a, b)[1] * 2 < graph_search(table, a, b)[1]
    # one room's legs: breadth-first distances to several cells at once, and what they read
    room = world_table(Layout.from_rooms([rooms["r7-0"]]))
    cells = set(int(c) for c in np.flatnonzero(rooms["r7-0"].free.reshape(-1))[::5])
    reads: set = set()
    legs = _legs(room, 24, cells, reads)
    assert legs == {c: int(distances_to(room, c)[24]) for c in cells}
    assert 0 < len(reads) <= 4 * 49 and all(0 <= x < 49 and 0 <= a < 4 for x, a in reads)


def test_generated_rooms_and_worlds():
    rooms = random_rooms(9, 4, seed=3)
    assert list(rooms) == ["r9-0", "r9-1", "r9-2", "r9-3"] and rooms == random_rooms(9, 4, seed=3)
    assert rooms != random_rooms(9, 4, seed=4)
    for r in rooms.values():
        assert r.shape == (9, 9) and _connected(r.free)
        assert r.free[0, 4] and r.free[8, 4] and r.free[4, 0] and r.free[4, 8]  # the door cells
    world = random_world(rooms, 10, 10, seed=0)
    layout = Layout.from_world(world)
    assert layout.n_slots == 100 and set(world.rooms) <= set(rooms)
    table = world_table(layout)
    start = state_id(layout, 0, (4, 4))
    reach = distances_to(table, start)  # every free cell of every room reaches the start, so all are reachable
    free = np.concatenate([layout.free[s].reshape(-1) for s in range(layout.n_slots)])
    assert (reach[free] >= 0).all()
    with pytest.raises(LayoutError, match="odd side"):
        random_rooms(6, 2, seed=0)


def test_ratio_flag_is_false_when_the_saving_does_not_grow():
    rise = [{"rooms": r, "room_side": s, "graph_over_apc": r * s / 10} for r in (9, 25) for s in (5, 7)]
    assert _grows(rise, "room_side", "rooms") and _grows(rise, "rooms", "room_side")
    flat = [{**r, "graph_over_apc": 2.0} for r in rise]
    assert not _grows(flat, "room_side", "rooms") and not _grows(flat, "rooms", "room_side")
    assert not _grows(rise[:1], "room_side", "rooms")  # one point shows nothing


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
    """Run the three experiments on debug, sharing the trained lower-level model (runs/rooms). Its tests are one
    xdist_group, so under `-n 2 --dist loadgroup` one worker builds it, once."""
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


@pytest.mark.xdist_group("hierarchy")
def test_planning_debug(hierarchy_runs):
    m = hierarchy_runs["planning"]
    assert m["goal_cells"] == "any"
    assert m["policy_success_rate"] >= 0.95  # the learned policy reaches each subgoal of both 3x3 rooms
    assert m["success_rate"] == 1.0
    assert m["apc_path_over_optimal"] <= 1.2
    far = m["by_distance"][-1]
    assert m["by_distance"][0]["distance_rooms"] == 1  # goals in rooms other than the start room
    assert far["distance_rooms"] == 4 and far["mpc_tree_cost"] >= 100 * far["apc_cost"]
    assert m["places_found"] == 9 and m["f2_open_accuracy"] >= 0.9
    for row in m["by_distance"]:
        assert set(row) >= {"distance_rooms", "apc_cost", "mpc_tree_cost", "mpc_graph_cost", "astar_cost",
                            "apc_astar_cost", "apc_path_steps", "optimal_path_steps"}
        assert row["apc_path_steps"] >= row["optimal_path_steps"]


@pytest.mark.xdist_group("hierarchy")
def test_changing_goals_debug(hierarchy_runs):
    m = hierarchy_runs["changing-goals"]
    assert m["goal_cells"] == "any"
    agents = m["agents"]
    assert set(agents) == {"apc", "flat_model_based", "a2c", "a2c_options"}
    best = m["optimal_return_after_change"]
    for name, a in agents.items():
        assert {"recovery_episodes", "return_after_change"} <= set(a)
        assert a["return_after_change"] <= best + 1e-9, name
    for name in ("apc", "flat_model_based"):  # the model-based agents find the moved goal within two episodes
        assert agents[name]["recovery_max"] <= 2 and agents[name]["return_after_change"] >= 0.8 * best
        assert agents[name]["evaluations_per_decision"] > 0
    assert len(m["returns"]["apc"]) == len(m["returns"]["a2c_options"]) == len(m["optimal_returns"]) == 12


@pytest.mark.xdist_group("hierarchy")
def test_new_world_debug(hierarchy_runs):
    m = hierarchy_runs["new-world"]
    assert m["final_success_rate"] == 1.0
    runs = m["scratch_by_budget"]  # the from-scratch learner was run, budget by budget, until it matched
    assert runs and all(r["primitive_steps"] == r["lower_level_transitions"] + r["explore_primitive_steps"]
                        for r in runs)
    if m["scratch_reached_target"]:
        assert m["scratch_primitive_steps"] == runs[-1]["primitive_steps"]
        assert runs[-1]["success_rate"] >= m["scratch_target_success_rate"]
        assert m["reuse_primitive_steps_to_solve"] < m["scratch_primitive_steps"]
    else:
        assert m["scratch_primitive_steps"] is None and len(runs) == 2


def test_planning_scale_debug(tmp_path):
    m = run_experiment("planning-scale", tmp_path, preset("debug"), "debug", {})
    assert m["goal_cells"] == "any"
    assert m["lower_level_inference"]["steps_per_transition"] == 1 and m["lower_level_inference"]["eta"] == 0.1
    rows = m["by_size"]
    assert [(r["rooms"], r["room_side"]) for r in rows] == [(4, 5), (9, 5)]
    for r in rows:
        assert {"success_rate", "path_over_optimal", "apc_cost", "graph_cost", "astar_cost", "apc_astar_cost",
                "one_off_cost"} <= set(r)
        assert r["success_rate"] >= 0.75 and r["path_over_optimal"] >= 1.0
        assert r["graph_cost"] > r["apc_cost"] > 0 and r["one_off_cost"] > r["explore_primitive_steps"]
    assert (tmp_path / "planning_scale.png").is_file() and (tmp_path / "world-5-3x3.world").is_file()
    assert load_world(tmp_path / "world-5-3x3.world", load_rooms(tmp_path / "rooms-5.rooms")).grid_shape == (3, 3)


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


def _lower_of(room, policy=None):
    from apclab.agents.hierarchy import Lower

    return Lower(model=None, inference=None, policy=policy, shape=room.shape)


def test_table_walk_corrects_what_the_model_got_wrong():
    """A learned table that is wrong on the way (it opens walls that are there) still gets the walker to its
    target: each step that ends elsewhere than predicted corrects the agent's copy of the table, and the walk
    goes round. The caller's table is left as it was."""
    rooms = random_rooms(7, 1, seed=2)
    room = next(iter(rooms.values()))
    layout = Layout.from_rooms([room])
    true = world_table(layout)  # (49, 4): one room, so state ids are cell indices
    free = np.flatnonzero(room.free.reshape(-1))
    walls = np.flatnonzero(~room.free.reshape(-1))
    assert len(walls)
    lower = _lower_of(room)
    rng = np.random.default_rng(0)
    wrong_steps = 0
    for _ in range(20):
        start, target = (int(x) for x in rng.choice(free, 2, replace=False))
        # The model believes every wall cell is free: moves into walls lead where an open grid would.
        table = true.copy()
        h, w = room.shape
        for c in range(h * w):
            r, col = divmod(c, w)
            for a, (dr, dc) in enumerate(((-1, 0), (1, 0), (0, -1), (0, 1))):
                rr, cc = r + dr, col + dc
                if 0 <= rr < h and 0 <= cc < w:
                    table[c, a] = rr * w + cc
        kept = table.copy()
        pos = np.array([divmod(start, w)])
        _, _, steps, done, crossed = lower.run_to_cell(layout, np.zeros(1, dtype=np.int64), pos, table[None],
                                                       np.array([target]), max_steps=4 * h * w)
        assert done[0] and crossed[0] < 0
        optimal = int(distances_to(true, target)[start])
        assert steps[0] >= optimal
        wrong_steps += int(steps[0]) - optimal
        np.testing.assert_array_equal(table, kept)
    assert wrong_steps > 0  # the wrong table did cost detours: the corrections were exercised


def test_a_walk_through_a_door_onto_the_targets_index_is_a_crossing_not_arrival():
    """A wrong table leads the walker up through the north door while it heads for the south door cell, and
    it lands on the next room's south door cell: the same index as its target, in another room. That is a
    crossing (the walk ends there, `crossed` up, not done), and an exit by the table does not then take its exit
    move from there, which would step back through the door and leave the agent believing it went the other
    way (the exploration's dead reckoning then placed rooms outside the world)."""
    layout = Layout.from_world(load_world(None, ROOMS))  # 3 x 3 rooms of 3 x 3 cells
    slot = [tuple(int(x) for x in c) for c in layout.slot_cell].index((1, 0))  # doors north and south
    north = [tuple(int(x) for x in c) for c in layout.slot_cell].index((0, 0))
    room = ROOMS[layout.room_names[int(layout.slot_room[slot])]]
    table = world_table(Layout.from_rooms([room]))[None].copy()
    up, down, north_door, south_door = 0, 1, 1, 7
    table[0, north_door, up] = south_door  # the model's mistake: up from the north door leads to the south door
    lower = _lower_of(room)
    start = np.array([[0, 1]])
    s, p, steps, done, crossed = lower.run_to_cell(layout, np.array([slot]), start.copy(), table,
                                                   np.array([south_door]), max_steps=10)
    assert (int(s[0]), tuple(p[0]), int(crossed[0]), bool(done[0]), int(steps[0])) == (north, (2, 1), up, False, 1)
    s, p, steps, done, crossed = lower.run_exit(layout, np.array([slot]), start.copy(), np.array([down]), None,
                                                max_steps=10, table=table, policy=False)
    assert (int(s[0]), tuple(p[0]), int(crossed[0]), bool(done[0])) == (north, (2, 1), up, False)


def test_optimistic_walker_tries_walls_the_table_made_up():
    """A learned table that closes openings that are there (up and down out of the start's row bump, in the
    model) gives the plain walker no way to a target in another row: it presses its first move, into a true
    wall, for its whole budget. The optimistic walker tries those unseen walls, only because its table gives
    no way, and gets there; told that every entry was witnessed (`known`), it believes the walls as the plain
    one does; where the table is right, both walk the same shortest path."""
    room = next(iter(random_rooms(7, 1, seed=2).values()))
    layout = Layout.from_rooms([room])
    true = world_table(layout)
    h, w = room.shape
    free = np.flatnonzero(room.free.reshape(-1))
    starts = [int(c) for c in free if true[c, 0] == c and true[c, 1] != c]  # below a true wall
    assert starts
    plain, hopeful = _lower_of(room), _lower_of(room)
    hopeful.optimistic = True
    slot, budget = np.zeros(1, dtype=np.int64), 4 * h * w
    for start in starts:
        target = np.array([next(int(c) for c in free[::-1] if c // w != start // w)])
        table = true.copy()
        for c in range(h * w):
            if c // w == start // w:
                table[c, 0] = table[c, 1] = c
        pos = np.array([divmod(start, w)])
        *_, steps, done, _ = plain.run_to_cell(layout, slot, pos.copy(), table[None], target, budget)
        assert not done[0] and steps[0] == budget
        *_, done, crossed = hopeful.run_to_cell(layout, slot, pos.copy(), table[None], target, budget)
        assert done[0] and crossed[0] < 0
        told = hopeful.run_to_cell(layout, slot, pos.copy(), table[None], target, budget,
                                   known=np.ones((1, h * w, 4), dtype=bool))
        assert not told[3][0]
        a = plain.run_to_cell(layout, slot, pos.copy(), true[None], target, budget)
        b = hopeful.run_to_cell(layout, slot, pos.copy(), true[None], target, budget)
        assert a[2][0] == b[2][0] == int(distances_to(true, int(target[0]))[start])


def test_consistent_walls_open_made_up_walls_into_cells_known_to_be_free_and_keep_the_real_ones():
    """A table that makes up walls (moves into free cells that stay put) is repaired where the cell is known to
    be free (stood on, or entered by the table from a free cell); true walls stay, and so do made-up walls into
    a cell the table never enters, or that were witnessed; the true table is left as it is."""
    room = next(iter(random_rooms(7, 1, seed=2).values()))
    layout = Layout.from_rooms([room])
    true = world_table(layout)
    n = true.shape[0]
    free = room.free.reshape(-1)
    visited = np.zeros((1, n), dtype=bool)
    visited[0, np.flatnonzero(free)[0]] = True  # one cell stood on: the rest is found through the table
    none_known = np.zeros((1, n, 4), dtype=bool)
    assert np.array_equal(consistent_walls(true[None], none_known, visited, room.shape)[0], true)
    moves = np.argwhere((true != np.arange(n)[:, None]) & free[:, None])  # (cell, action) that move
    entries = np.bincount(true[moves[:, 0], moves[:, 1]], minlength=n)
    made_up, hit = [], set()
    for c, a in moves[np.random.default_rng(0).permutation(len(moves))]:  # one entry of each of 12 cells
        if entries[true[c, a]] >= 2 and true[c, a] not in hit and len(made_up) < 12:
            made_up.append((c, a))
            hit.add(int(true[c, a]))
    made_up = np.array(made_up)
    broken = true.copy()
    broken[made_up[:, 0], made_up[:, 1]] = made_up[:, 0]  # walls made up where the room is open
    fixed = consistent_walls(broken[None], none_known, visited, room.shape)[0]
    assert np.array_equal(fixed, true)  # each made-up wall's cell is entered from another side
    known = none_known.copy()
    known[0, made_up[0, 0], made_up[0, 1]] = True  # witnessed as a bump (the walk said so): kept
    assert fixed[made_up[0, 0], made_up[0, 1]] != consistent_walls(broken[None], known, visited,
                                                                    room.shape)[0, made_up[0, 0], made_up[0, 1]]
    sealed = true.copy()
    cell = int(true[made_up[1, 0], made_up[1, 1]])  # a free cell the table never lets anyone enter
    into = (true == cell) & (np.arange(n)[:, None] != cell)
    sealed[into] = np.nonzero(into)[0]
    again = consistent_walls(sealed[None], none_known, visited, room.shape)[0]
    assert np.array_equal(again[into], np.nonzero(into)[0])


def test_planner_last_leg_tries_walls_the_table_made_up():
    """The planner's last leg, where the goal room's learned table gives no way to the goal: with the optimistic
    walker it plans through the made-up walls at a room's walk each (n steps), through as few as it can; what
    the table reaches it leaves as the plain search finds it; a wall the exploration witnessed is believed."""
    from apclab.agents.hierarchy import _guessed_legs, _legs, _wall_guesses

    room = next(iter(random_rooms(7, 1, seed=2).values()))
    layout = Layout.from_rooms([room])
    true = world_table(layout)
    h, w = room.shape
    n = h * w
    free = np.flatnonzero(room.free.reshape(-1))
    start = next(int(c) for c in free if true[c, 0] == c and true[c, 1] != c)  # below a true wall
    goal = next(int(c) for c in free[::-1] if c // w != start // w)
    table = true.copy()
    for c in range(n):  # the model closes every move up and down out of the start's row
        if c // w == start // w:
            table[c, 0] = table[c, 1] = c
    assert goal not in _legs(table, start, {goal}, set())
    guess = _wall_guesses(table[None], np.zeros((1, n, 4), dtype=bool), (h, w))[0]
    legs = _guessed_legs(table, guess, start, {goal}, set())
    true_steps = int(distances_to(true, goal)[start])
    assert n + true_steps - 1 <= legs[goal] < 2 * n  # one made-up wall crossed (the down move), never two
    same_row = next(int(c) for c in free if c // w == start // w and c != start and
                    int(distances_to(table, c)[start]) < n)
    assert _guessed_legs(table, guess, start, {same_row}, set()) == _legs(table, start, {same_row}, set())
    witnessed = _wall_guesses(table[None], np.ones((1, n, 4), dtype=bool), (h, w))[0]
    assert _guessed_legs(table, witnessed, start, {goal}, set()) == {}


def test_policy_that_goes_round_stops_at_once():
    """A deterministic policy back on a cell it stood on would loop for ever: `run_subgoal` stops it there (one
    bump into the wall), and `done` stays False, so the caller can hand over."""
    room = next(iter(random_rooms(5, 1, seed=0).values()))
    layout = Layout.from_rooms([room])

    class Bumper:  # always up, from the top row: a bump
        def act(self, cell, a2, s2):
            return np.zeros(len(cell), dtype=np.int64)

    lower = _lower_of(room, Bumper())
    top = [c for c in range(5) if room.free[0, c] and c != 2][0]  # not the door cell (up there is an exit)
    _, _, steps, done, crossed = lower.run_subgoal(layout, np.zeros(1, dtype=np.int64), np.array([[0, top]]),
                                                   np.array([1]), np.zeros((1, 8), np.float32), np.array([-1]),
                                                   max_steps=100)
    assert steps[0] == 1 and not done[0] and crossed[0] < 0


def test_exploration_keeps_what_it_saw_and_the_planner_trusts_it():
    """Every step the exploration took inside a room is kept under the place the agent believed it was in, as the
    true dynamics made it; the planner's table of that place says the same there (the model elsewhere)."""
    import torch

    from apclab.agents.hierarchy import Lower, Planner, explore
    from apclab.models.abstract import SubgoalPolicy, fit_f2, model_table
    from apclab.models.apc import APC

    cfg = preset("debug")
    rooms = random_rooms(5, 2, seed=3)
    layout = Layout.from_world(random_world(rooms, 2, 2, seed=3))
    torch.manual_seed(0)
    model = APC(cfg.model, 25, 4)  # untrained: its tables are mostly wrong, which is the point
    lower = Lower(model, cfg.inference, SubgoalPolicy(25, cfg.model.d), (5, 5), walk=6)
    slot, pos = 0, tuple(int(v) for v in layout.free_cells(0)[0])
    place = tuple(int(v) for v in layout.slot_cell[0])
    memory = explore(lower, layout, slot, pos, place, 12, np.random.default_rng(0))
    seen = memory.seen
    assert len(seen) >= 12 * 6  # at least the inference walks
    slot_of = {tuple(int(v) for v in layout.slot_cell[s]): s for s in range(layout.n_slots)}
    for pid, cell, act, after in seen:
        s = slot_of[memory.places[pid]]
        ns, npos = layout.step(np.array([s]), np.array([divmod(int(cell), 5)]), np.array([act]))
        assert ns[0] == s and npos[0, 0] * 5 + npos[0, 1] == after  # inside the room, as the world made it
    f2 = fit_f2(memory.records, len(memory.places), cfg.model.d, steps=5)
    planner = Planner(lower, f2, memory)
    generated = model_table(model, memory.place_s2, (5, 5))
    tables = np.stack([planner.table(p) for p in memory.places])
    np.testing.assert_array_equal(tables[seen[:, 0], seen[:, 1], seen[:, 2]], seen[:, 3])
    untouched = np.ones(tables.shape, dtype=bool)
    untouched[seen[:, 0], seen[:, 1], seen[:, 2]] = False
    np.testing.assert_array_equal(tables[untouched], generated[untouched])
    assert (generated[~untouched] != tables[~untouched]).any()  # the untrained model was wrong somewhere it saw


def test_planner_with_exact_models_plans_and_walks_shortest_paths():
    """Given the true models (tables of each room type, exact durations, the true doors), APC's plan over
    abstract actions is a shortest path, Dijkstra and A* alike, from any start cell (door cells included: the
    start came in by no door) to any free cell of another room; walked on the tables it takes exactly that many
    steps."""
    import torch

    from apclab.agents.hierarchy import Exploration, Lower, Planner
    from apclab.models.abstract import door_cells

    rooms = random_rooms(5, 3, seed=6)
    layout = Layout.from_world(random_world(rooms, 3, 3, seed=6))
    types = [rooms[n] for n in layout.room_names]
    k, n = len(types), 25
    tables = np.stack([world_table(Layout.from_rooms([r])) for r in types])  # (K, 25, 4): within a room
    doors = door_cells((5, 5)) @ np.array([5, 1])
    to_door = np.stack([[distances_to(t, int(d)) for d in doors] for t in tables])  # (K, 4, 25)

    class TrueRooms:
        def predict(self, z, cells, actions):
            nxt = tables[z.argmax(-1).numpy(), cells[:, 0].argmax(-1).numpy(), actions[:, 0].numpy()]
            return torch.nn.functional.one_hot(torch.as_tensor(nxt), n).float()[:, None], None

    class TrueDurations:
        def steps(self, cell, a2, s2):
            return (to_door[s2.argmax(-1), a2, cell] + 1).astype(np.float32)  # the exit move counts

    places = [tuple(int(v) for v in layout.slot_cell[s]) for s in range(layout.n_slots)]
    onehot = np.eye(k, dtype=np.float32)[layout.slot_room]

    class TrueDoors:
        def predict(self, place, s2, a2):
            nb = layout.neighbour[place, a2]
            return nb >= 0, onehot[np.maximum(nb, 0)]

    memory = Exploration(records={}, places=places, place_s2=onehot, primitive_steps=0,
                         true_room=np.zeros(0), true_room_next=np.zeros(0))
    lower = Lower(TrueRooms(), None, TrueDurations(), (5, 5))
    planner = Planner(lower, TrueDoors(), memory, walk_exits=True)
    world = world_table(layout)
    rng = np.random.default_rng(0)
    starts = 0
    for s_slot in range(layout.n_slots):
        free = [int(r * 5 + c) for r, c in layout.free_cells(s_slot)]
        for start in [int(d) for d in doors] + [int(rng.choice(free))]:
            g_slot = int(rng.choice([g for g in range(layout.n_slots) if g != s_slot]))
            goal = int(rng.choice([int(r * 5 + c) for r, c in layout.free_cells(g_slot)]))
            optimal = graph_search(world, state_id(layout, s_slot, divmod(start, 5)),
                                   state_id(layout, g_slot, divmod(goal, 5)))[0]
            for heuristic in (False, True):
                plan = planner.plan(places[s_slot], start, places[g_slot], goal, heuristic=heuristic)
                assert plan is not None and plan.predicted_steps == optimal, (s_slot, start, heuristic)
            slot, pos, steps, ok = planner.execute(layout, plan, s_slot, divmod(start, 5))
            assert ok and (slot, pos[0] * 5 + pos[1]) == (g_slot, goal) and steps == optimal
            starts += 1
    assert starts == 5 * layout.n_slots
