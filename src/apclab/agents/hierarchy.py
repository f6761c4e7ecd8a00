"""The hierarchical APC agent in a world of rooms (paper Sec. III-C, VIII, Fig. 6, 11).

What the agent knows: its position in the current room's own frame (the one-hot observation), the door
convention (doors sit in the middle of a room's edges, `models.abstract.door_cells`), and, at the start of an
exploration, which place of the world it stands in; from then on it dead-reckons its place from the exits it
takes. It never reads the world file: the true dynamics (`Layout.step`) only move it.

- `Lower`: the learned lower level (APC model for `s2`, the subgoal policy) and the moves it makes in a room:
  a short walk to infer `s2` (eq. 1-2), and executing an abstract action with the policy (stopped as soon as
  it stands again on a cell it has stood on: a deterministic policy would loop) or closed loop on the room's
  learned table (each step that ends elsewhere than the table said corrects the walker's copy). Both run for
  a batch of agents at once.
- `explore`: records higher-level steps `(place, s2_T, a2_T, opened, s2_{T+1})` to learn f2 from, and every
  step it took inside a room (`Exploration.seen`).
- `Planner`: Dijkstra (or A*) over abstract states `(place, entry cell)` with f2 for the next state and the
  policy's duration head for each abstract action's cost; every call of either counts as one model evaluation
  (f2 once per (place, exit); a duration for each exit f2 gives as open, except straight back out of the door
  the agent came in by). The goal may be any cell: the last leg, inside the goal's room, is planned on that
  room's transition function as the hypernetwork generates it from the room's remembered s2, where the
  exploration saw a step happen otherwise, as it happened (each (cell, action) read counts as one evaluation).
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
    UNREACHABLE,
    AbstractTransition,
    SubgoalPolicy,
    door_cells,
    model_table,
    value_iteration,
)
from apclab.models.apc import APC

OptionOutcome = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]
"""What running an abstract action returns, per agent: (slot (B,), pos (B, 2), steps (B,), done (B,),
crossed (B,)); `Lower.run_subgoal` says what each means."""


@dataclass
class Lower:
    """The learned lower level shared by every room of one size."""

    model: APC
    inference: InferenceConfig
    policy: SubgoalPolicy
    shape: tuple[int, int]
    walk: int = 15  # steps of the inference walk on entering a room
    optimistic: bool = False  # the table walker, where its table gives no way to the target, tries moves into
    # walls it has not seen (`run_to_cell`)

    @property
    def doors(self) -> np.ndarray:
        return door_cells(self.shape) @ np.array([self.shape[1], 1])  # (4,) door cell indices

    def infer_s2(self, layout: Layout, slot: np.ndarray, pos: np.ndarray, rng: np.random.Generator
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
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

    def run_subgoal(self, layout: Layout, slot: np.ndarray, pos: np.ndarray, a2: np.ndarray, s2: np.ndarray,
                    target: np.ndarray, max_steps: int = 30, stop: tuple[int, int] | None = None,
                    trace: list[int] | None = None, budget: np.ndarray | None = None) -> OptionOutcome:
        """Execute abstract action a2 (B,) with the policy under each room's s2 (B, d) until it completes.

        `target` (B,) is the goal cell index for goal subgoals (ignored for exits). Returns
        (slot, pos, steps (B,), done (B,), crossed (B,)): an exit completes with its exit move from the door
        cell; `crossed` is the direction (0..3) of a move that entered another room, -1 for none (the agent
        sees its cell jump to the opposite door: `crossing`); a crossing ends the option whatever it was, so
        the agent never loses track of its place. `stop` = (slot, cell) halts each agent that reaches it (an
        episode's goal: the environment ends the episode there), with `done` False unless the subgoal also
        completed.
        `trace`, for a batch of one, gets the cell the agent observes after each of its steps; `budget` (B,)
        halts each agent after its own number of steps (at most `max_steps`)."""
        w = self.shape[1]
        b = len(slot)
        steps = np.zeros(b, dtype=np.int64)
        done = np.zeros(b, dtype=bool)
        crossed = np.full(b, -1, dtype=np.int64)
        is_exit = a2 < len(EXITS)
        cell = pos[:, 0] * w + pos[:, 1]
        done |= ~is_exit & (cell == target)
        halted = np.zeros(b, dtype=bool)
        visited = np.zeros((b, self.shape[0] * w), dtype=bool)
        visited[np.arange(b), cell] = True
        for _ in range(max_steps):
            if budget is not None:
                halted |= steps >= budget
            if (done | halted).all():
                break
            act = self.policy.act(cell, a2, s2)
            live = ~done & ~halted
            exit_move = live & is_exit & (cell == self.doors[np.minimum(a2, 3)]) & (act == a2)
            slot, pos, cell, crossed = self._advance(layout, slot, pos, cell, act, live, crossed, halted, steps,
                                                     stop, trace)
            # a step through a door ends the option: a goal cell's index in the next room is not the goal
            done |= exit_move | (live & ~is_exit & (cell == target) & (crossed < 0))
            # The policy is a deterministic function of the cell (a2 and s2 fixed): back on a cell it has stood
            # on (a bump into a wall, or a loop), it would go round for ever. It stops there.
            halted |= live & ~done & (crossed < 0) & visited[np.arange(b), cell]
            visited[np.arange(b), cell] |= live
        return slot, pos, steps, done, crossed

    def run_exit(self, layout: Layout, slot: np.ndarray, pos: np.ndarray, a2: np.ndarray, s2: np.ndarray,
                 max_steps: int, stop: tuple[int, int] | None = None, trace: list[int] | None = None,
                 budget: np.ndarray | None = None, table: np.ndarray | None = None,
                 policy: bool = True, known: np.ndarray | None = None) -> OptionOutcome:
        """Exit `a2` (B,) by the policy; where the policy does not complete it (from the start, with `policy`
        False), by the room's table (B, n, 4): `table`, else the one generated from the same s2 (walk to the
        door cell, then the exit move), with what is left of the budget. Same returns as `run_subgoal`; `done`
        False only where neither reached the door."""
        b = len(slot)
        budget = np.full(b, max_steps) if budget is None else budget
        if policy:
            slot, pos, steps, done, crossed = self.run_subgoal(layout, slot, pos, a2, s2, np.full(b, -1),
                                                               max_steps, stop, trace, budget)
        else:
            steps, done, crossed = np.zeros(b, dtype=np.int64), np.zeros(b, dtype=bool), np.full(b, -1)
        w = self.shape[1]
        on_goal = np.zeros(b, dtype=bool) if stop is None else (slot == stop[0]) & (
            pos[:, 0] * w + pos[:, 1] == stop[1])
        retry = np.flatnonzero(~done & ~on_goal & (steps < budget) & (crossed < 0))
        if not len(retry):
            return slot, pos, steps, done, crossed
        table = model_table(self.model, s2[retry], self.shape) if table is None else table[retry]
        door = self.doors[a2[retry]]
        rs, rp, rsteps, at_door, rcross = self.run_to_cell(layout, slot[retry], pos[retry], table, door,
                                                           max_steps, stop, trace, budget[retry] - steps[retry],
                                                           None if known is None else known[retry])
        go = at_door & (rsteps + steps[retry] < budget[retry])  # one step left for the exit move
        ns, npos = layout.step(rs, rp, a2[retry])
        new_cell = npos[:, 0] * w + npos[:, 1]
        if trace is not None and go[0]:
            trace.append(int(new_cell[0]))
        slot[retry] = np.where(go, ns, rs)
        pos[retry] = np.where(go[:, None], npos, rp)
        steps[retry] += rsteps + go
        done[retry] = go
        crossed[retry] = np.where(go & self.crossing(door, new_cell, a2[retry]), a2[retry], rcross)
        return slot, pos, steps, done, crossed

    def _advance(self, layout: Layout, slot, pos, cell, act, live, crossed, halted, steps, stop, trace):
        """One step of the `live` agents by `act`, shared by `run_subgoal` and `run_to_cell`: a step through a
        door is noted in `crossed` and halts the agent; `steps` counts; `trace` gets agent 0's cell; an agent on
        `stop` halts. `halted` and `steps` are updated in place. Returns (slot, pos, cell, crossed)."""
        w = self.shape[1]
        new_slot, new_pos = layout.step(slot, pos, act)
        cross = live & self.crossing(cell, new_pos[:, 0] * w + new_pos[:, 1], act)
        crossed = np.where(cross, act, crossed)
        halted |= cross
        slot, pos = np.where(live, new_slot, slot), np.where(live[:, None], new_pos, pos)
        steps += live
        cell = pos[:, 0] * w + pos[:, 1]
        if trace is not None and live[0]:
            trace.append(int(cell[0]))
        if stop is not None:  # the environment's episode is over for an agent on its goal
            halted |= live & (slot == stop[0]) & (cell == stop[1])
        return slot, pos, cell, crossed

    def crossing(self, cell: np.ndarray, new_cell: np.ndarray, act: np.ndarray) -> np.ndarray:
        """Whether a step from `cell` by `act` to `new_cell` went through a door: from the door cell of that
        edge to the opposite edge's door cell, a jump no move inside a room of side >= 3 makes."""
        return (cell == self.doors[act]) & (new_cell == self.doors[act ^ 1]) & (new_cell != cell)

    def run_to_cell(self, layout: Layout, slot: np.ndarray, pos: np.ndarray, table: np.ndarray,
                    target: np.ndarray, max_steps: int, stop: tuple[int, int] | None = None,
                    trace: list[int] | None = None, budget: np.ndarray | None = None,
                    known: np.ndarray | None = None) -> OptionOutcome:
        """Walk to cell `target` (B,) of the current room, greedily on value iteration over the room's learned
        table (B, n, 4), re-read from the observed cell at every step (closed loop). A step that ends elsewhere
        than the table says (a wall it did not know, an opening it did not know) corrects that entry of the
        agent's copy of the table, and the values are computed again: what the agent saw overrides what the
        model predicted. Same returns as `run_subgoal` (a step through a door, which the table does not
        foresee, ends the walk there).

        With `optimistic`, a move the table says bumps into a wall, and that was never seen to (`known` (B, n, 4):
        entries witnessed before; the walker's own steps add to it), may still lead to the neighbouring cell,
        at a cost of n steps (the room's cells): more than any path the table believes in, so such a move is
        tried only where the table gives no way to the target, the fewest of them first. Without it a walker
        the table gives no way presses its first move, into a wall, for the rest of its budget."""
        w = self.shape[1]
        b = len(slot)
        table = table.copy()
        rows = np.arange(b)
        guess = None
        if self.optimistic:
            known = np.zeros(table.shape, dtype=bool) if known is None else known.copy()
            guess = _wall_guesses(table, known, self.shape)
        v = value_iteration(table, target[:, None], guess)[:, 0]  # (B, n) predicted steps to the target
        steps = np.zeros(b, dtype=np.int64)
        cell = pos[:, 0] * w + pos[:, 1]
        done = cell == target
        crossed = np.full(b, -1, dtype=np.int64)
        halted = np.zeros(b, dtype=bool)
        n = table.shape[1]
        for _ in range(max_steps):
            if budget is not None:
                halted |= steps >= budget
            if (done | halted).all():
                break
            q = 1 + np.take_along_axis(v, table[rows, cell], axis=1)  # (B, 4) steps to go after each move
            if guess is not None:
                g = guess[rows, cell]
                q = np.minimum(q, np.where(g >= 0, n + np.take_along_axis(v, np.maximum(g, 0), axis=1),
                                           UNREACHABLE))
            act = q.argmin(1)  # (B,)
            live = ~done & ~halted
            before = cell
            slot, pos, cell, crossed = self._advance(layout, slot, pos, cell, act, live, crossed, halted, steps,
                                                     stop, trace)
            done |= live & (cell == target) & (crossed < 0)  # not the target's index in the room a door led to
            seen_now = live & (crossed < 0)
            again = seen_now & (table[rows, before, act] != cell)  # a surprise: the table was wrong there
            table[rows[again], before[again], act[again]] = cell[again]
            if guess is not None:  # a wall tried is a wall known, whatever it turned out to be
                again |= seen_now & (guess[rows, before, act] >= 0)
                known[rows[seen_now], before[seen_now], act[seen_now]] = True
                guess[again] = _wall_guesses(table[again], known[again], self.shape)
            again = np.flatnonzero(again)
            if len(again):
                v[again] = value_iteration(table[again], target[again, None],
                                           None if guess is None else guess[again])[:, 0]
        return slot, pos, steps, done, crossed


def _wall_guesses(table: np.ndarray, known: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """(B, n, 4) the neighbouring cell of each (cell, action) the table says stays put (a bump into a wall) and
    that was never witnessed (`known` False), where that neighbour lies inside the room; -1 elsewhere."""
    neighbour, inside = _neighbours(shape)
    stays = table == np.arange(len(inside))[None, :, None]
    return np.where(stays & ~known & inside[None], neighbour[None], -1)


def _neighbours(shape: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """(n, 4) the cell each move leads to from each cell of a room of `shape`, walls aside (-1 off the room),
    and (n, 4) whether that cell lies inside the room."""
    h, w = shape
    r, c = np.divmod(np.arange(h * w), w)
    nr, nc = r[:, None] + MOVES[None, :, 0], c[:, None] + MOVES[None, :, 1]
    inside = (nr >= 0) & (nr < h) & (nc >= 0) & (nc < w)
    return np.where(inside, nr * w + nc, -1), inside


def consistent_walls(tables: np.ndarray, known: np.ndarray, visited: np.ndarray,
                     shape: tuple[int, int]) -> np.ndarray:
    """Learned room tables (P, n, 4) with their walls made consistent: in a gridworld a wall is a cell, which
    blocks every move into it, so a move from a free cell towards a free neighbour does not stay put. A place's
    free cells are those the agent stood on (`visited` (P, n)) and, from them, every cell its table says a move
    enters (to a fixed point); each move the table says bumps into one of them, and that was not witnessed
    (`known` (P, n, 4) False), becomes the move into it. The learned tables' errors are almost all walls made
    up where the room is open (docs/experiments/planning-scale.md); this removes those the table contradicts
    by entering the cell from another side. Returns a new array."""
    neighbour, inside = _neighbours(shape)
    neighbour = np.maximum(neighbour, 0)  # off the room: any index, masked by `inside`
    n = len(inside)
    free = visited.copy()
    while True:  # the cells a move from a free cell enters are free
        p, cell = np.nonzero(free)
        grown = free.copy()
        grown[p[:, None], tables[p, cell]] = True
        if (grown == free).all():
            break
        free = grown
    stays = tables == np.arange(n)[None, :, None]
    fix = stays & free[:, neighbour] & inside[None] & free[:, :, None] & ~known
    out = tables.copy()
    out[fix] = np.broadcast_to(neighbour, tables.shape)[fix]
    return out


@dataclass
class Exploration:
    """Higher-level steps recorded while exploring, and what the agent remembers of each place."""

    records: dict[str, np.ndarray]
    places: list[tuple[int, int]]  # place id -> place (row, col) in the agent's dead-reckoned frame
    place_s2: np.ndarray  # (n_places, d) mean inferred s2 per place
    primitive_steps: int
    true_room: np.ndarray  # (n_records,) room type index of each record's room (for scoring only)
    true_room_next: np.ndarray
    seen: np.ndarray = field(default_factory=lambda: np.zeros((0, 4), dtype=np.int64))  # (M, 4) (place id,
    # cell, action, cell after) of every step the exploration took inside a room: what the agent saw happen

    def place_id(self) -> dict[tuple[int, int], int]:
        return {p: i for i, p in enumerate(self.places)}


class _Witness:
    """The world as the exploring agent meets it: `step` moves by the true dynamics (`Layout.step`) and notes,
    for a batch of one, each step's (cell, action, cell after) in the room's own frame; the rest is the layout's."""

    def __init__(self, layout: Layout):
        self.layout, self.steps = layout, []
        self.w = layout.room_shape[1]

    def __getattr__(self, name):
        return getattr(self.layout, name)

    def step(self, slot: np.ndarray, pos: np.ndarray, action: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        new_slot, new_pos = self.layout.step(slot, pos, action)
        if len(slot) == 1:
            self.steps.append((int(pos[0, 0] * self.w + pos[0, 1]), int(action[0]),
                               int(new_pos[0, 0] * self.w + new_pos[0, 1])))
        return new_slot, new_pos


def explore(lower: Lower, layout: Layout, slot: int, pos: tuple[int, int], place: tuple[int, int],
            high_steps: int, rng: np.random.Generator) -> Exploration:
    """Explore the world by abstract actions: an untried exit of the current place if there is one, else the way
    to the nearest place that has one; stops when every exit of every place found has been tried (or after
    `high_steps`). On entering a room the agent infers its s2 by a short walk; each exit taken is one
    higher-level step. An exit that neither the policy nor the learned table brings to its door is not recorded
    (nothing was learned of it), the room's s2 is inferred again from a fresh walk, and the exit is tried again
    later, from wherever the agent then stands, up to three times. Every step taken inside a room is kept in
    `seen`, under the place the agent believes it is in."""
    layout = _Witness(layout)
    seen: list[np.ndarray] = []

    def witnessed(place_id: int, since: int) -> None:  # the steps since `since` happened in place_id
        new = np.array(layout.steps[since:], dtype=np.int64).reshape(-1, 3)  # (cell, action, cell after)
        inside = new[~lower.crossing(new[:, 0], new[:, 2], new[:, 1])]  # a step through a door left the room
        seen.append(np.concatenate([np.full((len(inside), 1), place_id), inside], axis=1))

    s = np.array([slot])
    p = np.array([pos])
    s2, s, p, prim = lower.infer_s2(layout, s, p, rng)
    witnessed(0, 0)
    rec: dict[str, list] = {k: [] for k in ("place", "s2", "a2", "opened", "s2_next", "place_next")}
    rooms, rooms_next = [], []
    ids: dict[tuple[int, int], int] = {place: 0}
    seen_s2: dict[int, list[np.ndarray]] = {0: [s2[0]]}
    tried: set[tuple[int, int]] = set()
    failed: dict[tuple[int, int], int] = {}  # attempts at each (place, exit)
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
        n_cells = lower.shape[0] * lower.shape[1]
        since = len(layout.steps)
        s, p, steps, done, crossed = lower.run_exit(layout, s, p, np.array([a2]), s2, 4 * n_cells)
        witnessed(here, since)
        prim += int(steps[0])
        failed[here, a2] = failed.get((here, a2), 0) + 1
        if not done[0] and crossed[0] < 0:
            if failed[here, a2] >= 3:  # tried from three cells and never reached the door: give up on it
                tried.add((here, a2))
            # Neither the policy nor the learned table reached the door: nothing is learned of this exit, and
            # the room's s2 is suspect. Infer it again from a fresh walk (the walk that gave it may have told
            # too little), and go on with that.
            since = len(layout.steps)
            s2, s, p, walk = lower.infer_s2(layout, s, p, rng)
            witnessed(here, since)
            prim += walk
            seen_s2[here].append(s2[0])
            continue
        tried.add((here, a2))
        s2_next = s2
        went = int(crossed[0])
        if went >= 0:  # through a door: the one tried, or (rarely) another the walk stepped through
            place = (place[0] + int(MOVES[went][0]), place[1] + int(MOVES[went][1]))
            ids.setdefault(place, len(ids))
            graph[here][went] = ids[place]
            tried.add((here, went))
            graph.setdefault(ids[place], {})
            since = len(layout.steps)
            s2_next, s, p, walk = lower.infer_s2(layout, s, p, rng)
            witnessed(ids[place], since)
            prim += walk
            seen_s2.setdefault(ids[place], []).append(s2_next[0])
        for k, v in zip(rec, (here, s2[0], went if went >= 0 else a2, went >= 0, s2_next[0], ids[place]),
                        strict=True):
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
        places=places, place_s2=place_s2, primitive_steps=prim,
        true_room=np.array(rooms), true_room_next=np.array(rooms_next),
        seen=np.concatenate(seen).astype(np.int64))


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


GOTO = -1  # the plan's last abstract action: to any cell of the goal's room, by the learned model's table


@dataclass
class Plan:
    a2: list[int]  # abstract actions in order (exits 0..3; GOTO last)
    places: list[tuple[int, int]]  # the place each is taken in
    s2: list[np.ndarray]  # the s2 the policy is conditioned on in each
    targets: list[int]  # goal cell for GOTO, -1 for exits
    predicted_steps: float
    evaluations: int  # model evaluations: f2 calls, duration calls and reads of the goal room's learned table


def _legs(table: np.ndarray, start: int, goals: set[int], reads: set[tuple[int, int]]) -> dict[int, int]:
    """Steps from `start` to each of `goals` by breadth-first search on one room's learned table (n, 4),
    stopping once every goal is found; every (cell, action) it reads is added to `reads`. Goals the model
    gives no way to are left out."""
    dist = {start: 0}
    found = {start: 0} if start in goals else {}
    frontier = [start]
    while frontier and len(found) < len(goals):
        nxt = []
        for x in frontier:
            for a in range(table.shape[1]):
                reads.add((x, a))
                y = int(table[x, a])
                if y in dist:
                    continue
                dist[y] = dist[x] + 1
                if y in goals:
                    found[y] = dist[y]
                nxt.append(y)
        frontier = nxt
    return found


def _guessed_legs(table: np.ndarray, guess: np.ndarray, start: int, goals: set[int],
                  reads: set[tuple[int, int]]) -> dict[int, int]:
    """`_legs` where the table gives no way: Dijkstra on one room's learned table (n, 4), each move 1 step,
    plus the guessed openings (`_wall_guesses`, (n, 4), -1 for none) at n steps each, so that a leg takes as few
    of them as it can. Steps to each of `goals` reached; every (cell, action) read is added to `reads`."""
    n = table.shape[0]
    dist = {start: 0}
    heap = [(0, start)]
    found: dict[int, int] = {}
    while heap and len(found) < len(goals):
        d, x = heapq.heappop(heap)
        if d > dist[x]:
            continue
        if x in goals:
            found[x] = d
        for a in range(table.shape[1]):
            reads.add((x, a))
            for y, step in ((int(table[x, a]), 1), (int(guess[x, a]), n)):
                if y >= 0 and d + step < dist.get(y, np.inf):
                    dist[y] = d + step
                    heapq.heappush(heap, (d + step, y))
    return found


@dataclass
class Planner:
    """Plans over abstract actions with f2 (next place's s2, exit open?), the policy's duration head, and, in
    the goal's room, the lower-level model's own transitions to reach any cell of it."""

    lower: Lower
    f2: AbstractTransition
    memory: Exploration
    walk_exits: bool = False  # execute exits on the place's remembered table (closed loop), not by the policy
    consistent_walls: bool = False  # walls are cells: a move into a cell known to be free succeeds (`_free_cells`)
    _ids: dict = field(init=False)
    _tables: np.ndarray = field(init=False)
    _known: np.ndarray = field(init=False)  # (P, n, 4) the entries of `_tables` the exploration witnessed

    def __post_init__(self):
        self._ids = self.memory.place_id()
        # each remembered place's transition function, as generated from its s2 (read lazily by `plan`: only
        # the cells and actions a search reads count as model evaluations), where the exploration saw a step
        # happen otherwise, as it happened
        self._tables = model_table(self.lower.model, self.memory.place_s2, self.lower.shape)
        self._known = np.zeros(self._tables.shape, dtype=bool)
        self.repair_reads = 0  # table entries read to make the walls consistent (a one-off cost)
        self._witnessed(np.arange(len(self._tables)))

    def _witnessed(self, places: np.ndarray) -> None:
        seen = self.memory.seen
        seen = seen[np.isin(seen[:, 0], places)]
        self._tables[seen[:, 0], seen[:, 1], seen[:, 2]] = seen[:, 3]
        self._known[seen[:, 0], seen[:, 1], seen[:, 2]] = True
        if self.consistent_walls:
            self._free_cells(places, seen)

    def _free_cells(self, places: np.ndarray, seen: np.ndarray) -> None:
        """The tables of `places` (sorted ids) made consistent (`consistent_walls`) with the cells the
        exploration stood on there (`seen`: its rows for those places)."""
        n = self._tables.shape[1]
        visited = np.zeros((len(places), n), dtype=bool)
        row = np.searchsorted(places, seen[:, 0])
        visited[row, seen[:, 1]] = True
        visited[row, seen[:, 3]] = True
        self._tables[places] = consistent_walls(self._tables[places], self._known[places], visited,
                                                self.lower.shape)
        self.repair_reads += len(places) * self._tables[0].size

    def refresh(self, layout: Layout, slot: np.ndarray, pos: np.ndarray, place: tuple[int, int],
                rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, int]:
        """An abstract action failed in `place`: infer its s2 again from a fresh walk there and remember that
        one (and its generated table). Returns (slot, pos, steps walked)."""
        s2, slot, pos, walk = self.lower.infer_s2(layout, slot, pos, rng)
        i = self._ids[place]
        self.memory.place_s2[i] = s2[0]
        self._tables[i] = model_table(self.lower.model, s2, self.lower.shape)[0]
        self._witnessed(np.array([i]))
        return slot, pos, walk

    def table(self, place: tuple[int, int]) -> np.ndarray:
        """(n, 4) the learned lower-level table of a remembered place."""
        return self._tables[self._ids[place]]

    def plan(self, start_place: tuple[int, int], start_cell: int, goal_place: tuple[int, int],
             goal_cell: int, heuristic: bool = False) -> Plan | None:
        """The cheapest plan to one goal cell: Dijkstra over (place, entry cell), or A* with `heuristic` (the
        Manhattan distance to the goal in the agent's own world frame: place x room side + cell, admissible
        since a step moves one cell). None when the goal cannot be reached under the learned models."""
        return self.plan_nearest(start_place, start_cell, {goal_place: [goal_cell]}, heuristic)

    def plan_nearest(self, start_place: tuple[int, int], start_cell: int,
                     goals: dict[tuple[int, int], list[int]], heuristic: bool = False) -> Plan | None:
        """The cheapest plan to whichever of `goals` ({place: cells}) is nearest: one search for all of them.
        The last leg, inside a goal's room, is a breadth-first search on that room's learned table; where that
        finds no way and the walker is optimistic, the walls the table made up are tried at n steps each."""
        ids, mem = self._ids, self.memory
        goals = {pl: set(int(c) for c in cs) for pl, cs in goals.items() if pl in ids and len(cs)}
        if start_place not in ids or not goals:
            return None
        h, w = self.lower.shape
        goal_xy = [(pl[0] * h + c // w, pl[1] * w + c % w) for pl, cs in goals.items() for c in cs]

        def estimate(node) -> float:
            if not heuristic or node[0] == "goal":
                return 0.0
            (pr, pc), cell = node
            r, c = pr * h + cell // w, pc * w + cell % w
            return float(min(abs(r - gr) + abs(c - gc) for gr, gc in goal_xy))

        evals = 0
        reads: set[tuple[tuple[int, int], int, int]] = set()  # (place, cell, action) the last legs read
        s2_of = {start_place: mem.place_s2[ids[start_place]]}
        f2_of: dict[tuple[tuple[int, int], int], tuple[np.ndarray, np.ndarray]] = {}  # (place, a2): f2's answer
        start = (start_place, start_cell)
        best: dict = {start: 0.0}
        parent: dict[tuple, tuple] = {}
        heap = [(estimate(start), 0, start)]
        tie = 1
        closed = set()
        reached = None
        while heap:
            _, _, node = heapq.heappop(heap)
            if node[0] == "goal":
                reached = node
                break
            if node in closed:
                continue
            closed.add(node)
            cost = best[node]
            place, entry = node
            edges: list[tuple[int, float, object]] = []  # (a2, cost of the step, next node)
            if place in goals:
                room_reads: set[tuple[int, int]] = set()
                table = self.table(place)
                legs = _legs(table, entry, goals[place], room_reads)
                if self.lower.optimistic and len(legs) < len(goals[place]):  # as the walker will: try the walls
                    # the table made up (never witnessed), each at the cost of a walk through the whole room
                    guess = _wall_guesses(table[None], self._known[ids[place]][None], self.lower.shape)
                    legs |= _guessed_legs(table, guess[0], entry, goals[place] - legs.keys(), room_reads)
                for cell, leg in legs.items():
                    edges.append((GOTO, float(leg), ("goal", place, cell)))
                reads |= {(place, *r) for r in room_reads}
            # the door the agent came in by (none at the start, even on a door cell: it came in by no door)
            back = int(np.flatnonzero(self.lower.doors == entry)[0]) if node != start and entry in self.lower.doors \
                else -1
            ways = []  # exits worth a duration call: open under f2, to a remembered place, not back out the way in
            # (under the triangle inequality going out and straight back never shortens a path)
            for a2 in range(len(EXITS)):
                if a2 == back:
                    continue
                if (place, a2) not in f2_of:  # f2 depends on the place and its s2, not on the entry: once each
                    # f2's input is the s2 the agent remembers of the place, so its predictions do not drift along
                    # a chain of predictions; its output is the s2 the policy uses in the next room.
                    f2_of[place, a2] = self.f2.predict(np.array([ids[place]]), mem.place_s2[ids[place]][None],
                                                       np.array([a2]))
                    evals += 1
                opened, s2_next = f2_of[place, a2]
                nplace = (place[0] + int(MOVES[a2][0]), place[1] + int(MOVES[a2][1]))
                if opened[0] and nplace in ids:
                    s2_of.setdefault(nplace, s2_next[0])
                    ways.append((a2, nplace))
            if ways:
                dur = self.lower.policy.steps(np.full(len(ways), entry), np.array([a for a, _ in ways]),
                                              s2_of[place][None].repeat(len(ways), 0))
                evals += len(ways)
                edges += [(a2, max(float(t), 1.0), (nplace, int(self.lower.doors[a2 ^ 1])))
                          for (a2, nplace), t in zip(ways, dur, strict=True)]
            for a2, step_cost, nxt in edges:
                c = cost + step_cost
                if nxt not in closed and c < best.get(nxt, np.inf):
                    best[nxt] = c
                    parent[nxt] = (node, a2)
                    heapq.heappush(heap, (c + estimate(nxt), tie, nxt))
                    tie += 1
        if reached is None:
            return None
        a2s, places, node = [], [], reached
        while node in parent:
            node, a2 = parent[node]
            a2s.append(a2)
            places.append(node[0])
        a2s.reverse()
        places.reverse()
        return Plan(a2s, places, [s2_of[p] for p in places], [reached[2] if a == GOTO else -1 for a in a2s],
                    best[reached], evals + len(reads))

    def run_option(self, layout: Layout, slot: np.ndarray, pos: np.ndarray, a2: int, s2: np.ndarray,
                   target: int, place: tuple[int, int], max_steps: int, stop: tuple[int, int] | None = None,
                   trace: list[int] | None = None) -> OptionOutcome:
        """One abstract action of a plan in the true world, for a batch of one: an exit by the policy (with
        `walk_exits`, on `place`'s remembered table), GOTO on that table (an exit the policy fails falls back on
        the table generated from the plan's s2: `Lower.run_exit`). Returns what `Lower.run_subgoal` returns."""
        known = self._known[self._ids[place]][None]
        if a2 == GOTO:
            return self.lower.run_to_cell(layout, slot, pos, self.table(place)[None], np.array([target]),
                                          max_steps, stop, trace, known=known)
        return self.lower.run_exit(layout, slot, pos, np.array([a2]), s2[None], max_steps, stop, trace,
                                   table=self.table(place)[None] if self.walk_exits else None,
                                   policy=not self.walk_exits, known=known if self.walk_exits else None)

    def execute(self, layout: Layout, plan: Plan, slot: int, pos: tuple[int, int], max_steps: int = 0,
                replans: int = 3) -> tuple[int, tuple[int, int], int, bool]:
        """Run the plan in the true world: (slot, pos, primitive steps, goal reached by completed actions).

        `max_steps` bounds each abstract action (0: four times the room's cells). When an action fails (it
        times out, or a step goes through a door it did not plan), the agent infers the room's s2 again
        (`refresh`; the walk counts in the steps) and plans again from where it finds itself, up to `replans`
        times; each new plan's model evaluations are added to `plan.evaluations`."""
        max_steps = max_steps or 4 * self.lower.shape[0] * self.lower.shape[1]
        w = self.lower.shape[1]
        rng = np.random.default_rng([slot, *pos, len(plan.a2)])  # the re-inference walks'
        goal_place, goal_cell = plan.places[-1], plan.targets[-1]
        s, p = np.array([slot]), np.array([pos])
        place, total, current = plan.places[0], 0, plan
        for attempt in range(replans + 1):
            ok = True
            for a2, s2, target in zip(current.a2, current.s2, current.targets, strict=True):
                s, p, steps, done, crossed = self.run_option(layout, s, p, a2, s2, target, place, max_steps)
                total += int(steps[0])
                if crossed[0] >= 0:
                    place = (place[0] + int(MOVES[crossed[0]][0]), place[1] + int(MOVES[crossed[0]][1]))
                if not done[0] or (crossed[0] >= 0) != (a2 != GOTO) or (a2 != GOTO and crossed[0] != a2):
                    ok = False
                    break
            if ok or attempt == replans:
                break
            if place in self._ids:  # the room's s2 is suspect: infer it again before planning again
                s, p, walk = self.refresh(layout, s, p, place, rng)
                total += walk
            again = self.plan(place, int(p[0, 0] * w + p[0, 1]), goal_place, goal_cell)
            if again is None:
                break
            plan.evaluations += again.evaluations
            current = again
        return int(s[0]), (int(p[0, 0]), int(p[0, 1])), total, ok


@dataclass
class FlatPlan:
    actions: list[int]  # primitive actions in order
    states: list[tuple[tuple[int, int], int]]  # the (place, cell) predicted after each
    predicted_steps: float
    evaluations: int  # model evaluations: (state, action) successors asked for, and f2's exit calls


@dataclass
class FlatPlanner:
    """The flat control of the hierarchy: the same learned lower level (each remembered place's generated
    table), the same map (f2's open exits between remembered places), searched over primitive actions by
    breadth-first search with duplicate detection over (place, cell)."""

    planner: Planner

    def plan_nearest(self, start_place: tuple[int, int], start_cell: int,
                     goals: dict[tuple[int, int], list[int]]) -> FlatPlan | None:
        """The shortest predicted action sequence to whichever of `goals` ({place: cells}) is nearest."""
        pl = self.planner
        ids, doors = pl._ids, pl.lower.doors
        targets = {(p, int(c)) for p, cs in goals.items() if p in ids for c in cs}
        start = (start_place, start_cell)
        if start_place not in ids or not targets:
            return None
        opened_of: dict[tuple[tuple[int, int], int], bool] = {}  # (place, exit): f2's answer, asked once each
        evals = 0
        parent: dict = {start: None}
        frontier = [start]
        hit = start if start in targets else None
        while frontier and hit is None:
            nxt = []
            for node in frontier:
                place, cell = node
                table = pl.table(place)
                for a in range(len(EXITS)):
                    evals += 1
                    nplace = (place[0] + int(MOVES[a][0]), place[1] + int(MOVES[a][1]))
                    through = cell == doors[a] and nplace in ids  # f2 decides: asked only here, lazily
                    if through and (place, a) not in opened_of:
                        opened_of[place, a] = bool(pl.f2.predict(np.array([ids[place]]),
                                                                 pl.memory.place_s2[ids[place]][None],
                                                                 np.array([a]))[0][0])
                        evals += 1
                    if through and opened_of[place, a]:
                        y = (nplace, int(doors[a ^ 1]))
                    else:
                        y = (place, int(table[cell, a]))
                    if y in parent:
                        continue
                    parent[y] = (node, a)
                    if y in targets:
                        hit = y
                        break
                    nxt.append(y)
                if hit is not None:
                    break
            frontier = nxt
        if hit is None:
            return None
        actions, states, node = [], [], hit
        while parent[node] is not None:
            prev, a = parent[node]
            actions.append(a)
            states.append(node)
            node = prev
        return FlatPlan(actions[::-1], states[::-1], float(len(actions)), evals)
