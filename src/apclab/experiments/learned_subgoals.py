"""`learned-subgoals` (beyond the paper, Sec. VI-B's future work): abstract actions learned, not listed.

In a world whose doors sit off the middles of the rooms' edges, the paper's fixed set of abstract actions (the
four exits at edge middles) cannot leave most rooms. Here the agent learns its abstract actions instead: it
explores by random walks (a jump of its observed cell marks a door), takes the shortest paths through each room's
learned table to each door it saw as segments of its own behaviour, learns a policy network generated from a
latent `a2` by a hypernetwork with `a2` inferred from each segment by prediction-error descent on the policy's
likelihood (`apclab.agents.options`), and takes as a room's abstract actions the distinct exits its inferred
`a2` lead to. Both sets then plan by the same planner over (place, entry cell) and run in the true world by the
same executor, on the same exploration, tables and queries: only the abstract actions differ.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import matplotlib.pyplot as plt
import numpy as np
import torch
from sklearn.cluster import KMeans
from sklearn.metrics import adjusted_rand_score

from apclab.agents.options import (
    OptionNet,
    OptionPlanner,
    execute,
    exit_segments,
    find_exits,
    fit_options,
    fixed_exits,
    infer_a2,
    offered_actions,
    option_optimal_share,
    place_key,
    room_cells,
)
from apclab.agents.search import graph_search, state_id, world_table
from apclab.config import InferenceConfig
from apclab.envs.gridworld import N_ACTIONS, Layout
from apclab.envs.layouts import load_rooms, load_world
from apclab.errors import ApclabError
from apclab.experiments.common import Context, train_rooms, write_results
from apclab.inference import S2Inference
from apclab.models.abstract import model_table
from apclab.models.apc import APC

NAME = "learned-subgoals"
CLAIM = ("Beyond the paper (Sec. VI-B leaves subgoal learning as future work): abstract actions learned as latent "
         "a2 inferred from segments of the agent's own behaviour reach every room of a world whose doors are off "
         "the edge middles, where the paper's fixed exits cannot.")


@dataclass(frozen=True)
class Params:
    rooms: str = ""  # rooms file ("" = built-in)
    world: str = ""  # world file ("" = built-in doors.world, the test world; doors-validation.world chose settings)
    tau: int = 15  # walk length of the lower level's training data, and of the walk that infers a room's s2
    train_episodes: int = 64_000
    explorers: int = 16  # random walkers, each knowing only its starting place
    explore_steps: int = 1500  # primitive steps per walker
    a2_dim: int = 4
    option_updates: int = 1500
    infer_steps: int = 100  # Adam steps of a2 inference from 0 on each segment
    queries: int = 40
    seed: int = 0


def params_for(preset: str) -> Params:
    if preset == "debug":
        return Params(train_episodes=4_000, explorers=8, explore_steps=600, option_updates=300, infer_steps=50,
                      queries=8)
    return Params()


def place_s2(model: APC, cfg: InferenceConfig, seen: np.ndarray, places: list[int], walk: int,
             n_cells: int) -> dict[int, np.ndarray]:
    """Each place's s2, inferred from the first `walk` steps the exploration took inside it: (place, cell,
    action, cell after) rows, all places at once."""
    rows = [seen[seen[:, 0] == p][:walk] for p in places]
    t = min(len(r) for r in rows)
    if t == 0:
        raise ApclabError("learned-subgoals: the exploration never stepped inside one of the places it found")
    steps = np.stack([r[:t] for r in rows])  # (P, t, 4)
    eye = torch.eye(n_cells)
    state = S2Inference(model, cfg, len(places))
    for k in range(t):
        state.observe_batch(eye[steps[:, k, 1]], torch.as_tensor(steps[:, k, 2]), eye[steps[:, k, 3]])
    if cfg.final_steps:
        state.settle(cfg.final_steps)
    return {p: state.s2[i].numpy().copy() for i, p in enumerate(places)}


def corrected_tables(model: APC, s2: dict[int, np.ndarray], seen: np.ndarray, shape: tuple[int, int]
                     ) -> tuple[dict[int, np.ndarray], float]:
    """Each place's learned table, with every step the exploration saw happen written over what the model
    predicted. Returns the tables and the share of seen steps the model had right."""
    places = list(s2)
    raw = model_table(model, np.stack([s2[p] for p in places]), shape)
    tables, right = {}, []
    for i, p in enumerate(places):
        t = raw[i].copy()
        rows = seen[seen[:, 0] == p]
        right.append(t[rows[:, 1], rows[:, 2]] == rows[:, 3])
        t[rows[:, 1], rows[:, 2]] = rows[:, 3]
        tables[p] = t
    return tables, float(np.concatenate(right).mean())


def true_door_sides(layout: Layout) -> dict[int, set[tuple[int, int]]]:
    """(cell, move) of every door of each slot's place, from the layout: for scoring only."""
    w = layout.room_shape[1]
    out: dict[int, set[tuple[int, int]]] = {}
    for s in range(layout.n_slots):
        r, c, a = np.nonzero(layout.door_to[s] >= 0)
        out[place_key(layout.slot_cell[s])] = {(int(i * w + j), int(m)) for i, j, m in zip(r, c, a, strict=True)}
    return out


def run_arm(ctx: Context, name: str, net: OptionNet, actions: dict[int, np.ndarray], exits: dict,
            tables: dict, s2: dict, layout: Layout, queries: list[tuple[int, tuple[int, int], int, int]]) -> dict:
    planner = OptionPlanner(net, actions, exits, tables, s2)
    table = world_table(layout)
    w = layout.room_shape[1]
    rows = []
    for s_slot, start, g_slot, goal in queries:
        optimal, graph_cost, _ = graph_search(table, state_id(layout, s_slot, start), state_id(layout, g_slot,
                                                                                                  divmod(goal, w)))
        out = execute(planner, layout, s_slot, start, tuple(layout.slot_cell[s_slot]), g_slot, goal)
        rows.append({**out, "optimal": optimal, "graph_cost": graph_cost})
    ok = [r for r in rows if r["success"]]
    ctx.log(f"[{name}] success {len(ok)}/{len(rows)}")
    return {
        "success_rate": len(ok) / len(rows),
        "path_over_optimal": float(np.mean([r["steps"] / r["optimal"] for r in ok])) if ok else float("nan"),
        "apc_cost": float(np.mean([r["evaluations"] for r in rows if r["found"]]))
        if any(r["found"] for r in rows) else float("nan"),
        "plan_found_rate": float(np.mean([r["found"] for r in rows])),
        "graph_cost": float(np.mean([r["graph_cost"] for r in ok])) if ok else float("nan"),
        "actions_per_room": float(np.mean([len(a) for a in actions.values()])),
        "imagined_steps_offline": planner.offline_steps,
    }


def run(ctx: Context) -> dict:
    p = ctx.params
    rooms = load_rooms(p.rooms or None)
    world = load_world(p.world or None, rooms, builtin="doors.world")
    types = list(world.rooms.values())
    if len({r.shape for r in types}) > 1:
        raise ApclabError(f"{p.world or '<builtin>/doors.world'}: learned-subgoals trains one lower level on rooms "
                          f"of one size; this world's rooms differ in size")
    layout = Layout.from_world(world)
    shape = layout.room_shape
    n_cells = shape[0] * shape[1]
    cfg = replace(ctx.cfg, train=replace(ctx.cfg.train, episodes=p.train_episodes))
    model, _, _ = train_rooms(ctx, "rooms", types, p.tau, p.train_episodes, cfg=cfg, seed=p.seed + 1)

    # Exploration: random walkers from the first free cell of slot 0, knowing that slot's place.
    rng = np.random.default_rng([p.seed, 3])
    start = layout.free_cells(0)[0]
    b = p.explorers
    exits, seen = find_exits(layout, np.zeros(b, dtype=np.int64), np.tile(start, (b, 1)),
                             np.tile(layout.slot_cell[0], (b, 1)), p.explore_steps, rng)
    places = sorted({k[0] for k in exits} | {v[0] for v in exits.values()} | {place_key(layout.slot_cell[0])})
    s2 = place_s2(model, cfg.inference, seen, places, p.tau, n_cells)
    tables, table_accuracy = corrected_tables(model, s2, seen, shape)
    doors = true_door_sides(layout)
    true_exits = sum(len(v) for v in doors.values())
    ctx.log(f"exploration: {len(exits)} of {true_exits} door sides found, {len(places)} places, model table right "
            f"on {table_accuracy:.3f} of the steps seen")

    # The learned set: a2 inferred from segments to each exit seen; the abstract actions are where they lead.
    found = sorted(exits)
    seg = exit_segments(tables, s2, found)
    learner = p.seed + cfg.train.seed  # the option networks' seed follows the training seed (`--seeds N`)
    torch.manual_seed(learner)
    net = OptionNet(n_cells, model.cfg.d, p.a2_dim)
    fit_learned = fit_options(net, seg, p.option_updates, seed=learner)
    a2 = infer_a2(net, seg, steps=p.infer_steps).numpy()
    learned_actions, assign = offered_actions(net, seg, a2, tables, s2, exits)
    # Learning with a2 frozen at each segment's abstract action (eq. 3-4): each then runs from every cell.
    kept = np.flatnonzero(assign >= 0)
    grouped = replace(seg.subset(kept), a2=np.stack([learned_actions[int(seg.place[i])][assign[i]] for i in kept]))
    refit = fit_options(net, grouped, p.option_updates, seed=learner + 1)
    # How the inferred a2 cluster, against the exit each segment went to (k-means, k = the place's exits seen).
    aris = []
    for pl in places:
        here = seg.place == pl
        k = len(np.unique(seg.exit[here]))
        if k >= 2:
            labels = KMeans(k, n_init=10, random_state=p.seed).fit_predict(a2[here])
            aris.append(adjusted_rand_score(seg.exit[here], labels))
    match = [len(learned_actions.get(pl, ())) == len(doors[pl]) for pl in places]

    # The fixed set: the four exits at edge middles, one-hot a2 given, the same network, learned the same way.
    fixed = [(pl, c, m) for pl in places for c, m in fixed_exits(shape)
             if c in room_cells(tables[pl])]  # a middle cell the room walls up offers no exit
    seg_f = exit_segments(tables, s2, fixed, a2=np.eye(N_ACTIONS)[[m for _, _, m in fixed]])
    torch.manual_seed(learner)
    net_f = OptionNet(n_cells, model.cfg.d, N_ACTIONS)
    fit_fixed = fit_options(net_f, seg_f, p.option_updates, seed=learner)
    fixed_actions = {pl: np.eye(N_ACTIONS)[sorted({m for q, _, m in fixed if q == pl})] for pl in places}

    qrng = np.random.default_rng([p.seed, 7])
    queries = []
    w = shape[1]
    while len(queries) < p.queries:
        s_slot, g_slot = (int(x) for x in qrng.choice(layout.n_slots, 2, replace=False))
        fs, fg = layout.free_cells(s_slot), layout.free_cells(g_slot)
        r, c = fs[qrng.integers(len(fs))]
        gr, gc = fg[qrng.integers(len(fg))]
        queries.append((s_slot, (int(r), int(c)), g_slot, int(gr * w + gc)))
    metrics = {
        "fixed": {**run_arm(ctx, "fixed", net_f, fixed_actions, exits, tables, s2, layout, queries),
                  "option_nll": fit_fixed["option_nll"],
                  "option_optimal_share": option_optimal_share(net_f, fixed_actions, tables, s2)},
        "learned": {**run_arm(ctx, "learned", net, learned_actions, exits, tables, s2, layout, queries),
                    "option_nll": fit_learned["option_nll"], "option_nll_grouped": refit["option_nll"],
                    "option_optimal_share": option_optimal_share(net, learned_actions, tables, s2),
                    "segments_in_an_action": float(len(kept) / len(seg)),
                    "a2_ari": float(np.mean(aris)) if aris else float("nan"),
                    "rooms_with_one_action_per_door": float(np.mean(match))},
        "doors_per_room": true_exits / layout.n_slots,
        "door_sides": true_exits,
        "door_sides_found": len(exits),
        "exploration_steps": p.explorers * p.explore_steps,
        "table_accuracy": table_accuracy,
        "segments": len(seg),
        "n_queries": len(queries),
        "world": world.to_text(),
    }
    # The claim: the learned set reaches every room (success 1.0) where the fixed set cannot (below 1.0).
    metrics["bars"] = {"learned_success_rate": metrics["learned"]["success_rate"] == 1.0,
                       "fixed_success_rate_below_1": metrics["fixed"]["success_rate"] < 1.0}
    metrics["meets_bars"] = all(metrics["bars"].values())
    figures = [plot_world(ctx, layout, learned_actions, net, tables, s2), plot_arms(ctx, metrics)]
    return write_results(ctx, NAME, CLAIM, metrics, figures)


def plot_world(ctx: Context, layout: Layout, actions: dict[int, np.ndarray], net: OptionNet, tables: dict,
               s2: dict) -> str:
    """The world, its doors, and the greedy action of each learned abstract action of each room, as arrows."""
    h, w = layout.room_shape
    rows, cols = layout.slot_cell.max(0) + 1
    grid = np.full((rows * (h + 1) + 1, cols * (w + 1) + 1), 0.35)
    for s in range(layout.n_slots):
        i, j = layout.slot_cell[s]
        grid[1 + i * (h + 1):1 + i * (h + 1) + h, 1 + j * (w + 1):1 + j * (w + 1) + w] = ~layout.free[s] * 0.8
    fig, ax = plt.subplots(figsize=(1.2 * cols * (w + 1), 1.2 * rows * (h + 1)))
    ax.imshow(grid, cmap="Greys", vmin=0, vmax=1)
    colours = plt.get_cmap("tab10")
    arrow = {0: (0, -0.3), 1: (0, 0.3), 2: (-0.3, 0), 3: (0.3, 0)}
    for s in range(layout.n_slots):
        i, j = layout.slot_cell[s]
        pl = place_key(layout.slot_cell[s])
        oy, ox = 1 + i * (h + 1), 1 + j * (w + 1)
        for r, c, m in zip(*np.nonzero(layout.door_to[s] >= 0), strict=True):
            dx, dy = arrow[int(m)]
            ax.plot(ox + c + 1.7 * dx, oy + r + 1.7 * dy, "s", color="gold", markersize=7)
        acts = actions.get(pl, np.zeros((0, net.m)))
        cells = np.arange(h * w)
        free = layout.free[s].reshape(-1)
        for k, a2 in enumerate(acts):
            moves = net.act(cells, np.repeat(s2[pl][None], len(cells), 0), np.repeat(a2[None], len(cells), 0))
            off = (k - (len(acts) - 1) / 2) * 0.12
            for cell in cells[free]:
                dx, dy = arrow[int(moves[cell])]
                ax.arrow(ox + cell % w + off, oy + cell // w + off, dx, dy, head_width=0.12, color=colours(k),
                         length_includes_head=True)
    ax.set_axis_off()
    ax.set_title("learned abstract actions: each colour one a2's policy; gold: doors")
    path = ctx.out / "subgoal_policies.png"
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return path.name


def plot_arms(ctx: Context, m: dict) -> str:
    keys = [("success_rate", "planning success"), ("path_over_optimal", "path / optimal"),
            ("apc_cost", "model evaluations per query")]
    fig, axes = plt.subplots(1, 3, figsize=(10, 3))
    for ax, (k, label) in zip(axes, keys, strict=True):
        ax.bar(["fixed (edge middles)", "learned a2"], [m["fixed"][k], m["learned"][k]],
               color=["tab:grey", "tab:blue"])
        ax.set_title(label)
    fig.tight_layout()
    path = ctx.out / "subgoal_arms.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path.name
