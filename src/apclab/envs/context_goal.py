"""A task whose right move depends on a context the observation does not show (the `context-rl` experiment).

Rooms of one size; each episode draws one room uniformly and starts the agent on a free cell of its bottom row.
The goal is a cell of that room (by default the top-left corner in `west`, the top-right in `east`, the rooms of
the built-in `cue.rooms`), never shown: the observation is the agent's position in the room's frame, the same in
every room. The other rooms' goal cells are traps: stepping on one ends the episode at a loss, as the wrong arm
of a T-maze does. The rooms differ only in the walls of the row above the start, so what the agent learns of the
room it learns from how its first moves turn out, and above that row every room looks alike. In `cue.rooms` every
way up then passes one gap in the same place in both rooms, so where an agent stands above it says nothing of
the room it came from: a policy without memory cannot do better than guess.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from apclab.envs.gridworld import N_ACTIONS, GridEnv, Layout
from apclab.envs.layouts import Room, load_rooms, select_rooms
from apclab.errors import ApclabError

STEP_REWARD, GOAL_REWARD, TRAP_REWARD = -0.01, 1.0, -1.0
CUE_ROOMS = "cue.rooms"
CUE_GOALS = {"west": (0, 0), "east": (0, 4)}


def cue_rooms() -> list[Room]:
    """The built-in rooms of the task, `west` and `east` (`cue.rooms`)."""
    return select_rooms(load_rooms(builtin=CUE_ROOMS), list(CUE_GOALS), f"<builtin>/{CUE_ROOMS}")


class ContextGoalEnv(GridEnv):
    """
    ## Description
    One of `rooms` per episode (uniformly), the agent on a free cell of the bottom row (uniformly); the goal is
    `goals[room]`, and the goals of the other rooms are traps. The observation (`position`, `patch` or both, as
    `GridEnv`) does not say which room it is.

    ## Reward
    +1 on reaching the goal, -1 on stepping on a trap (either ends the episode), -0.01 for every other step.

    ## Termination
    Terminates on the goal or a trap; truncates after `max_steps` steps.
    """

    def __init__(self, rooms: list[Room] | None = None, goals: dict[str, tuple[int, int]] | None = None,
                 obs: str = "position", patch: int = 3, max_steps: int = 30, render_mode: str | None = None):
        rooms = rooms or cue_rooms()
        goals = goals or CUE_GOALS
        missing = [r.name for r in rooms if r.name not in goals]
        if missing:
            raise ApclabError(f"ContextGoalEnv: no goal given for room {missing[0]!r}")
        super().__init__(Layout.from_rooms(rooms), obs=obs, patch=patch, max_steps=max_steps,
                         render_mode=render_mode)
        self.goals = np.array([goals[r.name] for r in rooms], dtype=np.int64)  # (rooms, 2)
        for r, (row, col) in zip(rooms, self.goals, strict=True):
            if not r.free[row, col]:
                raise ApclabError(f"ContextGoalEnv: the goal {(int(row), int(col))} of room {r.name!r} is a wall")
        self._traps = [{tuple(int(x) for x in g) for g in self.goals} - {tuple(int(x) for x in own)}
                       for own in self.goals]
        self._starts = [np.flatnonzero(r.free[-1]) for r in rooms]
        if any(len(s) == 0 for s in self._starts):
            raise ApclabError("ContextGoalEnv: every room needs a free cell in its bottom row to start on")

    def reset(self, *, seed: int | None = None, options: dict | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        gym.Env.reset(self, seed=seed)
        self._slot = self.np_random.integers(0, self.layout.n_slots, size=1)
        starts = self._starts[int(self._slot[0])]
        self._pos = np.array([[self.layout.room_shape[0] - 1, int(starts[self.np_random.integers(len(starts))])]])
        self._t = 0
        return self._obs(), self._info()

    def step(self, action: int) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        self._slot, self._pos = self.layout.step(self._slot, self._pos, np.array([int(action)]))
        self._t += 1
        slot, cell = int(self._slot[0]), tuple(int(x) for x in self._pos[0])
        reached, trapped = cell == tuple(int(x) for x in self.goals[slot]), cell in self._traps[slot]
        reward = GOAL_REWARD if reached else TRAP_REWARD if trapped else STEP_REWARD
        return self._obs(), reward, reached or trapped, self._t >= self.max_steps, self._info()

    def optimal_return(self) -> float:
        """The expected return of the best policy that knows the room: exact, over the uniform room and start
        (breadth-first distances in each room)."""
        values = []
        for slot, (goal, starts) in enumerate(zip(self.goals, self._starts, strict=True)):
            dist = self._distances_to(slot, (int(goal[0]), int(goal[1])))
            values.append(np.mean([_return(dist[(self.layout.room_shape[0] - 1, int(c))]) for c in starts]))
        return float(np.mean(values))

    def _distances_to(self, slot: int, goal: tuple[int, int]) -> dict[tuple[int, int], int]:
        """Steps from every cell of room `slot` to `goal`, breadth-first over the moves (grid moves reverse)."""
        dist, frontier = {goal: 0}, [goal]
        actions = np.arange(N_ACTIONS)
        while frontier:
            nxt = []
            for cell in frontier:
                _, to = self.layout.step(np.full(N_ACTIONS, slot), np.tile(cell, (N_ACTIONS, 1)), actions)
                for c in map(tuple, to.tolist()):
                    if c not in dist:
                        dist[c] = dist[cell] + 1
                        nxt.append(c)
            frontier = nxt
        return dist


def _return(steps: int) -> float:
    """The return of an episode that reaches the goal in `steps` steps (the last one rewarded +1)."""
    return GOAL_REWARD + STEP_REWARD * (steps - 1)
