"""The hierarchical APC agent with changing goals (paper Fig. 6 left, Fig. 10), learning from reward alone.

Like the actor-critic it is compared with, the agent is not told the goal. Its hierarchical world model (the
lower level, f2 and what it remembers of each place) makes finding it cheap: it believes the goal is where the
last reward came from and plans there over abstract actions; when it arrives and no reward comes, the goal has
moved, so it crosses that candidate off and plans to the nearest remaining goal subgoal of the world
(the goals are subgoal cells, `goal-k` of some room, as in Fig. 11), until a reward tells it where the goal is.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from apclab.agents.hierarchy import Planner
from apclab.envs.gridworld import MOVES, Layout


@dataclass
class GoalSeeker:
    planner: Planner
    max_plan_steps: int = 30
    believed: tuple[tuple[int, int], int] | None = None  # (place, cell) of the last reward
    ruled_out: set = field(default_factory=set)

    def candidates(self) -> list[tuple[tuple[int, int], int]]:
        mem = self.planner.memory
        return [(place, int(c)) for place, goals in zip(mem.places, mem.place_goals, strict=True)
                for c in goals if c >= 0 and (place, int(c)) not in self.ruled_out]

    def _next_target(self, place, cell):
        if self.believed is not None and self.believed not in self.ruled_out:
            plan = self.planner.plan(place, cell, *self.believed)
            if plan is not None:
                return self.believed, plan
        best = None
        for cand in self.candidates():
            plan = self.planner.plan(place, cell, *cand)
            if plan is not None and (best is None or plan.predicted_steps < best[1].predicted_steps):
                best = (cand, plan)
        return best if best is not None else (None, None)

    def episode(self, layout: Layout, start: tuple[int, tuple[int, int]], place: tuple[int, int],
                goal: tuple[int, int], max_steps: int, step_reward: float = -0.01, goal_reward: float = 1.0):
        """One episode from `start` = (slot, pos) at `place`; `goal` = (slot, cell) is the environment's.

        Returns (return, steps). Only the reward reveals the goal to the agent."""
        lower = self.planner.lower
        w = lower.shape[1]
        s, p = np.array([start[0]]), np.array([start[1]])
        steps = 0
        while steps < max_steps:
            cell = int(p[0, 0] * w + p[0, 1])
            target, plan = self._next_target(place, cell)
            if plan is None:
                break
            for a2, s2, tgt in zip(plan.a2, plan.s2, plan.targets, strict=True):
                budget = min(self.max_plan_steps, max_steps - steps)
                s, p, n, done, crossed = lower.run_subgoal(layout, s, p, np.array([a2]), s2[None],
                                                           np.array([tgt]), budget, stop=goal)
                steps += int(n[0])
                if crossed[0]:
                    place = (place[0] + int(MOVES[a2][0]), place[1] + int(MOVES[a2][1]))
                here = (int(s[0]), int(p[0, 0] * w + p[0, 1]))
                if here == goal:  # reward: the goal is here
                    self.believed = (place, here[1])
                    self.ruled_out.clear()
                    return goal_reward + step_reward * steps, steps
                if not done[0] or steps >= max_steps:
                    break
            else:  # the plan ran to its end at the target without a reward: the goal is elsewhere
                self.ruled_out.add(target)
        return step_reward * steps, steps
