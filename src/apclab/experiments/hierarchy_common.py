"""What the hierarchy experiments (`planning`, `changing-goals`, `new-world`) share: the world, the learned lower
level of its room types, an exploration to learn f2 from, and room-graph distances for choosing goals."""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from apclab.agents.hierarchy import Exploration, Lower, Planner, explore
from apclab.agents.learn import learn_policy, score_policy
from apclab.agents.search import astar_search, graph_search, state_id, tree_search_cost
from apclab.config import ConfigError, preset
from apclab.envs.gridworld import Layout
from apclab.envs.layouts import World, load_rooms, load_world
from apclab.errors import ApclabError
from apclab.experiments.common import Context, train_rooms
from apclab.models.abstract import fit_f2


@dataclass(frozen=True)
class HierarchyParams:
    """Shared knobs; each experiment's `Params` starts from these."""

    rooms: str = ""  # rooms file ("" = built-in)
    world: str = ""  # world file ("" = built-in 3x3 world of ring and cross)
    tau: int = 15
    train_episodes: int = 64_000
    walks_per_room: int = 32
    policy_fit_steps: int = 800
    explore_steps: int = 0  # higher-level steps of the exploration; 0 = 10 per room of the world
    n_basis: int = 0  # K of the lower level's basis mixture; 0 = model.n_basis of the config
    lr: float = 0.0  # the lower level's learning rate; 0 = train.lr of the config
    paper_inference: bool = False  # the lower level infers s2 as the paper does (one Adam step per transition at
    # eta 0.1 on its error alone), in training and in the rooms, in place of the config's inference section
    optimistic_walk: bool = False  # the table walker tries unseen walls where its table gives no way (Lower.optimistic)
    seed: int = 0

    def __post_init__(self):  # checked when `--set exp.lr=...` is applied, before anything is written
        if self.lr < 0:
            raise ConfigError(f"--set exp.lr: must be >= 0 (0: train.lr of the config), got {self.lr}")


def load_layout(p) -> tuple[World, Layout]:
    rooms = load_rooms(p.rooms or None)
    world = load_world(p.world or None, rooms)
    check_fixed_exits(world, p.world or "<builtin world>")
    return world, Layout.from_world(world)


def check_fixed_exits(world: World, source: str) -> None:
    """The fixed set of abstract actions (exits at edge middles) needs rooms of one size joined at their middles."""
    shapes = sorted({r.shape for r in world.rooms.values()})
    if len(shapes) > 1:
        raise ApclabError(f"{source}: the hierarchy's lower level needs rooms of one size, this world has "
                          f"{', '.join(f'{h}x{w}' for h, w in shapes)}")
    if world.doors and set(world.doors) != set(world.middle_doors()):
        raise ApclabError(f"{source}: this experiment's abstract actions are the fixed exits at edge middles, and "
                          f"this world has doors elsewhere (apclab experiment learned-subgoals plans in it)")


def world_rooms(world: World):
    """The room types a world is built of, in the order of its `Layout.room_names`."""
    return [world.rooms[n] for n in world.rooms]


def learn_lower(ctx: Context, world: World, tag: str = "rooms") -> tuple[Lower, dict]:
    """Train APC on random walks in the world's room types (each alone), then learn the subgoal policy."""
    p = ctx.params
    rooms = world_rooms(world)
    if rooms[0].shape[0] < 3 or rooms[0].shape[1] < 3:
        raise ApclabError(f"world rooms must be at least 3x3 for doors and subgoals, got {rooms[0].shape}")
    cfg = replace(ctx.cfg, train=replace(ctx.cfg.train, episodes=p.train_episodes, lr=p.lr or ctx.cfg.train.lr))
    if p.n_basis:
        cfg = replace(cfg, model=replace(cfg.model, n_basis=p.n_basis))
    if p.paper_inference:
        cfg = replace(cfg, inference=preset("paper").inference)
    model, _, _ = train_rooms(ctx, tag, rooms, p.tau, p.train_episodes, cfg=cfg, seed=p.seed + 1)
    lower, fit = learn_policy(model, cfg.inference, rooms, p.walks_per_room, p.tau, seed=p.seed,
                              fit_steps=p.policy_fit_steps)
    lower.optimistic = p.optimistic_walk
    scores = score_policy(lower, rooms, seed=p.seed + 1)
    ctx.log(f"policy: success {scores['policy_success_rate']:.3f}, optimal share {scores['policy_optimal_share']:.3f}")
    return lower, {**fit, **scores}


def start_of(layout: Layout, slot: int = 0) -> tuple[int, tuple[int, int]]:
    """The first free cell of a slot."""
    r, c = layout.free_cells(slot)[0]
    return slot, (int(r), int(c))


def place_of(layout: Layout, slot: int) -> tuple[int, int]:
    """A slot's place (row, col) in its world, as plain ints (the planner's dictionary keys)."""
    return int(layout.slot_cell[slot][0]), int(layout.slot_cell[slot][1])


def explore_world(ctx: Context, lower: Lower, layout: Layout, seed: int, steps: int | None = None) -> Exploration:
    """Explore from the first free cell of slot 0, knowing only that slot's place in the world."""
    n = steps or ctx.params.explore_steps or 10 * layout.n_slots
    slot, pos = start_of(layout)
    place = place_of(layout, slot)
    return explore(lower, layout, slot, pos, place, n, np.random.default_rng([seed, 3]))


def learn_planner(lower: Lower, memory: Exploration, seed: int, walk_exits: bool = False,
                  consistent_walls: bool = False) -> Planner:
    f2 = fit_f2(memory.records, len(memory.places), lower.model.cfg.d, seed=seed)
    return Planner(lower, f2, memory, walk_exits, consistent_walls)


def f2_scores(planner: Planner, held_out: Exploration, zero_s2: bool = False,
              untried_only: bool = False) -> dict[str, float]:
    """f2 on higher-level steps of another exploration: exit open/blocked, and the next room's type.

    The next room's type is the nearest room-type centre (from the training exploration's s2, by true type)
    of f2's predicted s2; true types are used for scoring only. `zero_s2`: with f2's s2 input zeroed (what the
    place embedding alone carries). `untried_only`: only the (place, exit) pairs the training exploration never
    tried."""
    mem = planner.memory
    ids = mem.place_id()
    rec = held_out.records
    known = np.array([held_out.places[i] in ids for i in rec["place"]])
    place = np.array([ids.get(held_out.places[i], 0) for i in rec["place"]])
    if untried_only:
        tried = set(zip(mem.records["place"].tolist(), mem.records["a2"].tolist(), strict=True))
        known &= np.array([(int(p), int(a)) not in tried for p, a in zip(place, rec["a2"], strict=True)], dtype=bool)
    if not known.any():
        return {"f2_heldout_steps": 0, "f2_open_accuracy": float("nan"), "f2_next_room_accuracy": float("nan"),
                "f2_open_share": float("nan")}
    s2 = rec["s2"][known] * (0.0 if zero_s2 else 1.0)
    opened, s2_next = planner.f2.predict(place[known], s2, rec["a2"][known])
    types = np.unique(mem.true_room)
    centres = np.stack([mem.records["s2"][mem.true_room == t].mean(0) for t in types])
    nearest = types[((s2_next[:, None] - centres[None]) ** 2).sum(-1).argmin(1)]
    went = rec["opened"][known]
    return {"f2_heldout_steps": int(known.sum()),
            "f2_open_accuracy": float((opened == went).mean()),
            "f2_open_share": float(went.mean()),  # the majority-class baseline is max(share, 1 - share)
            "f2_next_room_accuracy": float((nearest[went] == held_out.true_room_next[known][went]).mean())
            if went.any() else float("nan")}


def f2_report(ctx: Context, lower: Lower, layout: Layout, planner: Planner) -> dict[str, float]:
    """f2 as it is: scored on a second, independent exploration; with s2 zeroed (the place embedding alone);
    and, fit on a short exploration (2 higher-level steps per room), on the exits that exploration never tried."""
    p = ctx.params
    held_out = explore_world(ctx, lower, layout, p.seed + 100)
    full = f2_scores(planner, held_out)
    zeroed = f2_scores(planner, held_out, zero_s2=True)
    short = learn_planner(lower, explore_world(ctx, lower, layout, p.seed, steps=2 * layout.n_slots), p.seed)
    untried = f2_scores(short, held_out, untried_only=True)
    return {**full,
            "f2_open_accuracy_s2_zeroed": zeroed["f2_open_accuracy"],
            "f2_next_room_accuracy_s2_zeroed": zeroed["f2_next_room_accuracy"],
            "f2_untried_steps": untried["f2_heldout_steps"],
            "f2_untried_open_accuracy": untried["f2_open_accuracy"],
            "f2_untried_open_share": untried["f2_open_share"],
            "f2_untried_next_room_accuracy": untried["f2_next_room_accuracy"]}


def room_distances(layout: Layout) -> np.ndarray:
    """(S, S) number of doors between slots (BFS over the room graph), -1 where not connected."""
    n = layout.n_slots
    out = np.full((n, n), -1, dtype=np.int64)
    for s in range(n):
        out[s, s] = 0
        frontier, d = [s], 0
        while frontier:
            d += 1
            nxt = []
            for x in frontier:
                for y in layout.neighbour[x]:
                    if y >= 0 and out[s, y] < 0:
                        out[s, y] = d
                        nxt.append(int(y))
            frontier = nxt
    return out


def random_goal(layout: Layout, slot: int, rng: np.random.Generator,
                avoid: tuple[int, int] | None = None) -> int:
    """A cell index drawn uniformly from a slot's free cells (not `avoid` = (slot, cell))."""
    w = layout.room_shape[1]
    cells = [int(r * w + c) for r, c in layout.free_cells(slot) if avoid != (slot, int(r * w + c))]
    return cells[int(rng.integers(len(cells)))]


def query_costs(planner: Planner, layout: Layout, table: np.ndarray, coords: np.ndarray, s_slot: int,
                start: tuple[int, int], g_slot: int, goal: int, tree: bool = False) -> dict:
    """One planning query from (s_slot, start) to cell `goal` of g_slot, by every planner: model evaluations of
    APC (Dijkstra; and A* with the Manhattan heuristic at the abstract level), of graph search and A* over
    primitive actions with the true dynamics (and the MPC tree search with `tree`); APC's plan executed in the
    true world (success, steps) against the optimal path."""
    w = layout.room_shape[1]
    sid, gid = state_id(layout, s_slot, start), state_id(layout, g_slot, divmod(goal, w))
    optimal, graph_cost, _ = graph_search(table, sid, gid)
    _, astar_cost = astar_search(table, coords, sid, gid)
    out = {"optimal_path_steps": optimal, "graph_cost": graph_cost, "astar_cost": astar_cost}
    if tree:
        out["tree_cost"] = tree_search_cost(table, sid, gid)[1]
    here, there = place_of(layout, s_slot), place_of(layout, g_slot)
    plan = planner.plan(here, start[0] * w + start[1], there, goal)
    fast = planner.plan(here, start[0] * w + start[1], there, goal, heuristic=True)
    ok, steps = False, float("nan")
    if plan is not None:
        slot, pos, n, done = planner.execute(layout, plan, s_slot, start)
        ok = bool(done and state_id(layout, slot, pos) == gid)
        steps = float(n) if ok else float("nan")
    return {**out, "success": ok, "apc_path_steps": steps, "apc_found": plan is not None,
            "apc_cost": plan.evaluations if plan is not None else float("nan"),
            "apc_astar_cost": fast.evaluations if fast is not None else float("nan"),
            "apc_astar_found": fast is not None}
