"""Learning the lower-level subgoal policy of each room type, and scoring it in the true rooms.

`learn_policy` infers s2 from fresh walks in each room type (eq. 1-2 with the trained model), plans through
the learned model for targets (`models.abstract.policy_targets`) and fits one `SubgoalPolicy` for all. It never
looks at the rooms' true walls: `score_policy` does, to measure success and steps against the optimum.
"""

from __future__ import annotations

import numpy as np
import torch

from apclab.agents.hierarchy import Lower
from apclab.agents.search import distances_to, world_table
from apclab.config import InferenceConfig
from apclab.envs.gridworld import Layout
from apclab.envs.layouts import Room
from apclab.models.abstract import EXITS, N_GOALS, SubgoalPolicy, door_cells, fit_policy, policy_targets
from apclab.models.apc import APC


def learn_policy(model: APC, inference: InferenceConfig, rooms: list[Room], walks_per_room: int, walk: int,
                 seed: int = 0, fit_steps: int = 1500, augment: int = 3) -> tuple[Lower, dict[str, float]]:
    """The lower level of `rooms` (one size): policy fit on s2 inferred from `walks_per_room` walks per room,
    and `augment` noisy copies of each."""
    shape = rooms[0].shape
    torch.manual_seed(seed)  # the policy's initial weights
    lower = Lower(model, inference, SubgoalPolicy(shape[0] * shape[1], model.cfg.d), shape, walk)
    rng = np.random.default_rng([seed, 7])
    layout = Layout.from_rooms(rooms)
    slot = np.repeat(np.arange(len(rooms)), walks_per_room)
    s2, _, _, _ = lower.infer_s2(layout, slot, layout.random_starts(rng, slot), rng)
    # The policy meets s2 from other walks and from f2's predictions, not only these: train it on noisy copies
    # too (noise of the s2 spread's own scale). The targets stay exact for every copy: they are planned through
    # the model's transition function generated from that very s2.
    noisy = s2[None] + rng.normal(size=(augment, *s2.shape)) * s2.std(0)
    s2 = np.concatenate([s2, noisy.reshape(-1, s2.shape[1])]).astype(np.float32)
    examples, evals = policy_targets(model, s2, shape)
    fit = fit_policy(lower.policy, s2, examples, steps=fit_steps, seed=seed)
    return lower, {**fit, "policy_model_evaluations": evals, "policy_examples": len(examples[0])}


def true_subgoals(room: Room) -> np.ndarray:
    """(8,) target cell of each subgoal in the true room (-1 where none), by the same rule as the model's."""
    h, w = room.shape
    doors = door_cells(room.shape) @ np.array([w, 1])
    free = room.free.reshape(-1).copy()
    out = np.full(len(EXITS) + N_GOALS, -1, dtype=np.int64)
    out[:4] = np.where(free[doors], doors, -1)
    free[doors] = False
    goals = np.flatnonzero(free)[:N_GOALS]
    out[4:4 + len(goals)] = goals
    return out


def score_policy(lower: Lower, rooms: list[Room], seed: int = 1) -> dict:
    """Every (room type, free start cell, subgoal) in the true rooms: success rate and steps against optimal.

    The policy is conditioned on s2 inferred from a fresh walk in that room (after which the agent is moved to
    the start cell). Exits count their exit step; an exit succeeds when the policy takes it from the door."""
    rng = np.random.default_rng([seed, 11])
    h, w = lower.shape
    per_room = []
    for room in rooms:
        layout = Layout.from_rooms([room])
        table = world_table(layout)
        targets = true_subgoals(room)
        starts = np.flatnonzero(room.free.reshape(-1))
        a2, cell = np.meshgrid(np.flatnonzero(targets >= 0), starts, indexing="ij")
        a2, cell = a2.reshape(-1), cell.reshape(-1)
        keep = ~((a2 >= 4) & (cell == targets[a2]))  # a goal subgoal started on its goal is trivial
        a2, cell = a2[keep], cell[keep]
        zeros = np.zeros(len(a2), dtype=np.int64)
        s2, _, _, _ = lower.infer_s2(layout, zeros, layout.random_starts(rng, zeros), rng)
        pos = np.stack(np.divmod(cell, w), axis=1)
        _, _, steps, done, _ = lower.run_subgoal(layout, zeros, pos, a2, s2, targets[a2], max_steps=4 * h * w)
        optimal = np.array([distances_to(table, int(targets[g]))[c] for g, c in zip(a2, cell, strict=True)])
        optimal = optimal + (a2 < 4)
        per_room.append({"room": room.name, "cases": int(len(a2)), "success_rate": float(done.mean()),
                         "mean_steps": float(steps[done].mean()) if done.any() else float("nan"),
                         "mean_optimal_steps": float(optimal[done].mean()) if done.any() else float("nan"),
                         "optimal_share": float((done & (steps == optimal)).mean())})
    cases = sum(r["cases"] for r in per_room)
    return {
        "policy_success_rate": sum(r["success_rate"] * r["cases"] for r in per_room) / cases,
        "policy_optimal_share": sum(r["optimal_share"] * r["cases"] for r in per_room) / cases,
        "policy_steps_over_optimal": sum(r["mean_steps"] * r["cases"] for r in per_room)
        / sum(r["mean_optimal_steps"] * r["cases"] for r in per_room),
        "policy_by_room": per_room,
    }
