"""Planning rate: model evaluations per second of the abstract planner (APC, Dijkstra over places and entry cells)
and of the flat graph search over primitive actions (BFS with duplicate detection on the world's table).

    python benchmarks/planning_rate.py [--preset debug] [--queries 200]

Learns the hierarchy of `apclab experiment planning` at the preset (the built-in world; debug: about a minute),
then times the same random queries (any free goal cell in another room) by each planner, one thread, several
rounds alternating; the rate is evaluations / seconds over all queries (median of the rounds). Prints one JSON
object; bench.py calls `planning_rates` for benchmarks/results.json."""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from apclab.agents.search import graph_search, world_table
from apclab.config import preset
from apclab.envs.gridworld import Layout
from apclab.experiments.common import Context
from apclab.experiments.hierarchy_common import (
    explore_world,
    learn_lower,
    learn_planner,
    load_layout,
    place_of,
    random_goal,
    room_distances,
    state_id,
)
from apclab.experiments.planning import params_for


def _queries(layout: Layout, n: int, seed: int = 0) -> list[tuple[int, tuple[int, int], int, int]]:
    """n random queries (start slot, start cell, goal slot, goal cell) between different rooms."""
    rng = np.random.default_rng(seed)
    pairs = np.argwhere(room_distances(layout) > 0)
    out = []
    for i in rng.integers(len(pairs), size=n):
        s_slot, g_slot = (int(x) for x in pairs[i])
        free = layout.free_cells(s_slot)
        start = tuple(int(v) for v in free[int(rng.integers(len(free)))])
        out.append((s_slot, start, g_slot, random_goal(layout, g_slot, rng)))
    return out


def planning_rates(preset_name: str = "debug", queries: int = 200, rounds: int = 3) -> dict:
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    with tempfile.TemporaryDirectory() as tmp:
        ctx = Context(preset(preset_name), preset_name, Path(tmp), params_for(preset_name))
        world, layout = load_layout(ctx.params)
        lower, _ = learn_lower(ctx, world)
        memory = explore_world(ctx, lower, layout, ctx.params.seed)
        planner = learn_planner(lower, memory, ctx.params.seed)
    table, w = world_table(layout), layout.room_shape[1]
    qs = _queries(layout, queries)
    ids = [(state_id(layout, s, start), state_id(layout, g, divmod(goal, w))) for s, start, g, goal in qs]
    rates: dict[str, list[float]] = {"apc": [], "graph": []}
    evals = {"apc": 0, "graph": 0}
    for _ in range(rounds):
        t0, n = time.perf_counter(), 0
        for s, start, g, goal in qs:
            plan = planner.plan(place_of(layout, s), start[0] * w + start[1], place_of(layout, g), goal)
            n += plan.evaluations if plan is not None else 0
        rates["apc"].append(n / (time.perf_counter() - t0))
        evals["apc"] = n
        t0, n = time.perf_counter(), 0
        for sid, gid in ids:
            n += graph_search(table, sid, gid)[1]
        rates["graph"].append(n / (time.perf_counter() - t0))
        evals["graph"] = n
    torch.set_num_threads(threads)
    return {"preset": preset_name, "queries": queries, "world_rooms": int(layout.n_slots),
            "apc_evaluations_per_query": evals["apc"] / queries,
            "graph_evaluations_per_query": evals["graph"] / queries,
            "apc_evaluations_per_s": statistics.median(rates["apc"]),
            "graph_evaluations_per_s": statistics.median(rates["graph"]),
            "apc_queries_per_s": statistics.median(rates["apc"]) / (evals["apc"] / queries),
            "graph_queries_per_s": statistics.median(rates["graph"]) / (evals["graph"] / queries), "rounds": rates}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", default="debug")
    ap.add_argument("--queries", type=int, default=200)
    args = ap.parse_args()
    print(json.dumps(planning_rates(args.preset, args.queries)))


if __name__ == "__main__":
    main()
