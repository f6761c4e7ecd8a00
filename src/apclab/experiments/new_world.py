"""`new-world` (paper Sec. VIII, Fig. 10): a new composition of known room types needs only f2 relearned.

The agent learns its lower level (APC on the room types, the subgoal policy) and explores the first world.
Then it is put in a world it has never seen, built of the same room types: the lower-level model, `s2` and the
policy are reused as they are; only f2 is learned again, from explorations of growing length. For each length,
planning is scored on random (start, goal) queries in the new world. The exploration it needed is set against
a learner run from scratch in the new world: a fresh lower level trained on random walks in the new world's
rooms (budgets doubling until its planning reaches the reuse agent's success), then the same higher level.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import matplotlib.pyplot as plt
import numpy as np

from apclab.agents.search import state_id
from apclab.envs.gridworld import Layout
from apclab.envs.layouts import load_rooms, load_world
from apclab.errors import ApclabError
from apclab.experiments.common import Context, write_results
from apclab.experiments.hierarchy_common import (
    HierarchyParams,
    explore_world,
    learn_lower,
    learn_planner,
    load_layout,
    place_of,
    random_goal,
    room_distances,
)

NAME = "new-world"
CLAIM = ("Paper Sec. VIII / Fig. 10: when rooms are composed into a new world, only the transitions at the "
         "higher level must be relearnt; the lower level's dynamics, s2 and policies transfer as they are.")


@dataclass(frozen=True)
class Params(HierarchyParams):
    new_world: str = ""  # the new world file ("" = built-in new.world)
    budgets: tuple[int, ...] = (4, 8, 16, 32, 48, 64, 128)  # most higher-level steps of each exploration
    # (an exploration stops sooner when every exit of every room it found has been tried)
    queries: int = 40
    scratch_budgets: tuple[int, ...] = (2_000, 4_000, 8_000, 16_000, 32_000, 64_000)  # walks for a fresh
    # lower level in the new world, tried in turn until its planning matches the reuse agent's


def params_for(preset: str) -> Params:
    if preset == "debug":
        return Params(train_episodes=8_000, walks_per_room=12, policy_fit_steps=400, budgets=(8, 64),
                      queries=10, scratch_budgets=(4_000, 8_000),
                      n_basis=32)  # the debug preset's K = 8 left a cell never predicted on 3x3 rooms
    return Params()


def score_planning(planner, world, layout: Layout, queries: int, rng: np.random.Generator) -> float:
    """Share of random (start cell, goal on any free cell) queries the plan takes to the goal in the true world."""
    dist = room_distances(layout)
    w = layout.room_shape[1]
    ok = 0
    for _ in range(queries):
        s_slot = int(rng.integers(layout.n_slots))
        g_slot = int(rng.choice(np.flatnonzero(dist[s_slot] >= 0)))
        cells = layout.free_cells(s_slot)
        r, c = (int(x) for x in cells[int(rng.integers(len(cells)))])
        goal = random_goal(layout, g_slot, rng, avoid=(s_slot, r * w + c))
        plan = planner.plan(place_of(layout, s_slot), r * w + c, place_of(layout, g_slot), goal)
        if plan is None:
            continue
        slot, pos, _, done = planner.execute(layout, plan, s_slot, (r, c))
        ok += done and state_id(layout, slot, pos) == state_id(layout, g_slot, divmod(goal, w))
    return ok / queries


def run(ctx: Context) -> dict:
    p = ctx.params
    world, layout = load_layout(p)
    rooms = load_rooms(p.rooms or None)
    new = load_world(p.new_world or None, rooms, builtin="new.world")
    unknown = sorted(set(new.rooms) - set(world.rooms))
    if unknown:
        raise ApclabError(f"{p.new_world}: room types the first world lacks: {', '.join(unknown)}")
    new_layout = Layout.from_world(new)
    lower, policy_metrics = learn_lower(ctx, world)
    first = explore_world(ctx, lower, layout, p.seed)
    rng = np.random.default_rng([p.seed, 23])
    first_score = score_planning(learn_planner(lower, first, p.seed), world, layout, p.queries, rng)
    curve = []
    for budget in p.budgets:
        # One seed for every budget: each exploration is the first `budget` steps of the same one.
        memory = explore_world(ctx, lower, new_layout, p.seed + 1, steps=budget)
        score = score_planning(learn_planner(lower, memory, p.seed), new, new_layout, p.queries, rng)
        curve.append({"budget": budget, "higher_level_steps": len(memory.records["a2"]),
                      "primitive_steps": memory.primitive_steps, "places_found": len(memory.places),
                      "success_rate": score})
        took = curve[-1]["higher_level_steps"]
        ctx.log(f"new world, exploration of at most {budget} higher-level steps (took {took}, "
                f"{memory.primitive_steps} primitive): planning success {score:.2f}")
    solved = [c for c in curve if c["success_rate"] >= 1.0]
    reuse = solved[0]["primitive_steps"] if solved else None
    target = max(c["success_rate"] for c in curve)  # what the reuse agent reached
    scratch = []
    for walks in p.scratch_budgets:
        # From scratch: a fresh lower level on random walks in the new world's rooms, its own policy and a full
        # exploration of the new world for f2; scored on the same kind of queries.
        sctx = replace(ctx, params=replace(p, train_episodes=walks, seed=p.seed + 7))  # timings shared
        s_lower, _ = learn_lower(sctx, new, tag=f"scratch-{walks}")
        s_memory = explore_world(sctx, s_lower, new_layout, p.seed + 1, steps=max(p.budgets))
        score = score_planning(learn_planner(s_lower, s_memory, p.seed), new, new_layout, p.queries, rng)
        scratch.append({"walks": walks, "lower_level_transitions": walks * p.tau,
                        "explore_primitive_steps": s_memory.primitive_steps,
                        "primitive_steps": walks * p.tau + s_memory.primitive_steps, "success_rate": score})
        ctx.log(f"from scratch, {walks} walks: planning success {score:.2f}")
        if score >= target:
            break
    reached = [c for c in scratch if c["success_rate"] >= target]
    scratch_steps = reached[0]["primitive_steps"] if reached else None
    metrics = {
        "first_world_success_rate": first_score,
        "new_world_rooms": int(new_layout.n_slots),
        "reuse_primitive_steps_to_solve": reuse,
        "reuse_higher_level_steps_to_solve": solved[0]["higher_level_steps"] if solved else None,
        "new_world_places_found": curve[-1]["places_found"],
        "scratch_target_success_rate": target,
        "scratch_primitive_steps": scratch_steps,  # measured: the first budget whose run reached the target
        "scratch_reached_target": bool(reached),
        "scratch_over_reuse": scratch_steps / reuse if scratch_steps and reuse else None,
        "final_success_rate": curve[-1]["success_rate"],
        "policy_success_rate": policy_metrics["policy_success_rate"],
        "by_budget": curve,
        "scratch_by_budget": scratch,
    }
    scratch_lower = scratch_steps
    _plot(ctx, curve, scratch_lower)
    notes = ("From scratch = a run: a fresh lower level trained on random walks in the new world's rooms (its "
             "transitions) plus its own exploration for f2, at doubling budgets until its planning success reaches "
             "the reuse agent's; reuse = the exploration alone. Queries: random start cells and goals on any "
             "free cell, scored in the true world.")
    return write_results(ctx, NAME, CLAIM, metrics, ["new_world.png"], notes=notes)


def _plot(ctx: Context, curve: list[dict], scratch_lower: int | None) -> None:
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.plot([c["primitive_steps"] for c in curve], [c["success_rate"] for c in curve], "o-",
            label="reuse lower level, relearn f2")
    ax.set_xlabel("exploration of the new world (primitive steps)")
    ax.set_ylabel("planning success rate")
    ax.set_ylim(-0.05, 1.05)
    if scratch_lower is not None:
        ax.axvline(scratch_lower, color="C1", ls="--", lw=1)
        ax.text(0.98, 0.05, f"from scratch (measured): {scratch_lower:,} primitive steps", color="C1",
                transform=ax.transAxes, ha="right", fontsize=8)
    ax.set_xscale("log")
    ax.set_title("New composition: success against exploration", fontsize=10)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(ctx.out / "new_world.png", dpi=120)
    plt.close(fig)
