"""`planning` (paper Fig. 6 right, Sec. VIII): planning over abstract actions against planners over primitive ones.

The APC agent learns its lower level (APC on the world's room types, then the subgoal policy), explores the
world to learn f2, and plans with Dijkstra over (place, entry cell). The baselines plan over primitive actions
with the TRUE dynamics: the MPC tree search (no duplicate detection) and a graph search (with it). Cost is
counted in model evaluations for all three.
"""

from __future__ import annotations

from dataclasses import dataclass

import matplotlib.pyplot as plt
import numpy as np

from apclab.agents.search import world_coords, world_table
from apclab.experiments.common import Context, write_results
from apclab.experiments.hierarchy_common import (
    HierarchyParams,
    explore_world,
    f2_report,
    learn_lower,
    learn_planner,
    load_layout,
    query_costs,
    random_goal,
    room_distances,
)

NAME = "planning"
CLAIM = ("Paper Fig. 6 (right): with abstract actions, APC plans over a few room-to-room steps, so its planning "
         "cost grows slowly with the goal's distance, while an MPC tree search over primitive actions grows "
         "exponentially.")


@dataclass(frozen=True)
class Params(HierarchyParams):
    queries_per_distance: int = 8


def params_for(preset: str) -> Params:
    if preset == "debug":
        return Params(train_episodes=8_000, walks_per_room=12, policy_fit_steps=400, queries_per_distance=2,
                      n_basis=32)  # the debug preset's K = 8 left a cell never predicted on 3x3 rooms
    return Params()


COST_KEYS = {"apc_cost": "apc_cost", "mpc_tree_cost": "tree_cost", "mpc_graph_cost": "graph_cost",
             "astar_cost": "astar_cost", "apc_astar_cost": "apc_astar_cost", "apc_path_steps": "apc_path_steps",
             "optimal_path_steps": "optimal_path_steps"}


def run(ctx: Context) -> dict:
    p = ctx.params
    world, layout = load_layout(p)
    lower, policy_metrics = learn_lower(ctx, world)
    memory = explore_world(ctx, lower, layout, p.seed)
    planner = learn_planner(lower, memory, p.seed)
    f2m = f2_report(ctx, lower, layout, planner)
    table, coords = world_table(layout), world_coords(layout)
    dist = room_distances(layout)
    rng = np.random.default_rng([p.seed, 5])
    rows, successes = [], []
    for d in range(1, int(dist[0].max()) + 1):  # goals in rooms other than the start room
        costs: dict[str, list] = {k: [] for k in COST_KEYS}
        pairs = np.argwhere(dist == d)
        for i in rng.permutation(len(pairs))[:p.queries_per_distance]:
            s_slot, g_slot = (int(x) for x in pairs[i])
            goal = random_goal(layout, g_slot, rng)  # any free cell of the goal's room
            start = tuple(int(v) for v in layout.free_cells(s_slot)[int(rng.integers(len(layout.free_cells(s_slot))))])
            q = query_costs(planner, layout, table, coords, s_slot, start, g_slot, goal, tree=True)
            successes.append(q["success"])
            for k, key in COST_KEYS.items():
                costs[k].append(q[key])
        rows.append({"distance_rooms": d, "queries": len(costs["mpc_graph_cost"]),
                     **{k: float(np.nanmean(v)) if np.isfinite(v).any() else float("nan")
                        for k, v in costs.items()}})
    far = rows[-1]
    metrics = {
        "goal_cells": "any",
        "success_rate": float(np.mean(successes)),
        "apc_path_over_optimal": float(sum(r["apc_path_steps"] * r["queries"] for r in rows)
                                       / sum(r["optimal_path_steps"] * r["queries"] for r in rows)),
        "graph_over_apc_cost_at_max_distance": far["mpc_graph_cost"] / far["apc_cost"],
        "astar_over_apc_cost_at_max_distance": far["astar_cost"] / far["apc_cost"],
        "astar_over_apc_astar_cost_at_max_distance": far["astar_cost"] / far["apc_astar_cost"],
        "tree_over_apc_cost_at_max_distance": far["mpc_tree_cost"] / far["apc_cost"],
        "world_rooms": int(layout.n_slots),
        "room_side": int(layout.room_shape[0]),
        "explore_primitive_steps": memory.primitive_steps,
        "explore_higher_level_steps": len(memory.records["a2"]),
        "places_found": len(memory.places),
        **f2m,
        **{k: v for k, v in policy_metrics.items() if k != "policy_by_room"},
        "policy_by_room": policy_metrics["policy_by_room"],
        "by_distance": rows,
    }
    _plot(ctx, rows)
    return write_results(ctx, NAME, CLAIM, metrics, ["planning_cost.png"],
                         notes="Goals: any free cell of a room other than the start room. Costs are means over "
                               "the queries at each distance, in model evaluations.")


def _plot(ctx: Context, rows: list[dict]) -> None:
    d = [r["distance_rooms"] for r in rows]
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(10, 4))
    for key, label, style in (("mpc_tree_cost", "MPC tree search, no duplicate detection (strawman)", "s:"),
                              ("mpc_graph_cost", "graph search (true dynamics)", "^-"),
                              ("astar_cost", "A*, Manhattan heuristic (true dynamics)", "v-"),
                              ("apc_cost", "APC, abstract actions (learned models)", "o-"),
                              ("apc_astar_cost", "APC with the heuristic at the abstract level", "D-")):
        ax.plot(d, [max(r[key], 1) for r in rows], style, label=label)
    ax.set_yscale("log")
    ax.set_xticks(d)
    ax.set_xlabel("distance to the goal (rooms)")
    ax.set_ylabel("planning cost (model evaluations)")
    ax.set_title("Planning cost against distance", fontsize=10)
    ax.legend(fontsize=8)
    bx.plot(d, [r["optimal_path_steps"] for r in rows], "k--", label="optimal")
    bx.plot(d, [r["apc_path_steps"] for r in rows], "o-", label="APC (executed)")
    bx.set_xticks(d)
    bx.set_xlabel("distance to the goal (rooms)")
    bx.set_ylabel("primitive steps to the goal")
    bx.set_title("Path length", fontsize=10)
    bx.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(ctx.out / "planning_cost.png", dpi=120)
    plt.close(fig)
