"""`changing-goals` (paper Fig. 6 left, Fig. 10): reward per episode as the goal moves, APC against A2C.

Every `episodes_per_goal` episodes the goal moves to another room's goal cell. Neither agent is told where it
is; both learn it from the reward (+1 on reaching it, -0.01 per step). The APC agent plans over abstract actions
with its learned hierarchy (explored once, before the first episode); the actor-critic learns from reward alone.
"""

from __future__ import annotations

from dataclasses import dataclass

import matplotlib.pyplot as plt
import numpy as np

from apclab.agents.actor_critic import A2CAgent, A2CConfig
from apclab.agents.agent import GoalSeeker
from apclab.agents.search import distances_to, state_id, world_table
from apclab.experiments.common import Context, write_results
from apclab.experiments.hierarchy_common import (
    HierarchyParams,
    explore_world,
    goal_cells,
    learn_lower,
    learn_planner,
    load_layout,
    place_of,
    room_distances,
    start_of,
)

NAME = "changing-goals"
CLAIM = ("Paper Fig. 6 (left): when the goal moves, the APC agent, planning over abstract actions with its "
         "learned hierarchical world model, is back near the optimal return within an episode or two; a "
         "model-free actor-critic has to learn each new goal again.")
STEP_REWARD, GOAL_REWARD = -0.01, 1.0


@dataclass(frozen=True)
class Params(HierarchyParams):
    goals: int = 4  # goal positions in turn
    episodes_per_goal: int = 40
    max_steps: int = 100
    ac_envs: int = 16  # parallel copies the actor-critic learns from


def params_for(preset: str) -> Params:
    if preset == "debug":
        return Params(train_episodes=32_000, walks_per_room=12, policy_fit_steps=400, goals=2,
                      episodes_per_goal=6, max_steps=60, ac_envs=4,
                      n_basis=32)  # the debug preset's K = 8 left a cell never predicted on 3x3 rooms
    return Params()


def _goals(world, layout, p, rng) -> list[tuple[int, int]]:
    """Goal cells in rooms other than the start room, no two in a row in the same room."""
    dist = room_distances(layout)[0]
    options = [(int(s), int(c)) for s in np.flatnonzero(dist > 0) for c in goal_cells(world, layout, int(s))]
    goals: list[tuple[int, int]] = []
    while len(goals) < p.goals:
        g = options[int(rng.integers(len(options)))]
        if not goals or g[0] != goals[-1][0]:
            goals.append(g)
    return goals


def recovery(returns: np.ndarray, optimal: np.ndarray, starts: list[int], length: int) -> list[int]:
    """Episodes after each goal change before the first one at >= 90% of the optimal return (`length` if none)."""
    out = []
    for s in starts:
        ok = np.flatnonzero(returns[s:s + length] >= 0.9 * optimal[s:s + length])
        out.append(int(ok[0]) if len(ok) else length)
    return out


def run(ctx: Context) -> dict:
    p = ctx.params
    world, layout = load_layout(p)
    rng = np.random.default_rng([p.seed, 17])
    lower, policy_metrics = learn_lower(ctx, world)
    memory = explore_world(ctx, lower, layout, p.seed)
    seeker = GoalSeeker(learn_planner(lower, memory, p.seed))
    a2c = A2CAgent(world_table(layout), A2CConfig(envs=p.ac_envs), seed=p.seed)
    table = world_table(layout)
    start = start_of(layout)
    place = place_of(layout, start[0])
    sid = state_id(layout, *start)
    w = layout.room_shape[1]
    apc, ac, optimal, goal_log = [], [], [], []
    for g_slot, g_cell in _goals(world, layout, p, rng):
        gid = state_id(layout, g_slot, divmod(g_cell, w))
        best = GOAL_REWARD + STEP_REWARD * int(distances_to(table, gid)[sid])
        for _ in range(p.episodes_per_goal):
            apc.append(seeker.episode(layout, start, place, (g_slot, g_cell), p.max_steps, STEP_REWARD,
                                      GOAL_REWARD)[0])
            ac.append(a2c.episode(sid, gid, p.max_steps, STEP_REWARD, GOAL_REWARD))
            optimal.append(best)
            goal_log.append([g_slot, g_cell])
        ctx.log(f"goal {len(apc) // p.episodes_per_goal}: APC {np.mean(apc[-p.episodes_per_goal:]):.3f}, "
                f"A2C {np.mean(ac[-p.episodes_per_goal:]):.3f}, optimal {best:.3f}")
    apc, ac, optimal = np.array(apc), np.array(ac), np.array(optimal)
    changes = list(range(p.episodes_per_goal, len(apc), p.episodes_per_goal))
    after = np.arange(len(apc)) >= p.episodes_per_goal
    apc_rec = recovery(apc, optimal, changes, p.episodes_per_goal)
    ac_rec = recovery(ac, optimal, changes, p.episodes_per_goal)
    metrics = {
        "apc_recovery_episodes": float(np.mean(apc_rec)), "ac_recovery_episodes": float(np.mean(ac_rec)),
        "apc_recovery_max": int(max(apc_rec)), "ac_recovery_max": int(max(ac_rec)),
        "ac_recovered_share": float(np.mean(np.array(ac_rec) < p.episodes_per_goal)),
        "apc_mean_return_after_changes": float(apc[after].mean()),
        "ac_mean_return_after_changes": float(ac[after].mean()),
        "optimal_mean_return_after_changes": float(optimal[after].mean()),
        "apc_recovery_by_change": apc_rec, "ac_recovery_by_change": ac_rec,
        "explore_primitive_steps": memory.primitive_steps,
        "policy_success_rate": policy_metrics["policy_success_rate"],
        "apc_returns": apc.tolist(), "ac_returns": ac.tolist(), "optimal_returns": optimal.tolist(),
        "goals": goal_log[::p.episodes_per_goal],
    }
    _plot(ctx, apc, ac, optimal, changes)
    notes = (f"Recovery: episodes after a change before the first return >= 90% of optimal ({p.episodes_per_goal} "
             f"= not within the goal's {p.episodes_per_goal} episodes). A2C's return is the mean over its "
             f"{p.ac_envs} parallel copies.")
    return write_results(ctx, NAME, CLAIM, metrics, ["changing_goals.png"], notes=notes)


def _plot(ctx: Context, apc, ac, optimal, changes) -> None:
    fig, ax = plt.subplots(figsize=(9, 4))
    ax.plot(optimal, "k--", lw=1, label="optimal")
    ax.plot(apc, "-", label="APC (abstract planning)")
    ax.plot(ac, "-", alpha=0.8, label="actor-critic (A2C, model-free)")
    for i, c in enumerate(changes):
        ax.axvline(c - 0.5, color="grey", ls=":", lw=1, label="goal moves" if i == 0 else None)
    ax.set_xlabel("episode")
    ax.set_ylabel("return (reward per episode)")
    ax.set_title("Changing goals: return per episode", fontsize=10)
    ax.legend(fontsize=8, loc="lower right")
    fig.tight_layout()
    fig.savefig(ctx.out / "changing_goals.png", dpi=120)
    plt.close(fig)
