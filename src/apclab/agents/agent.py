"""Goal-seeking agents with changing goals (paper Fig. 6 left, Fig. 10), learning where the goal is from reward.

Neither agent is told the goal or handed a list of places it may be. Both hold the same **stated prior**: the
goal is on some cell that their learned lower-level model says is free, in some place of the world they have
explored (every cell reachable in the place's generated transition table), uniform over those cells. They
believe the goal is where the last reward came from and plan there; every cell they step on without a reward
is crossed off (the episode would have ended there), so after the goal moves they head for the nearest cell not
yet crossed off, one plan per decision, until a reward tells them where the goal now is.

- `GoalSeeker(planner)`: plans over abstract actions (`Planner.plan_nearest`: exits by the policy, the last leg
  on the goal room's learned table).
- `GoalSeeker(planner, flat=True)`: the flat control: the same learned models, map and search for the goal,
  planned over primitive actions (`FlatPlanner`), re-planned when the world departs from the prediction.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from apclab.agents.hierarchy import FlatPlanner, Planner
from apclab.envs.gridworld import MOVES, Layout
from apclab.models.abstract import reachable


@dataclass
class GoalSeeker:
    planner: Planner
    flat: bool = False  # plan over primitive actions on the same learned models (the flat control)
    believed: tuple[tuple[int, int], int] | None = None  # (place, cell) of the last reward
    ruled_out: set = field(default_factory=set)
    decisions: int = 0  # plans made
    evaluations: int = 0  # model evaluations of all of them
    _prior: dict = field(init=False)

    def __post_init__(self):
        pl = self.planner
        tables = pl._tables
        doors = np.full(len(tables), int(pl.lower.doors[0]))
        # The stated prior: every cell the learned table of each remembered place reaches from its up door.
        free = reachable(tables, doors) | reachable(tables, np.full(len(tables), int(pl.lower.doors[2])))
        self._prior = {place: np.flatnonzero(free[i]).tolist() for i, place in enumerate(pl.memory.places)}
        self._flat = FlatPlanner(pl) if self.flat else None
        self._rng = np.random.default_rng([len(pl.memory.places), 5])

    def candidates(self) -> dict[tuple[int, int], list[int]]:
        """The cells the goal may still be on: the prior less what has been crossed off."""
        return {p: [c for c in cells if (p, c) not in self.ruled_out] for p, cells in self._prior.items()}

    def _plan(self, place, cell):
        goals = {self.believed[0]: [self.believed[1]]} \
            if self.believed is not None and self.believed not in self.ruled_out else self.candidates()
        if self._flat is not None:
            plan = self._flat.plan_nearest(place, cell, goals)
        else:
            plan = self.planner.plan_nearest(place, cell, goals)
        self.decisions += 1
        if plan is not None:
            self.evaluations += plan.evaluations
        return plan

    def episode(self, layout: Layout, start: tuple[int, tuple[int, int]], place: tuple[int, int],
                goal: tuple[int, int], max_steps: int, step_reward: float = -0.01, goal_reward: float = 1.0):
        """One episode from `start` = (slot, pos) at `place`; `goal` = (slot, cell) is the environment's.

        Returns (return, steps). Only the reward reveals the goal to the agent."""
        w = self.planner.lower.shape[1]
        s, p = np.array([start[0]]), np.array([start[1]])
        steps = 0
        cell = int(p[0, 0] * w + p[0, 1])
        self.ruled_out.add((place, cell))
        while steps < max_steps:
            plan = self._plan(place, cell)
            if plan is None:
                break
            run = self._run_flat if self.flat else self._run_abstract
            s, p, place, steps, arrived = run(layout, plan, s, p, place, steps, max_steps, goal)
            cell = int(p[0, 0] * w + p[0, 1])
            if (int(s[0]), cell) == goal:  # reward: the goal is here
                self.believed = (place, cell)
                self.ruled_out.clear()
                return goal_reward + step_reward * steps, steps
            if arrived:
                self.ruled_out.add((place, cell))
        return step_reward * steps, steps

    def _run_abstract(self, layout, plan, s, p, place, steps, max_steps, goal):
        """Execute a plan's abstract actions until the goal, a failed action or the step limit; every cell
        passed is crossed off. Returns (slot, pos, place, steps, reached the plan's target)."""
        lower = self.planner.lower
        for a2, s2, tgt in zip(plan.a2, plan.s2, plan.targets, strict=True):
            trace: list[int] = []
            budget = min(4 * lower.shape[0] * lower.shape[1], max_steps - steps)
            s, p, n, done, crossed = self.planner.run_option(layout, s, p, a2, s2, tgt, place, budget, goal, trace)
            steps += int(n[0])
            if crossed[0] >= 0:  # the last step went through a door
                self.ruled_out.update((place, c) for c in trace[:-1])
                place = (place[0] + int(MOVES[crossed[0]][0]), place[1] + int(MOVES[crossed[0]][1]))
                self.ruled_out.add((place, trace[-1]))
                if a2 != crossed[0]:
                    return s, p, place, steps, False  # not the exit planned: plan again from here
            else:
                self.ruled_out.update((place, c) for c in trace)
            if (int(s[0]), int(p[0, 0] * lower.shape[1] + p[0, 1])) == goal or steps >= max_steps:
                return s, p, place, steps, False
            if not done[0]:  # the action failed: the room's s2 is suspect, infer it again (one walk)
                if place in self.planner._ids and crossed[0] < 0:
                    s, p, walk = self.planner.refresh(layout, s, p, place, self._rng)
                    steps += walk
                return s, p, place, steps, False
        return s, p, place, steps, True

    def _run_flat(self, layout, plan, s, p, place, steps, max_steps, goal):
        """Execute a flat plan's actions while the world moves as predicted (the agent sees its cell; a jump to
        the opposite door is a crossing). Returns (slot, pos, place, steps, reached the plan's target)."""
        lower = self.planner.lower
        w = lower.shape[1]
        for a, (want_place, want_cell) in zip(plan.actions, plan.states, strict=True):
            if steps >= max_steps:
                return s, p, place, steps, False
            cell = int(p[0, 0] * w + p[0, 1])
            s, p = layout.step(s, p, np.array([a]))
            steps += 1
            new = int(p[0, 0] * w + p[0, 1])
            if lower.crossing(np.array([cell]), np.array([new]), np.array([a]))[0]:
                place = (place[0] + int(MOVES[a][0]), place[1] + int(MOVES[a][1]))
            self.ruled_out.add((place, new))
            if (int(s[0]), new) == goal or (place, new) != (want_place, want_cell):
                return s, p, place, steps, False
        return s, p, place, steps, True
