"""The hierarchical APC agent in a world of rooms (paper Sec. III-C, VIII, Fig. 6, 11).

What the agent knows: its position in the current room's own frame (the one-hot observation), the door
convention (doors sit in the middle of a room's edges, `models.abstract.door_cells`), and, at the start of an
exploration, which place of the world it stands in; from then on it dead-reckons its place from the exits it
takes. It never reads the world file: the true dynamics (`Layout.step`) only move it.

- `Lower`: the learned lower level (APC model for `s2`, the subgoal policy) and the moves it makes in a room:
  a short walk to infer `s2` (eq. 1-2), and executing an abstract action with the policy. Both run for a
  batch of agents at once.
- `explore`: records higher-level steps `(place, s2_T, a2_T, opened, s2_{T+1})` to learn f2 from.
- `Planner`: Dijkstra over abstract states `(place, entry cell)` with f2 for the next state and the policy's
  duration head for each abstract action's cost; every call of either counts as one model evaluation.
"""

from __future__ import annotations

import heapq
from dataclasses import dataclass, field

import numpy as np
import torch

from apclab.config import InferenceConfig
from apclab.envs.gridworld import MOVES, Layout, observe
from apclab.inference import S2Inference
from apclab.models.abstract import (
    EXITS,
    AbstractTransition,
    SubgoalPolicy,
    door_cells,
    model_table,
    subgoal_cells,
)
from apclab.models.apc import APC


@dataclass
class Lower:
    """The learned lower level shared by every room of one size."""

    model: APC
    inference: InferenceConfig
    policy: SubgoalPolicy
    shape: tuple[int, int]
    walk: int = 15  # steps of the inference walk on entering a room

    @property
    def doors(self) -> np.ndarray:
        return door_cells(self.shape) @ np.array([self.shape[1], 1])  # (4,) door cell indices

    def infer_s2(self, layout: Layout, slot: np.ndarray, pos: np.ndarray, rng: np.random.Generator):
        """A random walk of `walk` steps that never steps over the frame's edge, inferring s2 as it goes.

        Returns (s2 (B, d), slot, pos, steps taken)."""
        h, w = self.shape
        b = len(slot)
        state = S2Inference(self.model, self.inference, b)
        obs = torch.as_tensor(observe(layout, slot, pos, "position"), dtype=torch.float32)
        for _ in range(self.walk):
            # Moves allowed in the room's own frame: not off its edge (that could leave through a door).
            allowed = np.stack([pos[:, 0] > 0, pos[:, 0] < h - 1, pos[:, 1] > 0, pos[:, 1] < w - 1], axis=1)
            u = rng.random((b, 4)) * allowed
            a = u.argmax(1)
            slot, pos = layout.step(slot, pos, a)
            nxt = torch.as_tensor(observe(layout, slot, pos, "position"), dtype=torch.float32)
            state.observe_batch(obs, torch.as_tensor(a), nxt)
            obs = nxt
        return state.s2.numpy().copy(), slot, pos, self.walk

    def goal_cells(self, s2: np.ndarray) -> np.ndarray:
        """(B, 4) the cells of goal-0..3 of each room, read off the learned model; -1 where none."""
        return subgoal_cells(model_table(self.model, s2, self.shape), self.shape)[:, len(EXITS):]

    def run_subgoal(self, layout: Layout, slot: np.ndarray, pos: np.ndarray, a2: np.ndarray, s2: np.ndarray,
                    target: np.ndarray, max_steps: int = 30, stop: tuple[int, int] | None = None):
        """Execute abstract action a2 (B,) with the policy under each room's s2 (B, d) until it completes.

        `target` (B,) is the goal cell index for goal subgoals (ignored for exits). Returns
        (slot, pos, steps (B,), done (B,), crossed (B,)): an exit completes with its exit move from the door
        cell; `crossed` says whether that move entered another room (the agent sees its cell jump to the
        opposite door). `stop` = (slot, cell), for a batch of one, ends the run on reaching it (an episode's
        goal: the environment ends the episode there), with `done` False unless the subgoal also completed."""
        w = self.shape[1]
        b = len(slot)
        steps = np.zeros(b, dtype=np.int64)
        done = np.zeros(b, dtype=bool)
        crossed = np.zeros(b, dtype=bool)
        is_exit = a2 < len(EXITS)
        cell = pos[:, 0] * w + pos[:, 1]
        done |= ~is_exit & (cell == target)
        for _ in range(max_steps):
            if done.all():
                break
            act = self.policy.act(cell, a2, s2)
            new_slot, new_pos = layout.step(slot, pos, act)
            live = ~done
            new_cell = new_pos[:, 0] * w + new_pos[:, 1]
            exit_move = live & is_exit & (cell == self.doors[np.minimum(a2, 3)]) & (act == a2)
            crossed |= exit_move & (new_cell == self.doors[np.minimum(a2, 3) ^ 1]) & (new_cell != cell)
            slot, pos = np.where(live, new_slot, slot), np.where(live[:, None], new_pos, pos)
            steps += live
            cell = pos[:, 0] * w + pos[:, 1]
            done |= exit_move | (live & ~is_exit & (cell == target))
            if stop is not None and ((slot == stop[0]) & (cell == stop[1]) & live).any():
                break  # the environment's episode is over
        return slot, pos, steps, done, crossed


@dataclass
class Exploration:
    """Higher-level steps recorded while exploring, and what the agent remembers of each place."""

    records: dict[str, np.ndarray]
    places: list[tuple[int, int]]  # place id -> place (row, col) in the agent's dead-reckoned frame
    place_s2: np.ndarray  # (n_places, d) mean inferred s2 per place
    place_goals: np.ndarray  # (n_places, 4) goal cells per place, from the learned model at its s2
    primitive_steps: int
    true_room: np.ndarray  # (n_records,) room type index of each record's room (for scoring only)
    true_room_next: np.ndarray

    def place_id(self) -> dict[tuple[int, int], int]:
        return {p: i for i, p in enumerate(self.places)}


def explore(lower: Lower, layout: Layout, slot: int, pos: tuple[int, int], place: tuple[int, int],
            high_steps: int, rng: np.random.Generator) -> Exploration:
    """Explore the world by abstract actions: an untried exit of the current place if there is one, else the way
    to the nearest place that has one; stops when every exit of every place found has been tried (or after
    `high_steps`). On entering a room the agent infers its s2 by a short walk; each exit taken is one
    higher-level step."""
    s = np.array([slot])
    p = np.array([pos])
    s2, s, p, prim = lower.infer_s2(layout, s, p, rng)
    rec: dict[str, list] = {k: [] for k in ("place", "s2", "a2", "opened", "s2_next", "place_next")}
    rooms, rooms_next = [], []
    ids: dict[tuple[int, int], int] = {place: 0}
    seen_s2: dict[int, list[np.ndarray]] = {0: [s2[0]]}
    tried: set[tuple[int, int]] = set()
    graph: dict[int, dict[int, int]] = {0: {}}  # place id -> {exit: place id} for the exits found open
    for _ in range(high_steps):
        here = ids[place]
        untried = [a for a in range(4) if (here, a) not in tried]
        if untried:
            a2 = int(rng.choice(untried))
        else:  # head for the nearest place with an exit not yet tried, over the exits known to be open
            a2 = _towards_untried(graph, here, tried)
            if a2 < 0:
                break  # every exit of every place reached has been tried: the exploration is complete
        room = int(layout.slot_room[s[0]])
        s, p, steps, _, crossed = lower.run_subgoal(layout, s, p, np.array([a2]), s2, np.array([-1]))
        prim += int(steps[0])
        tried.add((here, a2))
        s2_next = s2
        if crossed[0]:
            place = (place[0] + int(MOVES[a2][0]), place[1] + int(MOVES[a2][1]))
            ids.setdefault(place, len(ids))
            graph[here][a2] = ids[place]
            graph.setdefault(ids[place], {})
            s2_next, s, p, walk = lower.infer_s2(layout, s, p, rng)
            prim += walk
            seen_s2.setdefault(ids[place], []).append(s2_next[0])
        for k, v in zip(rec, (here, s2[0], a2, bool(crossed[0]), s2_next[0], ids[place]), strict=True):
            rec[k].append(v)
        rooms.append(room)
        rooms_next.append(int(layout.slot_room[s[0]]))
        s2 = s2_next
    places = sorted(ids, key=ids.get)
    place_s2 = np.stack([np.mean(seen_s2[i], axis=0) for i in range(len(places))]).astype(np.float32)
    place_next = np.array(rec["place_next"], dtype=np.int64)
    return Exploration(
        records={"place": np.array(rec["place"], dtype=np.int64), "s2": np.array(rec["s2"], dtype=np.float32),
                 "a2": np.array(rec["a2"], dtype=np.int64), "opened": np.array(rec["opened"]),
                 "s2_next": np.array(rec["s2_next"], dtype=np.float32), "place_next": place_next,
                 # f2's target: the next place's s2 averaged over every visit (one walk's inference is noisy)
                 "s2_target": place_s2[place_next], "s2_memory": place_s2[np.array(rec["place"], dtype=np.int64)]},
        places=places, place_s2=place_s2, place_goals=lower.goal_cells(place_s2), primitive_steps=prim,
        true_room=np.array(rooms), true_room_next=np.array(rooms_next))


def _towards_untried(graph: dict[int, dict[int, int]], here: int, tried: set[tuple[int, int]]) -> int:
    """The first exit on a shortest path (in rooms) to a place with an untried exit; -1 if there is none."""
    first = {here: -1}
    frontier = [here]
    while frontier:
        nxt = []
        for x in frontier:
            for a2, y in sorted(graph[x].items()):
                if y in first:
                    continue
                first[y] = a2 if x == here else first[x]
                if any((y, a) not in tried for a in range(4)):
                    return first[y]
                nxt.append(y)
        frontier = nxt
    return -1


@dataclass
class Plan:
    a2: list[int]  # abstract actions in order
    places: list[tuple[int, int]]  # the place each is taken in
    s2: list[np.ndarray]  # the s2 the policy is conditioned on in each
    targets: list[int]  # goal cell for goal subgoals, -1 for exits
    predicted_steps: float
    evaluations: int  # model evaluations (f2 and duration calls)


@dataclass
class Planner:
    """Plans over abstract actions with f2 (next place's s2, exit open?) and the policy's duration head."""

    lower: Lower
    f2: AbstractTransition
    memory: Exploration
    _ids: dict = field(init=False)

    def __post_init__(self):
        self._ids = self.memory.place_id()

    def plan(self, start_place: tuple[int, int], start_cell: int, goal_place: tuple[int, int],
             goal_cell: int) -> Plan | None:
        """Dijkstra over (place, entry cell); None when the goal cannot be reached under the learned models."""
        ids, mem = self._ids, self.memory
        if start_place not in ids or goal_place not in ids:
            return None
        goal_k = np.flatnonzero(mem.place_goals[ids[goal_place]] == goal_cell)
        if len(goal_k) == 0:
            return None
        evals = 0
        s2_of = {start_place: mem.place_s2[ids[start_place]]}
        f2_of: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]] = {}
        best: dict = {(start_place, start_cell): 0.0}
        parent: dict[tuple, tuple] = {}
        heap = [(0.0, 0, (start_place, start_cell))]
        tie = 1
        while heap:
            cost, _, node = heapq.heappop(heap)
            if node == "goal":
                break
            if best.get(node, np.inf) < cost:
                continue
            place, entry = node
            s2 = s2_of[place][None]
            a2s = list(range(len(EXITS))) + ([len(EXITS) + int(goal_k[0])] if place == goal_place else [])
            dur = self.lower.policy.steps(np.full(len(a2s), entry), np.array(a2s), s2.repeat(len(a2s), 0))
            if place not in f2_of:  # f2 depends on the place and its s2, not on the entry cell: once per place
                # f2's input is the s2 the agent remembers of the place, so its predictions do not drift along a
                # chain of predictions; its output is the s2 the policy uses in the next room.
                here_s2 = mem.place_s2[ids[place]][None].repeat(4, 0)
                f2_of[place] = self.f2.predict(np.full(4, ids[place]), here_s2, np.arange(4))
                evals += 4
            opened, s2_next = f2_of[place]
            evals += len(a2s)
            for i, a2 in enumerate(a2s):
                c = cost + max(float(dur[i]), 1.0)
                if a2 >= len(EXITS):
                    nxt = "goal"
                elif opened[a2]:
                    nplace = (place[0] + int(MOVES[a2][0]), place[1] + int(MOVES[a2][1]))
                    if nplace not in ids:
                        continue
                    s2_of.setdefault(nplace, s2_next[a2])
                    nxt = (nplace, int(self.lower.doors[a2 ^ 1]))
                else:
                    continue
                if c < best.get(nxt, np.inf):
                    best[nxt] = c
                    parent[nxt] = (node, a2)
                    heapq.heappush(heap, (c, tie, nxt))
                    tie += 1
        if "goal" not in parent:
            return None
        a2s, places, node = [], [], "goal"
        while node in parent:
            node, a2 = parent[node]
            a2s.append(a2)
            places.append(node[0])
        a2s.reverse()
        places.reverse()
        return Plan(a2s, places, [s2_of[p] for p in places],
                    [goal_cell if a >= len(EXITS) else -1 for a in a2s], best["goal"], evals)

    def execute(self, layout: Layout, plan: Plan, slot: int, pos: tuple[int, int], max_steps: int = 30):
        """Run the plan in the true world: (slot, pos, primitive steps, all subgoals completed)."""
        s, p = np.array([slot]), np.array([pos])
        total, ok = 0, True
        for a2, s2, target in zip(plan.a2, plan.s2, plan.targets, strict=True):
            s, p, steps, done, _ = self.lower.run_subgoal(layout, s, p, np.array([a2]), s2[None],
                                                          np.array([target]), max_steps)
            total += int(steps[0])
            ok &= bool(done[0])
        return int(s[0]), (int(p[0, 0]), int(p[0, 1])), total, ok

