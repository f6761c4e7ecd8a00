"""`three-level` (beyond the paper: the 3-level APC its Fig. 7 draws but does not build).

One level up from rooms, a floor is a world of places joined by doors, and an abstract step (an exit taken by
the lower levels) moves from place to place (`apclab.envs.building`). The third level is APC again, one level
higher: `s3` generates, through the hypernetwork, the floor's f2 (the next place of each place and exit), and
is inferred from f2's prediction errors over a walk of abstract steps (eq. 1-2), as s2 is from the first level's.
The experiment trains it on random abstract walks in a few floor types and shows:

- `s3` clusters by floor (ARI) and identifies it (5-NN accuracy) against the exact ceiling (the posterior over
  floors given the walk);
- on a floor never trained on, the f2 generated from its inferred `s3` against the f2 of the nearest known floor;
- planning across the floors of a building: at the third level (a search over floors through the stairs map,
  then, on each floor of the route, a search over its places with the f2 its `s3` generates) against the second
  (one search over every (floor, place) with the same f2 tables and stairs). Both count one model evaluation per
  (state, action) whose successor they ask for, and both run closed loop: a step that goes elsewhere than f2
  said is written into the agent's copy of f2 and the agent plans again from where it is (each plan counted).
"""

from __future__ import annotations

import time
from collections import deque
from dataclasses import dataclass, replace

import matplotlib.pyplot as plt
import numpy as np

from apclab.analysis import cluster_scores, pca_2d
from apclab.collect import floors as floor_walks
from apclab.config import ConfigError
from apclab.envs.building import Building, distinct_floors, floor_posterior, floor_table
from apclab.evaluation import evaluate, infer_dataset, prediction_scores, reference_s2
from apclab.experiments.common import TEST_SEED, VALIDATION_SEED, Context, write_results
from apclab.models.abstract import model_table
from apclab.training import train

NAME = "three-level"
CLAIM = ("Beyond the paper (Fig. 7 draws a 3-level APC): s3 inferred from the prediction errors of f2 over a walk "
         "of abstract steps identifies the floor, generates its f2, and planning across floors at the third "
         "level costs fewer model evaluations than at the second.")


@dataclass(frozen=True)
class Params:
    rows: int = 3  # places per floor: rows x cols
    cols: int = 3
    floor_types: int = 5
    extra_doors: float = 0.2  # share of the non-tree neighbour pairs a door joins
    tau: int = 30  # abstract steps per walk (training, evaluation, and the walk that infers a floor's s3): the
    # exact ceiling on validation walks of 5 floors is 0.85 at 15 steps, 0.91 at 20, 0.95 at 30 (extra 0.2);
    # validation ARI 0.75 at 20 (96,000 walks), 0.88 at 30 (64,000 walks)
    train_episodes: int = 64_000
    window: str = "current"  # the third level's inference window: each step descends the newest abstract step's
    # error (chosen on validation walks at tau 20: ARI 0.75 against 0.60 with "seen", at a tenth of the cost)
    final_steps: int = 100  # inference run on over the whole walk after its last step, for every s3 scored or
    # planned with (as clusters' s2; chosen there on validation walks, kept here after checking ours)
    eval_episodes: int = 500
    by_floors: str = "2,4,8,16"
    queries: int = 30  # per building
    seed: int = 0

    def __post_init__(self):  # checked when `--set exp.window=...` is applied, before anything is written
        if self.window not in ("current", "seen"):
            raise ConfigError(f"--set exp.window: must be one of current, seen, got {self.window!r}")


def params_for(preset: str) -> Params:
    if preset == "debug":
        return Params(train_episodes=3_200, eval_episodes=100, by_floors="2,4", queries=6)
    return Params()


def bfs(start, goal, successors) -> tuple[list | None, int]:
    """Breadth-first search with duplicate detection: (path of states or None, evaluations: one per successor
    asked for), stopping when the goal is generated."""
    if start == goal:
        return [start], 0
    parent = {start: None}
    todo = deque([start])
    evals = 0
    while todo:
        x = todo.popleft()
        for y in successors(x):
            evals += 1
            if y in parent:
                continue
            parent[y] = x
            if y == goal:
                path = [y]
                while parent[path[-1]] is not None:
                    path.append(parent[path[-1]])
                return path[::-1], evals
            todo.append(y)
    return None, evals


def plan_level2(f2: np.ndarray, b: Building, start: tuple[int, int], goal: tuple[int, int]):
    """One search over (floor, place) with each floor's f2 (F, P, 4) and the stairs."""
    return bfs(start, goal, lambda state: [b.step(f2, *state, a) for a in range(6)])


def plan_level3(f2: np.ndarray, b: Building, start: tuple[int, int], goal: tuple[int, int]):
    """A search over floors by the stairs map (two evaluations per floor: up and down), then on each floor of
    the route a search over its places with its f2, from where the agent enters to the stair it leaves by."""
    def floor_succ(k):
        return [k + 1 if k + 1 < len(b.floors) else k, k - 1 if k > 0 else k]

    floors, evals = bfs(start[0], goal[0], floor_succ)
    if floors is None:
        return None, evals
    path, place = [], start[1]
    for i, k in enumerate(floors):
        if i + 1 < len(floors):
            nxt = floors[i + 1]
            target = b.stairs[min(k, nxt)]
        else:
            target = goal[1]
        leg, e = bfs(place, target, lambda p, k=k: [int(f2[k, p, a]) for a in range(4)])
        evals += e
        if leg is None:
            return None, evals
        path += [(k, q) for q in leg]
        place = target
    return path, evals


def grid_neighbours(rows: int, cols: int) -> np.ndarray:
    """(P, 4) the place next to each place in each direction on the floor's grid (itself at the edge)."""
    r, c = np.divmod(np.arange(rows * cols), cols)
    out = np.empty((rows * cols, 4), dtype=np.int64)
    for a, (dr, dc) in enumerate(((-1, 0), (1, 0), (0, -1), (0, 1))):
        rr, cc = r + dr, c + dc
        inside = (rr >= 0) & (rr < rows) & (cc >= 0) & (cc < cols)
        out[:, a] = np.where(inside, rr * cols + cc, r * cols + c)
    return out


def execute(plan, f2: np.ndarray, seen: np.ndarray, b: Building, tables: np.ndarray, start: tuple[int, int],
            goal: tuple[int, int], neighbours: np.ndarray, replans: int = 30) -> tuple[bool, int, int]:
    """Plan with `plan(f2, b, state, goal)` and step through the true building; a step that goes elsewhere than
    f2 said is written into the agent's copy of f2 (what it saw overrides what the model predicted) and the agent
    plans again from where it is. Where f2 leaves the goal unreachable, the agent plans once more with every
    exit nobody took yet (`seen` (F, P, 4) False) taken as a door to the neighbouring place, and finds out by
    going.
    Returns (reached, model evaluations of every plan, abstract steps taken)."""
    f2, seen = f2.copy(), seen.copy()
    truth = tables[list(b.floors)]
    state, evals, steps = start, 0, 0
    for _ in range(replans + 1):
        path, e = plan(f2, b, state, goal)
        evals += e
        belief = f2
        if path is None:  # optimism about what nobody tried: every such exit taken as a door to its neighbour
            belief = np.where(seen, f2, neighbours[None])
            path, e = plan(belief, b, state, goal)
            evals += e
            if path is None:
                return False, evals, steps
        path = _dedupe(path)
        for y in path[1:]:
            a = next(a for a in range(6) if b.step(belief, *state, a) == y)
            actual = b.step(truth, *state, a)
            steps += 1
            if a < 4:
                f2[state[0], state[1], a] = actual[1]
                seen[state[0], state[1], a] = True
            if actual != y:
                state = actual
                break
            state = y
        else:
            return state == goal, evals, steps
    return False, evals, steps


def run(ctx: Context) -> dict:
    p = ctx.params
    floors = distinct_floors(p.rows, p.cols, p.floor_types + 1, p.seed, p.extra_doors)
    known, unseen = floors[:p.floor_types], floors[p.floor_types]
    tables = np.stack([floor_table(f) for f in floors])  # (F + 1, P, 4) true next places
    places = p.rows * p.cols
    cfg = replace(ctx.cfg, train=replace(ctx.cfg.train, episodes=p.train_episodes),
                  inference=replace(ctx.cfg.inference, window=p.window))
    train_ds = floor_walks(known, p.train_episodes, p.tau, seed=p.seed + 1)
    ctx.log(f"training the third level on {p.train_episodes} walks of {p.tau} abstract steps in "
            f"{p.floor_types} floors of {places} places")
    t0 = time.perf_counter()
    model = train(train_ds, cfg, ctx.out / "runs" / "floors", resume=(ctx.out / "runs" / "floors" / "checkpoints")
                  .is_dir(), progress=ctx.progress).model
    ctx.timings["train_floors_seconds"] = time.perf_counter() - t0

    cfg = replace(cfg, inference=replace(cfg.inference, final_steps=p.final_steps))  # for the s3 scored
    ref = reference_s2(model, cfg, train_ds)
    scores = {}
    for tag, seed in (("val_", VALIDATION_SEED), ("", TEST_SEED)):
        ds = floor_walks(known, p.eval_episodes, p.tau, seed=seed)
        m = evaluate(model, cfg, train_ds, ds, ref_s2=ref)
        post = floor_posterior(tables[:p.floor_types], ds.extra["slots"], ds.actions)
        clear = post.max(1) == 1.0  # walks only one floor explains: any floor the posterior can tell
        s3 = infer_dataset(model, ds, cfg)
        scores[f"{tag}s3_ari_unambiguous"] = cluster_scores(s3[clear], ds.labels[clear], seed=p.seed)["ari"]
        scores[f"{tag}unambiguous_share"] = float(clear.mean())
        scores.update({f"{tag}s3_accuracy": m["room_accuracy"], f"{tag}s3_ari": m["ari"],
                       f"{tag}s3_ceiling": float(post.max(1).mean()),
                       f"{tag}next_place_accuracy": m["next_state_accuracy"],
                       f"{tag}future_next_place_accuracy": m.get("future_next_state_accuracy", float("nan")),
                       f"{tag}copy_next_place_accuracy": m.get("copy_next_state_accuracy", float("nan")),
                       f"{tag}walks_in_training_share": m.get("test_walks_in_training_share", float("nan"))})
        if not tag:
            test_ds, test_s3 = ds, s3
    scores["s3_accuracy_ratio"] = scores["s3_accuracy"] / scores["s3_ceiling"]

    # A floor never trained on: the f2 its own inferred s3 generates, against the nearest known floor's.
    new_ds = floor_walks([unseen], p.eval_episodes // p.floor_types, p.tau, seed=TEST_SEED, names=["unseen"])
    new_s3 = infer_dataset(model, new_ds, cfg)
    centres = np.stack([ref[train_ds.labels[:len(ref)] == k].mean(0) for k in range(p.floor_types)])
    nearest = ((new_s3[:, None] - centres[None]) ** 2).sum(-1).argmin(1)
    own = prediction_scores(model, new_ds, new_s3)
    near = prediction_scores(model, new_ds, centres[nearest])
    spread = np.sqrt(((test_s3 - centres[test_ds.labels]) ** 2).sum(-1)).mean()
    scores.update({"unseen_floor_next_place_accuracy": own["next_state_accuracy"],
                   "unseen_floor_future_next_place_accuracy": own.get("future_next_state_accuracy", float("nan")),
                   "unseen_floor_nearest_known_accuracy": near["next_state_accuracy"],
                   "unseen_floor_nearest_known_future_accuracy": near.get("future_next_state_accuracy",
                                                                         float("nan")),
                   "unseen_floor_distance_over_spread": float(
                       np.sqrt(((new_s3 - centres[nearest]) ** 2).sum(-1)).mean() / spread)})

    # Buildings: each floor's s3 from one walk of tau abstract steps on it, f2 as the table it generates.
    rng = np.random.default_rng([p.seed, 11])
    neighbours = grid_neighbours(p.rows, p.cols)
    rows = []
    for n_floors in (int(x) for x in p.by_floors.split(",")):
        b = Building.random(n_floors, p.floor_types, places, rng)
        # Each floor's s3 from one walk of tau abstract steps on it; f2 is the table s3 generates, with the steps
        # the walk saw written over it (what the agent saw overrides what the model predicted).
        walks = floor_walks([known[k] for k in b.floors], n_floors, p.tau, seed=int(rng.integers(2**31)))
        gen = model_table(model, infer_dataset(model, walks, cfg), (p.rows, p.cols))  # (F, P, 4), walk order
        f2 = np.empty_like(gen)
        f2[walks.labels] = gen  # walk j was on floor labels[j]
        predicted = f2.copy()
        seen = np.zeros(f2.shape, dtype=bool)
        seen_slots, seen_actions = walks.extra["slots"], walks.actions
        for j, k in enumerate(walks.labels):
            f2[k, seen_slots[j, :-1], seen_actions[j]] = seen_slots[j, 1:]
            seen[k, seen_slots[j, :-1], seen_actions[j]] = True
        row = {"floors": n_floors, "queries": p.queries}
        c2, c3, ok2, ok3, steps = [], [], [], [], []
        for _ in range(p.queries):
            start = (int(rng.integers(n_floors)), int(rng.integers(places)))
            goal = (int(rng.integers(n_floors)), int(rng.integers(places)))
            true_path, _ = plan_level2(tables[list(b.floors)], b, start, goal)
            reached2, e2, _ = execute(plan_level2, f2, seen, b, tables, start, goal, neighbours)
            reached3, e3, n3 = execute(plan_level3, f2, seen, b, tables, start, goal, neighbours)
            c2.append(e2)
            c3.append(e3)
            ok2.append(reached2)
            ok3.append(reached3)
            if reached3 and len(true_path) > 1:
                steps.append(n3 / (len(true_path) - 1))
        row.update({"level2_cost": float(np.mean(c2)), "level3_cost": float(np.mean(c3)),
                    "level3_saving": float(np.mean(c2) / np.mean(c3)), "level2_success": float(np.mean(ok2)),
                    "level3_success": float(np.mean(ok3)),
                    "level3_path_over_optimal": float(np.mean(steps)) if steps else float("nan"),
                    "f2_generated_accuracy": float((predicted == tables[list(b.floors)]).mean()),
                    "f2_table_accuracy": float((f2 == tables[list(b.floors)]).mean())})
        ctx.log(f"{n_floors} floors: level 3 {row['level3_cost']:.0f} vs level 2 {row['level2_cost']:.0f} "
                f"evaluations, success {row['level3_success']:.2f}")
        rows.append(row)
    metrics = {**scores, "by_floors": rows, "floors": [f.to_text() for f in floors],
               "level3_cheaper_at_largest": rows[-1]["level3_cost"] < rows[-1]["level2_cost"]}
    # each bar, held or not (as every experiment's `bars`): s3's ARI >= 0.8, the third level cheaper at the
    # largest building, every plan across floors reaching its goal
    metrics["bars"] = {"s3_ari": bool(metrics["s3_ari"] >= 0.8),
                       "level3_cheaper_at_largest": bool(metrics["level3_cheaper_at_largest"]),
                       "level3_success": all(r["level3_success"] == 1.0 for r in rows)}
    metrics["meets_bars"] = all(metrics["bars"].values())
    figures = [plot_s3(ctx, ref, train_ds.labels[:len(ref)], new_s3), plot_costs(ctx, rows)]
    return write_results(ctx, NAME, CLAIM, metrics, figures)


def _dedupe(path):
    """A level-3 path repeats the state where one floor's leg ends and the next begins."""
    out = [path[0]]
    for s in path[1:]:
        if s != out[-1]:
            out.append(s)
    return out


def plot_s3(ctx: Context, ref: np.ndarray, labels: np.ndarray, new: np.ndarray) -> str:
    xy, pca = pca_2d(ref)
    new_xy = pca.transform(new)
    fig, ax = plt.subplots(figsize=(5, 4))
    for k in np.unique(labels):
        ax.scatter(*xy[labels == k].T, s=6, alpha=0.5, label=f"floor {k}")
    ax.scatter(*new_xy.T, s=10, c="black", marker="x", label="unseen floor")
    ax.legend(fontsize=7, markerscale=2)
    ax.set_title("s3 after a walk of abstract steps (PCA)")
    path = ctx.out / "s3_clusters.png"
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return path.name


def plot_costs(ctx: Context, rows: list[dict]) -> str:
    fig, ax = plt.subplots(figsize=(5, 3.5))
    x = [r["floors"] for r in rows]
    ax.plot(x, [r["level2_cost"] for r in rows], "o-", label="second level: (floor, place) search")
    ax.plot(x, [r["level3_cost"] for r in rows], "o-", label="third level: floors, then places")
    ax.set_xlabel("floors")
    ax.set_ylabel("model evaluations per query")
    ax.set_xscale("log", base=2)
    ax.legend(fontsize=8)
    path = ctx.out / "three_level_cost.png"
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)
    return path.name
