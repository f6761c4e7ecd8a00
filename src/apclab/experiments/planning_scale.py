"""`planning-scale` (paper Sec. VIII, Fig. 6 right, at growing sizes): does abstraction's saving grow with the world?

For each room side (5, 7, 9) the agent learns one lower level on random room types of that side (APC on walks
in each type alone, then the subgoal policy); for each world size (3x3, 5x5, 7x7, 10x10 rooms) a square world
of those types is drawn, explored once to learn f2, and queried from random start cells to goals on any free
cell of another room. Every query is planned by APC (Dijkstra over abstract states; and A* with the Manhattan
heuristic at the abstract level) and, with the true dynamics, by a graph search (breadth-first with duplicate
detection) and A* (Manhattan heuristic) over primitive actions. APC's one-off costs (the model evaluations of
fitting the policy, the exploration's primitive steps) are paid once per room side or world, and are reported
in their own columns rather than added to each query.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import matplotlib.pyplot as plt
import numpy as np

from apclab.agents.search import world_coords, world_table
from apclab.envs.gridworld import Layout
from apclab.envs.layouts import World, load_rooms, random_rooms, random_world, rooms_to_text
from apclab.errors import ApclabError
from apclab.experiments.common import Context, write_results
from apclab.experiments.hierarchy_common import (
    HierarchyParams,
    explore_world,
    learn_lower,
    learn_planner,
    query_costs,
    random_goal,
    room_distances,
)

NAME = "planning-scale"
CLAIM = ("Paper Sec. VIII: planning over abstract actions costs fewer model evaluations than planning over "
         "primitive ones, and the saving grows with the size of the world and of its rooms.")
COSTS = ("apc_cost", "graph_cost", "astar_cost", "apc_astar_cost")


@dataclass(frozen=True)
class Params(HierarchyParams):
    room_sides: tuple[int, ...] = (5, 7, 9)
    world_sides: tuple[int, ...] = (3, 5, 7, 10)  # square worlds of 9, 25, 49 and 100 rooms
    room_types: int = 3  # random room types per side (from --rooms FILE instead: its rooms of each side)
    wall_share: float = 0.2  # share of interior cells drawn as walls in a random room type
    queries: int = 48  # planning queries per (room side, world size) (12 before: one bad query among them moved
    # a path ratio by up to 0.3)
    train_episodes: int = 64_000
    lr: float = 3e-3  # the lower level's; with train_episodes chosen on the validation world (exp.seed=1, side 9,
    # learner seeds 0 and 1): 64,000 walks at 3e-3 gave paths 1.00-1.06x optimal, 32,000 at 0.01 1.05-1.20x, and
    # 64,000 at 0.01 1.05-1.11x (a rate that high does not keep improving)
    paper_inference: bool = True  # (chosen on validation walks, and 5x faster to train than `small`'s)
    walk_exits: bool = True  # exits walked on the remembered table, not by the policy (chosen on a validation
    # world: path over optimal 1.13 against 1.19 at 100 rooms of side 9)
    optimistic_walk: bool = True  # where a remembered table gives no way, the walker tries the walls it never
    # saw (chosen on the validation world, exp.seed=1 at side 9: with learner seed 1 paths 2.53 -> 1.20 x
    # optimal at 9 rooms, 1.21 -> 1.20 at 100; with seed 0 no walk got stuck, and nothing changed)
    consistent_walls: bool = True  # walls are cells: the remembered tables' made-up walls into cells known to be
    # free are removed (agents.hierarchy.consistent_walls; chosen on the validation world, exp.seed=1, 10x10
    # rooms of side 9: paths over optimal 1.011 -> 1.008 with learner seed 0, 1.051 -> 1.013 with seed 1)
    explore_per_room: int = 20  # most higher-level steps of each world's exploration, per room (it stops
    # by itself once every exit of every place it found has been tried)


def params_for(preset: str) -> Params:
    """`small` runs room sides 5, 7 and 9 on 64,000 walks each; `paper` on 128,000."""
    if preset == "debug":
        return Params(room_sides=(5,), world_sides=(2, 3), train_episodes=6_400, walks_per_room=8,
                      policy_fit_steps=300, queries=4, n_basis=16)
    if preset == "paper":
        return Params(train_episodes=128_000)
    return Params()


def room_types(p: Params, side: int) -> dict:
    """The room types of one side: the `--rooms` file's rooms of that side, else `room_types` random ones."""
    if p.rooms:
        rooms = {n: r for n, r in load_rooms(p.rooms).items() if r.shape == (side, side)}
        if not rooms:
            raise ApclabError(f"{p.rooms}: no {side}x{side} rooms (exp.room_sides asks for side {side})")
        return rooms
    return random_rooms(side, p.room_types, p.seed, p.wall_share)


def run(ctx: Context) -> dict:
    p = ctx.params
    if p.world:
        raise ApclabError("planning-scale draws its own square worlds: --world is not read "
                          "(exp.world_sides sets their sizes; `apclab experiment planning --world FILE` plans in one)")
    rng = np.random.default_rng([p.seed, 41])
    rows = []
    for side in p.room_sides:
        rooms = room_types(p, side)
        (ctx.out / f"rooms-{side}.rooms").write_text(rooms_to_text(rooms))
        lower, policy = learn_lower(ctx, World(((next(iter(rooms)),),), rooms), tag=f"rooms-{side}")
        for ws in p.world_sides:
            world = random_world(rooms, ws, ws, p.seed)
            layout = Layout.from_world(world)
            (ctx.out / f"world-{side}-{ws}x{ws}.world").write_text(world.to_text())
            memory = explore_world(ctx, lower, layout, p.seed, steps=p.explore_per_room * layout.n_slots)
            planner = learn_planner(lower, memory, p.seed, p.walk_exits, p.consistent_walls)
            table, coords = world_table(layout), world_coords(layout)
            dist = room_distances(layout)
            qs = []
            for _ in range(p.queries):
                s_slot = int(rng.integers(layout.n_slots))
                g_slot = int(rng.choice(np.flatnonzero(dist[s_slot] > 0)))  # a room other than the start room
                cells = layout.free_cells(s_slot)
                start = tuple(int(v) for v in cells[int(rng.integers(len(cells)))])
                qs.append(query_costs(planner, layout, table, coords, s_slot, start, g_slot,
                                      random_goal(layout, g_slot, rng)))
            ok = [q["success"] for q in qs]
            # every planner's cost is a mean over the same queries: those APC found a plan for (a query it
            # gives up on has no APC cost, and leaving it in the others' means would compare different sets)
            same = [q for q in qs if q["apc_found"]] or qs
            row = {"rooms": int(layout.n_slots), "room_side": side, "queries": len(qs), "cost_queries": len(same),
                   "success_rate": float(np.mean(ok)),
                   "path_over_optimal": float(np.nansum([q["apc_path_steps"] for q in qs])
                                              / sum(q["optimal_path_steps"] for q, s in zip(qs, ok, strict=True)
                                                    if s)) if any(ok) else float("nan"),
                   **{k: float(np.nanmean([q[k] for q in same])) for k in COSTS},
                   "optimal_path_steps": float(np.mean([q["optimal_path_steps"] for q in qs])),
                   "plan_found_rate": float(np.mean([q["apc_found"] for q in qs])),  # else the learned
                   # models (f2's open exits, the places explored) give no way to the goal
                   "places_found": len(memory.places),
                   "explore_primitive_steps": memory.primitive_steps,
                   "policy_model_evaluations": policy["policy_model_evaluations"],
                   "policy_success_rate": policy["policy_success_rate"],
                   "repair_model_evaluations": planner.repair_reads}
            row["one_off_cost"] = (row["policy_model_evaluations"] + row["explore_primitive_steps"]
                                   + row["repair_model_evaluations"])
            row["graph_over_apc"] = row["graph_cost"] / row["apc_cost"]
            row["astar_over_apc"] = row["astar_cost"] / row["apc_cost"]
            row["astar_over_apc_astar"] = row["astar_cost"] / row["apc_astar_cost"]
            saved = row["graph_cost"] - row["apc_cost"]
            row["queries_to_repay_one_off"] = row["one_off_cost"] / saved if saved > 0 else None
            rows.append(row)
            ctx.log(f"side {side}, {row['rooms']} rooms: success {row['success_rate']:.2f}, path/optimal "
                    f"{row['path_over_optimal']:.3f}, APC {row['apc_cost']:.0f}, graph {row['graph_cost']:.0f}, "
                    f"A* {row['astar_cost']:.0f}, APC+h {row['apc_astar_cost']:.0f} evaluations")
    big = max(rows, key=lambda r: (r["rooms"], r["room_side"]))
    metrics = {
        "goal_cells": "any",
        # what the lower levels inferred s2 with (the config below shows the preset's own; exp.paper_inference)
        "lower_level_inference": asdict(lower.inference),
        "success_rate": float(np.mean([r["success_rate"] for r in rows])),
        "success_rate_largest": big["success_rate"],
        "path_over_optimal_largest": big["path_over_optimal"],
        "graph_over_apc_largest": big["graph_over_apc"],
        "astar_over_apc_largest": big["astar_over_apc"],
        "astar_over_apc_astar_largest": big["astar_over_apc_astar"],
        "ratio_grows_with_rooms": _grows(rows, "room_side", "rooms"),
        "ratio_grows_with_room_side": _grows(rows, "rooms", "room_side"),
        "by_size": rows,
    }
    metrics["bars"] = bars(rows)
    metrics["meets_bars"] = all(metrics["bars"].values())
    _plot(ctx, rows)
    notes = ("Costs are means over the queries of each size, in model evaluations (one per (state, action) a "
             "planner asks the successor of; APC: each f2 and duration call, and each read of the goal room's "
             "learned table). one_off_cost = policy_model_evaluations + explore_primitive_steps, paid once per "
             "room side (the policy) and world (the exploration); queries_to_repay_one_off = one_off_cost / "
             "(graph_cost - apc_cost).")
    return write_results(ctx, NAME, CLAIM, metrics, ["planning_scale.png"], notes=notes)


def bars(rows: list[dict]) -> dict[str, bool]:
    """The claim's bars (docs/experiments/planning-scale.md), beside the two growth flags: every query of every
    size reaches its goal; at the largest world paths within 5% of optimal and >= 10x fewer model evaluations
    than the graph search. A planner that fails a query fails the first, whatever its costs."""
    big = max(rows, key=lambda r: (r["rooms"], r["room_side"]))
    return {"success_every_size": all(r["success_rate"] == 1.0 for r in rows),
            "path_over_optimal_largest": bool(big["path_over_optimal"] <= 1.05),
            "graph_over_apc_largest": bool(big["graph_over_apc"] >= 10.0)}


def _grows(rows: list[dict], fixed: str, along: str) -> bool:
    """graph_cost / apc_cost strictly rises along `along` within every group of equal `fixed` (False with
    fewer than two points in a group: nothing was shown)."""
    groups: dict[int, list[dict]] = {}
    for r in rows:
        groups.setdefault(r[fixed], []).append(r)
    shown = False
    for g in groups.values():
        ratios = [r["graph_over_apc"] for r in sorted(g, key=lambda r: r[along])]
        if len(ratios) < 2:
            continue
        shown = True
        if not all(b > a for a, b in zip(ratios, ratios[1:], strict=False)):
            return False
    return shown


def _plot(ctx: Context, rows: list[dict]) -> None:
    sides = sorted({r["room_side"] for r in rows})
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    styles = {"graph_cost": ("graph search (true dynamics)", "^-"),
              "astar_cost": ("A*, Manhattan (true dynamics)", "v-"),
              "apc_cost": ("APC, abstract actions", "o-"), "apc_astar_cost": ("APC + heuristic", "D--")}
    ax = axes[0]
    for i, side in enumerate(sides):
        rs = sorted((r for r in rows if r["room_side"] == side), key=lambda r: r["rooms"])
        for key, (label, style) in styles.items():
            ax.plot([r["rooms"] for r in rs], [r[key] for r in rs], style, color=f"C{list(styles).index(key)}",
                    alpha=0.4 + 0.6 * (i + 1) / len(sides),
                    label=f"{label}, side {side}" if side == sides[-1] else None)
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("rooms in the world")
    ax.set_ylabel("planning cost per query (model evaluations)")
    ax.set_title("Cost against world size (darker: larger rooms)", fontsize=10)
    ax.legend(fontsize=7)
    bx = axes[1]
    for ws in sorted({r["rooms"] for r in rows}):
        rs = sorted((r for r in rows if r["rooms"] == ws), key=lambda r: r["room_side"])
        bx.plot([r["room_side"] for r in rs], [r["graph_over_apc"] for r in rs], "o-", label=f"{ws} rooms")
    bx.axhline(1.0, color="grey", ls=":", lw=1)
    bx.set_xscale("log")
    bx.set_yscale("log")
    bx.set_xticks(sides)
    bx.set_xticklabels([str(s) for s in sides])
    bx.xaxis.set_minor_formatter(plt.NullFormatter())  # the sides alone, not log-scale minor labels
    bx.set_xlabel("room side (cells)")
    bx.set_ylabel("graph search cost / APC cost")
    bx.set_title("APC's saving against room side", fontsize=10)
    bx.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(ctx.out / "planning_scale.png", dpi=120)
    plt.close(fig)
