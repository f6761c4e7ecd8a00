"""`changing-goals` (paper Fig. 6 left, Fig. 10): reward per episode as the goal moves, APC against three controls.

Every `episodes_per_goal` episodes the goal moves to a cell drawn uniformly from the free cells of the rooms
other than the start room. No agent is told where it is or handed a list of where it may be; all learn it from
the reward (+1 on reaching it, -0.01 per step). In one run, on the same goals and the same episodes:

- `apc`: plans over abstract actions with its learned hierarchy (explored once, before the first episode);
- `flat_model_based`: the same learned lower level, explored map and search for the goal, planning over
  primitive actions;
- `a2c`: an actor-critic over primitive actions, from reward alone;
- `a2c_options`: an actor-critic over the APC agent's abstract actions (the four exits, and "go to cell k" of
  the current room), from reward alone.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass

import matplotlib.pyplot as plt
import numpy as np

from apclab.agents.actor_critic import A2CAgent, A2CConfig, OptionA2C
from apclab.agents.agent import GoalSeeker
from apclab.agents.hierarchy import Planner
from apclab.agents.search import distances_to, state_id, world_table
from apclab.envs.gridworld import Layout
from apclab.experiments.common import Context, write_results
from apclab.experiments.hierarchy_common import (
    HierarchyParams,
    explore_world,
    learn_lower,
    learn_planner,
    load_layout,
    place_of,
    room_distances,
    start_of,
)
from apclab.models.abstract import EXITS, reachable

NAME = "changing-goals"
CLAIM = ("Paper Fig. 6 (left): when the goal moves, the APC agent, planning over abstract actions with its "
         "learned hierarchical world model, is back near the optimal return within an episode or two; a "
         "model-free actor-critic has to learn each new goal again.")
STEP_REWARD, GOAL_REWARD = -0.01, 1.0
AGENTS = ("apc", "flat_model_based", "a2c", "a2c_options")
LABELS = {"apc": "APC (abstract planning)", "flat_model_based": "flat model-based (same models, primitive plans)",
          "a2c": "A2C over primitive actions", "a2c_options": "A2C over the abstract actions"}


@dataclass(frozen=True)
class Params(HierarchyParams):
    goals: int = 4  # goal positions in turn
    episodes_per_goal: int = 40
    max_steps: int = 100
    ac_envs: int = 16  # parallel copies each actor-critic learns from


def params_for(preset: str) -> Params:
    if preset == "debug":
        return Params(train_episodes=8_000, walks_per_room=12, policy_fit_steps=400, goals=2,
                      episodes_per_goal=6, max_steps=60, ac_envs=4,
                      n_basis=32)  # the debug preset's K = 8 left a cell never predicted on 3x3 rooms
    return Params()


def _goals(layout: Layout, p, rng) -> list[tuple[int, int]]:
    """Goal cells drawn uniformly from the free cells of rooms other than the start room, no two in a row in
    the same room."""
    dist = room_distances(layout)[0]
    w = layout.room_shape[1]
    options = [(int(s), int(r * w + c)) for s in np.flatnonzero(dist > 0) for r, c in layout.free_cells(int(s))]
    goals: list[tuple[int, int]] = []
    while len(goals) < p.goals:
        g = options[int(rng.integers(len(options)))]
        if not goals or g[0] != goals[-1][0]:
            goals.append(g)
    return goals


def option_runner(planner: Planner, layout: Layout):
    """The option-level actor-critic's options on the APC agent's lower level: (valid (S, 4 + n), run)."""
    lower = planner.lower
    h, w = lower.shape
    n = h * w
    ids = planner.memory.place_id()
    slot_place = [ids.get(place_of(layout, s), -1) for s in range(layout.n_slots)]
    tables = planner._tables[np.maximum(slot_place, 0)]  # (S, n, 4) the learned table of each slot's place
    known = np.array(slot_place) >= 0
    valid = np.zeros((layout.n_slots, n, len(EXITS) + n), dtype=bool)
    valid[:, :, :len(EXITS)] = True
    free = reachable(tables, np.full(layout.n_slots, int(lower.doors[0]))) & known[:, None]  # (S, n)
    valid[:, :, len(EXITS):] = free[:, None, :] & ~np.eye(n, dtype=bool)[None]
    s2 = planner.memory.place_s2[np.maximum(slot_place, 0)]
    goal = [None]

    def run(slot, pos, option, budget):
        b = len(slot)
        is_exit = option < len(EXITS)
        out_slot, out_pos, steps = slot.copy(), pos.copy(), np.zeros(b, dtype=np.int64)
        cap = 4 * n
        for m, call in ((is_exit, "exit"), (~is_exit, "cell")):
            if not m.any():
                continue
            i = np.flatnonzero(m)
            if call == "exit":
                r = lower.run_exit(layout, slot[i], pos[i], option[i], s2[slot[i]], cap, goal[0],
                                   budget=budget[i])
            else:
                r = lower.run_to_cell(layout, slot[i], pos[i], tables[slot[i]], option[i] - len(EXITS), cap,
                                      goal[0], budget=budget[i])
            out_slot[i], out_pos[i], steps[i] = r[0], r[1], r[2]
        reached = (out_slot == goal[0][0]) & (out_pos[:, 0] * w + out_pos[:, 1] == goal[0][1])
        return out_slot, out_pos, steps, reached

    return valid.reshape(layout.n_slots * n, -1), run, goal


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
    planner = learn_planner(lower, memory, p.seed)
    # each model-based agent on its own copy: what one re-infers of a room (Planner.refresh) is its own
    apc, flat = GoalSeeker(planner), GoalSeeker(copy.deepcopy(planner), flat=True)
    table = world_table(layout)
    a2c = A2CAgent(table, A2CConfig(envs=p.ac_envs), seed=p.seed)
    valid, run_options, option_goal = option_runner(planner, layout)
    options = OptionA2C(len(table), valid, run_options, A2CConfig(envs=p.ac_envs), seed=p.seed)
    start = start_of(layout)
    place = place_of(layout, start[0])
    sid = state_id(layout, *start)
    h, w = layout.room_shape
    starts = (np.full(p.ac_envs, start[0]), np.tile(np.array(start[1]), (p.ac_envs, 1)))
    returns: dict[str, list[float]] = {k: [] for k in AGENTS}
    optimal, goal_log = [], []
    for g_slot, g_cell in _goals(layout, p, rng):
        gid = state_id(layout, g_slot, divmod(g_cell, w))
        best = GOAL_REWARD + STEP_REWARD * int(distances_to(table, gid)[sid])
        option_goal[0] = (g_slot, g_cell)
        for _ in range(p.episodes_per_goal):
            returns["apc"].append(apc.episode(layout, start, place, (g_slot, g_cell), p.max_steps, STEP_REWARD,
                                              GOAL_REWARD)[0])
            returns["flat_model_based"].append(flat.episode(layout, start, place, (g_slot, g_cell), p.max_steps,
                                                            STEP_REWARD, GOAL_REWARD)[0])
            returns["a2c"].append(a2c.episode(sid, gid, p.max_steps, STEP_REWARD, GOAL_REWARD))
            returns["a2c_options"].append(options.episode(
                lambda sl, ps: sl * h * w + ps[:, 0] * w + ps[:, 1], *starts, p.max_steps, STEP_REWARD, GOAL_REWARD))
            optimal.append(best)
            goal_log.append([g_slot, g_cell])
        ctx.log(f"goal {len(optimal) // p.episodes_per_goal}: " + ", ".join(
            f"{k} {np.mean(v[-p.episodes_per_goal:]):.3f}" for k, v in returns.items()) + f", optimal {best:.3f}")
    optimal_a = np.array(optimal)
    changes = list(range(p.episodes_per_goal, len(optimal_a), p.episodes_per_goal))
    after = np.arange(len(optimal_a)) >= p.episodes_per_goal
    agents = {}
    for k, v in returns.items():
        r = np.array(v)
        rec = recovery(r, optimal_a, changes, p.episodes_per_goal)
        agents[k] = {"recovery_episodes": float(np.mean(rec)), "recovery_by_change": rec,
                     "recovery_max": int(max(rec)), "return_after_change": float(r[after].mean())}
    for k, seeker in (("apc", apc), ("flat_model_based", flat)):
        agents[k]["evaluations_per_decision"] = seeker.evaluations / max(seeker.decisions, 1)
        agents[k]["decisions"] = seeker.decisions
    metrics = {
        "goal_cells": "any",
        **{f"{k}_recovery_episodes": agents[k]["recovery_episodes"] for k in AGENTS},
        **{f"{k}_return_after_change": agents[k]["return_after_change"] for k in AGENTS},
        "optimal_return_after_change": float(optimal_a[after].mean()),
        "apc_evaluations_per_decision": agents["apc"]["evaluations_per_decision"],
        "flat_model_based_evaluations_per_decision": agents["flat_model_based"]["evaluations_per_decision"],
        "agents": agents,
        "explore_primitive_steps": memory.primitive_steps,
        "policy_success_rate": policy_metrics["policy_success_rate"],
        "returns": {k: list(v) for k, v in returns.items()}, "optimal_returns": optimal_a.tolist(),
        "goals": goal_log[::p.episodes_per_goal],
    }
    _plot(ctx, returns, optimal_a, changes)
    notes = (f"Recovery: episodes after a change before the first return >= 90% of optimal ({p.episodes_per_goal} "
             f"= not within the goal's {p.episodes_per_goal} episodes). Each actor-critic's return is the mean "
             f"over its {p.ac_envs} parallel copies. The model-based agents' prior over the goal: uniform over the "
             "cells their learned model says are free, in every place explored (agents/agent.py).")
    return write_results(ctx, NAME, CLAIM, metrics, ["changing_goals.png"], notes=notes)


def _plot(ctx: Context, returns: dict, optimal, changes) -> None:
    fig, ax = plt.subplots(figsize=(9, 4))
    ax.plot(optimal, "k--", lw=1, label="optimal")
    for k, v in returns.items():
        ax.plot(v, "-", alpha=0.85, lw=1.2, label=LABELS[k])
    for i, c in enumerate(changes):
        ax.axvline(c - 0.5, color="grey", ls=":", lw=1, label="goal moves" if i == 0 else None)
    ax.set_xlabel("episode")
    ax.set_ylabel("return (reward per episode)")
    ax.set_title("Changing goals: return per episode", fontsize=10)
    ax.legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    fig.savefig(ctx.out / "changing_goals.png", dpi=120)
    plt.close(fig)
