"""The `apclab` command. Thin: parses arguments, calls library functions, prints.

Every bad input ends with one line `apclab: error: ...` on stderr and exit status 2.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

from apclab.errors import ApclabError
from apclab.fileio import strict_json

MAX_ROOM_SIDE = 255
DEFAULT_PRESET = "small"  # of every command that takes --preset (train, experiment, reproduce, demo)

EPILOG_TRAIN = ("Config keys (--set section.key=value). The defaults shown are the paper's values; a preset "
                "changes some of them (docs/config.md), `small`: {small}.\n")


def _config(args: argparse.Namespace, kind: str = "episodes"):
    """The config of a command: a preset or a TOML file, then `--set`, then `--seed`. A key given in the file or
    by --set that the model of `kind` never reads is refused by name (config.NOT_READ_BY)."""
    from dataclasses import replace

    from apclab.config import (
        check_applies,
        check_seed,
        from_dict,
        given_keys,
        preset,
        read_toml,
        set_table,
    )

    if args.config and args.preset:
        raise ApclabError("--preset and --config: give one, not both")
    if args.config:
        table = read_toml(args.config)
        cfg = from_dict(table, preset("paper"), source=str(args.config))
        check_applies(given_keys(table), kind, str(args.config))
    else:
        cfg = preset(args.preset or DEFAULT_PRESET)
    table = set_table(args.set or [])
    cfg = from_dict(table, cfg, source="--set")
    check_applies(given_keys(table), kind, "--set")
    if args.seed is not None:
        check_seed("--seed", args.seed)
        cfg = replace(cfg, train=replace(cfg.train, seed=args.seed))
    return cfg


class _Parser(argparse.ArgumentParser):
    """argparse's usage errors as one line, like every other bad input (argparse prints usage + error)."""

    def error(self, message: str):
        sys.stderr.write(f"apclab: error: {message} (see {self.prog} --help)\n")
        sys.exit(2)


def _check_writable(flag: str, p: Path, directory: Path) -> None:
    """Create and drop an unnamed file in `directory`: the only sure test (root passes every access() check)."""
    try:
        with tempfile.TemporaryFile(dir=directory):
            pass
    except OSError as e:
        raise ApclabError(f"{flag} {p}: directory {directory} is not writable ({e.strerror})") from None


def _writable_target(path: str) -> Path:
    p = Path(path)
    if (p.exists() and p.is_dir()) or path.endswith(("/", os.sep)):
        raise ApclabError(f"--out {path}: is a directory, expected a file path")
    if not p.parent.exists():
        raise ApclabError(f"--out {p}: directory {p.parent} does not exist")
    _check_writable("--out", p, p.parent)
    return p


def _output_dir(path: str, make_parents: bool = False) -> Path:
    """An output directory that exists or can be made (its parent must exist unless `make_parents`)."""
    p = Path(path)
    if p.exists() and not p.is_dir():
        raise ApclabError(f"--out {p}: exists and is not a directory")
    base = p
    while not base.exists():
        if not make_parents and base == p.parent:
            raise ApclabError(f"--out {p}: directory {p.parent} does not exist")
        base = base.parent
    if not base.is_dir():
        raise ApclabError(f"--out {p}: {base} is not a directory")
    _check_writable("--out", p, base)
    return p


def _missing_dirs(p: Path) -> list[Path]:
    """`p` and those of its parents that do not exist yet, deepest first: what writing into `p` creates."""
    missing = []
    while not p.exists():
        missing.append(p)
        p = p.parent
    return missing


def _remove_empty(dirs: list[Path]) -> None:
    """After a refusal: remove the directories a command created, if it wrote nothing into them."""
    for d in dirs:
        if d.is_dir() and not any(d.iterdir()):
            d.rmdir()


def _check_counts(args: argparse.Namespace) -> None:
    """collect's counts, by flag (the library checks them again by argument name)."""
    from apclab.config import check_seed

    for flag, value in (("--episodes", args.episodes), ("--length", args.length), ("--workers", args.workers)):
        if value < 1:
            raise ApclabError(f"{flag}: must be >= 1, got {value}")
    check_seed("--seed", args.seed)


def cmd_collect(args: argparse.Namespace) -> int:
    from apclab import collect, data
    from apclab.envs.layouts import load_rooms, load_world, select_rooms

    _check_counts(args)
    _refuse_to_replace(Path(args.out), args.force)
    if args.turn_degrees is not None:
        from apclab.envs.egocentric import check_turn

        if not args.home:
            raise ApclabError("--turn-degrees: the turn step of the egocentric home; give it with --home")
        check_turn(args.turn_degrees, "--turn-degrees")
    if args.home:  # the egocentric 3D home: a chunked frames dataset (vision/cli.py)
        from apclab.vision.cli import collect_home_cmd

        return collect_home_cmd(args, _bar)
    from apclab.envs.gym_adapter import is_miniworld

    if args.gym_env and any(is_miniworld(e) for e in args.gym_env):  # image contexts: frames too
        from apclab.vision.cli import collect_gym_frames_cmd

        return collect_gym_frames_cmd(args, _bar)
    out = _writable_target(args.out)
    sources = [bool(args.world), bool(args.gym_env), args.random_rooms is not None]
    if sum(sources) > 1 or (args.random_rooms is not None and (args.rooms or args.room)):
        raise ApclabError("collect: give one of --rooms/--room, --world, --gym-env, --random-rooms")
    if "patch" in args.obs and (args.patch < 1 or args.patch % 2 == 0):
        raise ApclabError(f"--patch: must be odd and >= 1, got {args.patch}")
    w = args.workers
    t0 = time.perf_counter()
    if args.gym_env:
        ds = collect.in_parts(collect.gym, {"env_ids": args.gym_env, "length": args.length, "seed": args.seed,
                                            "encoding": args.gym_encoding},
                              args.episodes, w, parts=4 * w, progress=_bar("episodes"))
    elif args.world:
        rooms = load_rooms(args.rooms)
        ds = collect.in_parts(collect.world, {"world": load_world(args.world, rooms), "length": args.length,
                                              "seed": args.seed, "obs": args.obs, "patch": args.patch},
                              args.episodes, w)
    elif args.random_rooms is not None:
        rooms = list(_random_rooms(args.random_rooms, args.room_side, args.room_seed, args.wall_share,
                                   ("--random-rooms", "--room-side", "--room-seed")).values())
        ds = collect.in_parts(collect.rooms, {"rooms": rooms, "length": args.length, "seed": args.seed,
                                              "obs": args.obs, "patch": args.patch}, args.episodes, w)
    else:
        from apclab.envs.layouts import INFERENCE_ROOMS

        source = args.rooms or "<builtin rooms>"
        names = args.room or (None if args.rooms else list(INFERENCE_ROOMS))
        rooms = select_rooms(load_rooms(args.rooms), names, source)
        sizes = {r.shape for r in rooms}
        if len(sizes) > 1:
            listing = ", ".join(f"[{r.name}] {r.shape[0]}x{r.shape[1]}" for r in rooms)
            raise ApclabError(f"{source}: rooms collected together must have one size, got {listing}; "
                              f"choose rooms of one size with --room")
        ds = collect.in_parts(collect.rooms, {"rooms": rooms, "length": args.length, "seed": args.seed,
                                              "obs": args.obs, "patch": args.patch}, args.episodes, w)
    data.save(ds, out)
    dt = time.perf_counter() - t0
    names = ", ".join(ds.label_names[:8]) + (", ..." if len(ds.label_names) > 8 else "")
    print(f"wrote {out}: {ds.n_episodes} episodes x {ds.tau} steps, {len(ds.label_names)} contexts "
          f"({names}), obs {ds.obs_dim} values, {dt:.1f}s")
    return 0


def _random_rooms(n: int, side: int, seed: int, wall_share: float, flags: tuple[str, str, str]):
    """Random rooms from the flags of collect (--random-rooms, --room-side, --room-seed) or rooms (--random,
    --side, --seed), each checked by its flag."""
    from apclab.config import check_seed
    from apclab.envs.layouts import LayoutError, random_rooms

    count, side_flag, seed_flag = flags
    if n < 1:
        raise ApclabError(f"{count}: must be >= 1, got {n}")
    if side < 3 or side % 2 == 0:
        raise ApclabError(f"{side_flag}: must be odd and >= 3 (doors sit at the edge middles), got {side}")
    if side > MAX_ROOM_SIDE:  # a position is one-hot over side^2 cells, a basis matrix (side^2)^2 numbers
        raise ApclabError(f"{side_flag}: must be <= {MAX_ROOM_SIDE} (a room of side s has s^2 cells, each a value of "
                          f"every observation), got {side}")
    check_seed(seed_flag, seed)
    if not 0 <= wall_share < 1:
        raise ApclabError(f"--wall-share: must be in [0, 1), got {wall_share}")
    try:
        return random_rooms(side, n, seed, wall_share)
    except LayoutError as e:
        raise ApclabError(f"{count} {n}: {e}") from None


def cmd_rooms(args: argparse.Namespace) -> int:
    from apclab.envs.layouts import rooms_to_text
    from apclab.fileio import atomic_write_text

    if Path(args.out).exists() and not args.force:
        raise ApclabError(f"--out {args.out}: already exists; pass --force to replace it")
    out = _writable_target(args.out)
    rooms = _random_rooms(args.random, args.side, args.seed, args.wall_share, ("--random", "--side", "--seed"))
    atomic_write_text(out, f"; {args.random} random rooms: side {args.side}, wall share {args.wall_share}, seed "
                      f"{args.seed} (apclab rooms --random)\n\n" + rooms_to_text(rooms))
    print(f"wrote {out}: {len(rooms)} rooms of {args.side}x{args.side} ({next(iter(rooms))} ...)")
    return 0


def _refuse_to_replace(out: Path, force: bool) -> None:
    """A dataset is an input of the runs trained on it (their run.json holds its sha256): collect replaces one only
    when told to."""
    from apclab.vision.frames import is_frames_dataset

    if force or not (out.is_file() or is_frames_dataset(out)):
        return
    raise ApclabError(f"--out {out}: a dataset is already there; runs trained on it would no longer match their "
                      f"data (evaluate checks its sha256); pass --force to replace it, or choose another path")


def _bar(unit: str, scale: int = 1, leave: bool = True):
    """A tqdm progress callback; with `scale` (episodes per update) it counts and rates episodes; `leave=False`
    clears the bar when done (reproduce: one bar per experiment under the bar over experiments)."""
    from tqdm import tqdm

    state: dict = {}

    def close() -> None:
        if "bar" in state:
            state["bar"].close()

    def update(done: int, total: int, values: dict | None = None) -> None:
        if "bar" not in state or state["bar"].total != total:
            state["bar"] = tqdm(total=total, unit=unit, initial=done - 1 if done else 0, dynamic_ncols=True,
                                file=sys.stderr, unit_scale=scale if scale > 1 else False, leave=leave)
        bar = state["bar"]
        bar.update(done - bar.n)
        if values:
            bar.set_postfix({k: f"{v:.4g}" for k, v in values.items()}, refresh=False)
        if done >= total:
            bar.close()

    update.close = close  # type: ignore[attr-defined]
    return update


def cmd_train(args: argparse.Namespace) -> int:
    from apclab import data, distributed
    from apclab.fileio import sha256_file
    from apclab.runloop import resume_point
    from apclab.training import train
    from apclab.vision.frames import is_frames_dataset

    if is_frames_dataset(args.data):  # the image model (vision/cli.py)
        from apclab.vision.cli import train_frames_cmd

        return train_frames_cmd(args, _config(args, "frames"), _output_dir(args.out), _bar)
    cfg = _config(args, "episodes")
    under_torchrun = distributed.under_torchrun()
    if under_torchrun and args.nproc is not None and args.nproc != distributed.local_world_size():
        raise ApclabError(f"--nproc {args.nproc}: this process was started by torchrun with "
                          f"{distributed.local_world_size()} processes per node; leave --nproc out under torchrun")
    nproc = distributed.world_size() if under_torchrun else (1 if args.nproc is None else args.nproc)
    distributed.check_processes(nproc, cfg.train.batch_size)
    distributed.check_device(args.device, distributed.local_world_size() if under_torchrun else nproc)
    ds = data.load(args.data)
    out = _output_dir(args.out)
    data_hash = sha256_file(args.data)
    if nproc > 1 and not under_torchrun:  # refuse here what every rank would refuse, then start the ranks
        resume_point(out, cfg, args.resume, data_hash)
        return distributed.launch(nproc, args.argv)
    b = cfg.train.batch_size
    bar = _bar("episodes", scale=b)

    def progress(step: int, total: int, values: dict) -> None:
        bar(step, total, values)

    ranks = distributed.init(args.device) if under_torchrun else None
    try:
        result = train(ds, cfg, out, data_hash=data_hash, data_path=str(Path(args.data).resolve()),
                       resume=args.resume, progress=progress, device=args.device)
    finally:
        bar.close()  # an error then starts on a line of its own
        distributed.shutdown()
    if result.extra.get("already_complete"):
        print(f"{out}: the run is already complete (update {result.step} of {cfg.train.updates}); nothing was "
              f"changed")
        return 0
    if ranks is None or ranks.main:
        on = "" if ranks is None else f" on {ranks.world_size} processes"
        print(f"trained {result.step} updates ({result.step * b} episodes) into {out}{on} in {result.seconds:.1f}s; "
              f"loss per transition {result.first_loss:.4f} -> {result.final_loss:.4f}")
    return 0


def cmd_evaluate(args: argparse.Namespace) -> int:
    from apclab.vision.training import is_vision_run

    if is_vision_run(args.run):  # the image model (vision/cli.py)
        from apclab.vision.cli import evaluate_frames

        if args.val_data is not None:
            raise ApclabError(f"--val-data {args.val_data}: for runs of the gridworld model; a run of the image "
                              f"model is evaluated on one frames dataset at a time")

        _print_metrics(evaluate_frames(args), args.json, 36)
        return 0
    from apclab import data
    from apclab.evaluation import evaluate, evaluate_held_out
    from apclab.fileio import sha256_file
    from apclab.runloop import training_dataset
    from apclab.training import load_run

    model, cfg, state = load_run(args.run)

    def walks(path: str):
        ds = data.load(path)
        if ds.obs_dim != model.obs_dim or ds.n_actions > model.n_actions:
            raise ApclabError(f"{path}: episodes of {ds.obs_dim} values per observation and {ds.n_actions} "
                              f"actions; the run {args.run} was trained on {model.obs_dim} and {model.n_actions}")
        return ds

    ds = walks(args.data)
    val = None
    if args.val_data is not None:
        val = walks(args.val_data)
        if sha256_file(Path(args.val_data)) == sha256_file(Path(args.data)):
            raise ApclabError(f"--val-data {args.val_data}: the same walks as --data {args.data}; collect the "
                              f"validation walks with another --seed")
    train_path = training_dataset(args.run, state, Path.is_file, sha256_file)
    train_ds = data.load(train_path)
    bar = _bar("episodes", leave=False) if sys.stderr.isatty() else None  # on a terminal; logs stay clean
    try:
        if val is None:
            metrics = evaluate(model, cfg, train_ds, ds, progress=bar)
        else:
            metrics, on_val = evaluate_held_out(model, cfg, train_ds, val, ds, progress=bar)
            metrics |= {f"val_{k}": v for k, v in on_val.items()}
    finally:
        if bar is not None:
            bar.close()
    _print_metrics(metrics, args.json, 32)
    return 0


def _print_metrics(metrics: dict, as_json: bool, width: int) -> None:
    if as_json:
        print(strict_json(metrics))
    else:
        for k, v in metrics.items():
            print(f"{k:{width}s} {v:.4f}" if isinstance(v, float) else f"{k:{width}s} {v}")


def cmd_experiment(args: argparse.Namespace) -> int:
    from apclab import experiments
    from apclab.config import check_applies, from_dict, given_keys, parse_value, preset, set_table

    if args.list or not args.name:
        for name, what in experiments.EXPERIMENTS.items():
            print(f"{name:24s} {what}")
        return 0
    if not args.out:
        raise ApclabError("experiment: --out DIR is required")
    out = _output_dir(args.out, make_parents=True)
    sets = args.set or []
    exp = [s for s in sets if s.startswith("exp.")]
    table = set_table([s for s in sets if not s.startswith("exp.")])
    cfg = from_dict(table, preset(args.preset), source="--set")
    check_applies(given_keys(table), experiments.model_kind(args.name), "--set")
    overrides = {}
    for item in exp:
        key, sep, raw = item[4:].partition("=")
        if not sep:
            raise ApclabError(f"--set {item!r}: expected exp.key=value")
        overrides[key.strip()] = parse_value(raw)
    for flag in ("rooms", "world"):  # --rooms/--world: shortcuts for exp.rooms / exp.world
        if getattr(args, flag):
            overrides[flag] = getattr(args, flag)
    t0 = time.perf_counter()
    made, bar = _missing_dirs(out), _bar("upd")
    try:
        if args.seeds < 1:
            raise ApclabError(f"--seeds: must be >= 1, got {args.seeds}")
        metrics = experiments.run_experiment(args.name, out, cfg, args.preset, overrides, progress=bar,
                                             log=lambda s: print(s, file=sys.stderr), seeds=args.seeds)
    except ApclabError:  # an experiment's own checks refused its parameters: leave no empty directory behind
        _remove_empty(made)
        raise
    finally:
        bar.close()
    print(strict_json({k: v for k, v in metrics.items() if not isinstance(v, list)}, indent=1))
    print(f"wrote {args.out}/metrics.json, summary.md and figures in {time.perf_counter() - t0:.0f}s")
    return 0


def cmd_demo(args: argparse.Namespace) -> int:
    from apclab.demo import run_demo

    out = _output_dir(args.out, make_parents=True)
    bar = _bar("upd")
    try:
        metrics = run_demo(out, progress=bar, log=print, preset_name=args.preset)
    finally:
        bar.close()
    print(strict_json(metrics, indent=1))
    return 0


def cmd_reproduce(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from apclab import reproduce

    names = reproduce.select(args.only)
    reproduce.check_counts(args.jobs, args.seeds)  # before a progress bar is drawn, as check_out below
    out = _output_dir(args.out, make_parents=True)
    reproduce.check_out(out, names)  # refused before a progress bar is drawn: the error stays one line
    made = _missing_dirs(out)
    outer = tqdm(total=len(names), unit="exp", desc="reproduce", dynamic_ncols=True, file=sys.stderr)
    state: dict = {}

    def progress_for(name: str):
        outer.set_description(name)
        state["bar"] = _bar("upd", leave=False)
        return state["bar"]

    def done(o) -> None:
        if "bar" in state:
            state.pop("bar").close()
        outer.update(1)
        took = f"{o.seconds:.1f}s" if o.seconds is not None else "-"
        tqdm.write(f"{o.name}: {o.status} ({took}){' - ' + o.error if o.error else ''}", file=sys.stderr)

    try:
        result = reproduce.reproduce(out, args.preset, args.only, progress_for=progress_for, done=done,
                                     log=lambda s: tqdm.write(s, file=sys.stderr), jobs=args.jobs,
                                     seeds=args.seeds)
    except ApclabError:  # refused before anything ran: leave no empty directory behind
        _remove_empty(made)
        raise
    finally:
        if "bar" in state:
            state.pop("bar").close()
        outer.close()
    counts = {s: sum(o.status == s for o in result.outcomes) for s in ("ok", "skipped", "failed", "not run")}
    print(f"wrote {result.report} in {result.seconds:.0f}s: " + ", ".join(f"{n} {s}" for s, n in counts.items()
                                                                         if n))
    if result.failed:
        print(f"apclab: reproduce: {len(result.failed)} of {len(result.outcomes)} experiments failed "
              f"({', '.join(o.name for o in result.failed)}); see {result.report}", file=sys.stderr)
        return 1
    return 0


def build_parser() -> argparse.ArgumentParser:
    from apclab.config import PRESETS, describe

    p = _Parser(prog="apclab", description="Active Predictive Coding: learn hierarchical world "
                                "models whose abstract state s2 generates the lower-level transition function.")
    from apclab import __version__

    p.add_argument("--version", action="version", version=f"apclab {__version__}")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    d = sub.add_parser("demo", help="small end-to-end run: collect, train (small preset), evaluate, figures",
                       description="Collect random walks in the five built-in rooms, train the `small` preset, "
                       "evaluate on fresh held-out episodes; writes metrics.json and a PCA figure of s2.")
    d.add_argument("--out", default="demo-out", help="output directory (default: demo-out)")
    d.add_argument("--preset", default=DEFAULT_PRESET, choices=sorted(PRESETS),
                   help="model preset (default: small, 3.3 to 17 minutes on 2 cores by CPU; debug: seconds)")
    d.set_defaults(func=cmd_demo)

    c = sub.add_parser("collect", help="random-policy trajectories into a dataset (.npz)",
                       description="Random-policy walks of --length steps (plus a continuation of the same "
                       "length, for future_next_state_accuracy), from rooms, a world, or Gymnasium env ids.")
    c.add_argument("--rooms", help="rooms file (default: the built-in rooms)")
    c.add_argument("--room", action="append", help="a room of the rooms file (repeat; default: all; with no "
                   "--rooms, the five built-in inference rooms)")
    c.add_argument("--world", help="world file (rooms from --rooms)")
    c.add_argument("--gym-env", action="append", help="a Gymnasium env id, one context each (repeat)")
    c.add_argument("--gym-encoding", choices=["onehot", "raw"], default="onehot", help="MiniGrid views: onehot "
                   "(default; each cell's object, colour and state one-hot, 980 values, scored by argmax per "
                   "category) or raw (the 147 integer codes, scored by rounding); other envs: their flat Box")
    c.add_argument("--home", help="home file (.toml/.json) of the egocentric 3D home, or `builtin`: RGB-D "
                   "episodes into a chunked frames dataset (a directory; docs/formats.md)")
    c.add_argument("--turn-degrees", type=float, metavar="DEG", help="with --home: how far a turn action turns "
                   "(default MiniWorld's 15)")
    c.add_argument("--random-rooms", type=int, metavar="N", help="N distinct random rooms (walls at random, free "
                   "cells connected; --room-side, --room-seed, --wall-share name the set) in place of a rooms file")
    c.add_argument("--room-side", type=int, default=5, help="side of the random rooms (odd, >= 3; default 5)")
    c.add_argument("--room-seed", type=int, default=0, help="seed of the random rooms (default 0)")
    c.add_argument("--wall-share", type=float, default=0.2, help="probability that a cell of a random room "
                   "(outside the door cells) is a wall (default 0.2)")
    c.add_argument("--episodes", type=int, required=True, help="number of episodes")
    c.add_argument("--length", type=int, required=True, help="tau, transitions per episode")
    c.add_argument("--obs", default="position", choices=["position", "patch", "position+patch"],
                   help="gridworld observation: one-hot position, egocentric k x k wall patch, or both")
    c.add_argument("--patch", type=int, default=3, help="patch size k (odd; default 3)")
    c.add_argument("--seed", type=int, default=0, help="seed (default 0)")
    c.add_argument("--workers", type=int, default=1, help="processes that collect, each a share of the episodes; "
                   "the dataset is the same for any number (default 1)")
    c.add_argument("--out", required=True, help="dataset file to write (.npz; with --home, a directory)")
    c.add_argument("--force", action="store_true", help="replace a dataset already at --out (runs trained on it "
                   "then no longer match their data; without --force collect refuses)")
    c.set_defaults(func=cmd_collect)

    m = sub.add_parser("rooms", help="write a rooms file of random rooms",
                       description="N distinct random rooms of one side into a rooms file (docs/formats.md): each "
                       "cell outside the door cells (edge middles) and their inward neighbours is a wall with "
                       "probability --wall-share, redrawn until the free cells are connected. The same (N, "
                       "--side, --seed, --wall-share) gives the same file, and its first k rooms are those of N = k.")
    m.add_argument("--random", type=int, required=True, metavar="N", help="number of rooms")
    m.add_argument("--side", type=int, default=5, help="side of each room (odd, >= 3; default 5)")
    m.add_argument("--seed", type=int, default=0, help="seed (default 0)")
    m.add_argument("--wall-share", type=float, default=0.2, help="probability of a wall per cell (default 0.2)")
    m.add_argument("--out", required=True, help="rooms file to write")
    m.add_argument("--force", action="store_true", help="replace a file already at --out")
    m.set_defaults(func=cmd_rooms)

    keys = "\n".join(f"  {k} (default {v!r}): {h}" for k, v, h in describe())
    t = sub.add_parser("train", help="learn an APC model (eq. 1-4) on a dataset",
                       formatter_class=argparse.RawDescriptionHelpFormatter,
                       description="Alternate inference of s2 over each episode (eq. 1-2) and learning with s2 "
                       "frozen (eq. 3-4). Writes config.toml, metrics.jsonl and checkpoints/ into --out.",
                       epilog=EPILOG_TRAIN.format(small=", ".join(
                           f"{sec}.{k}={v!r}" for sec, kv in PRESETS["small"].items() for k, v in kv.items()))
                       + keys)
    t.add_argument("--data", required=True, help="dataset from `apclab collect`: a .npz of walks (the APC "
                   "model of eq. 1-4), or a frames dataset directory of `collect --home` (the image model, "
                   "scaled APC on RGB-D frames; its keys are the vision.* ones)")
    t.add_argument("--preset", choices=sorted(PRESETS), help=f"named config (default: {DEFAULT_PRESET}, as for "
                   f"experiment, reproduce and demo; paper: the paper's values, one inference step per transition; "
                   f"debug: seconds, for checks)")
    t.add_argument("--config", help="TOML config file (over the paper's values; a run's config.toml is one)")
    t.add_argument("--set", action="append", metavar="SECTION.KEY=VALUE", help="override one config key")
    t.add_argument("--out", required=True, help="run directory")
    t.add_argument("--resume", action="store_true", help="continue the run in --out from its last checkpoint")
    t.add_argument("--seed", type=int, help="shortcut for --set train.seed=S")
    t.add_argument("--nproc", type=int, help="processes on this machine (torch.distributed, DDP; launches "
                   "torchrun --standalone; default 1; leave out under torchrun); docs/distributed.md")
    t.add_argument("--device", default="cpu", choices=["cpu", "cuda"],
                   help="cpu (several processes: gloo) or cuda (one GPU per process: nccl); default cpu")
    t.set_defaults(func=cmd_train)

    x = sub.add_parser("experiment", help="run one paper experiment (--list names them)",
                       description="Run one paper result: writes DIR/metrics.json, its PNG figures and "
                       "DIR/summary.md. --set section.key=value changes the model config; --set exp.key=value "
                       "an experiment parameter (tau, episodes...).")
    x.add_argument("name", nargs="?", help="experiment name")
    x.add_argument("--list", action="store_true", help="list the experiments")
    x.add_argument("--out", help="output directory")
    x.add_argument("--preset", default=DEFAULT_PRESET, choices=sorted(PRESETS),
                   help="model preset (default: small; paper = one inference step per transition)")
    x.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a config key or exp.PARAM")
    x.add_argument("--seeds", type=int, default=1, help="training seeds (train.seed + 0..N-1), each run into "
                   "DIR/seed-K/; DIR/metrics.json then holds each headline metric M as the mean, M_seeds and the "
                   "95%% interval M_ci95 (default 1)")
    x.add_argument("--rooms", help="rooms file, for experiments that take one (planning, planning-scale, "
                   "changing-goals, new-world, learned-subgoals)")
    x.add_argument("--world", help="world file, for experiments that take one (planning, changing-goals, new-world, "
                   "learned-subgoals)")
    x.set_defaults(func=cmd_experiment)

    r = sub.add_parser("reproduce", help="every experiment, then DIR/index.html (skips current results)",
                       description="Run every paper experiment in order into DIR/<name>/ and write the report "
                       "DIR/index.html (self-contained: figures embedded). An experiment whose results in DIR are "
                       "current (same preset, config, parameters and code version) is skipped. A failing "
                       "experiment does not stop the others; it is shown as failed and the exit status is 1. "
                       "Experiments that train the same model share one training (DIR/.models). "
                       "docs/reproduce.md")
    r.add_argument("--out", required=True, help="output directory (made if missing)")
    r.add_argument("--preset", default=DEFAULT_PRESET, choices=sorted(PRESETS),
                   help="model preset and experiment sizes (default: small; debug runs everything in minutes)")
    r.add_argument("--only", nargs="+", metavar="NAME", help="run only these experiments (apclab experiment "
                   "--list); the report still shows the others' current results")
    r.add_argument("--jobs", type=int, default=1, help="experiments run at once, each in its own process with one "
                   "torch thread (default 1; 2 on a 2-core machine halves the wall time)")
    r.add_argument("--seeds", type=int, default=None, help="training seeds per experiment: each headline metric M "
                   "becomes the mean, with M_seeds and the 95%% interval M_ci95 (default 3, 1 with --preset debug; "
                   "N seeds take N times as long: docs/reproduce.md)")
    r.set_defaults(func=cmd_reproduce)

    e = sub.add_parser("evaluate", help="metrics of a trained run on a dataset",
                       description="Infers s2 for every episode and reports room_accuracy (5-NN on the training "
                       "episodes' s2), ari, silhouette, next_state_accuracy, future_next_state_accuracy, "
                       "prediction_mse, n_episodes and, for gridworld rooms data, bayes_room_accuracy. For a run "
                       "of the image model (trained on a frames dataset of `collect --home`): room_accuracy, ari, "
                       "psnr_causal (the next frame's RGB predicted with s2 from the frames before it; "
                       "_depth: depth), psnr_in_sample (one s2 from all frames) beside psnr_copy_last_frame(_depth), "
                       "rollout_psnr and rollout_psnr_copy (k steps imagined, by k), n_episodes.")
    e.add_argument("--run", required=True, help="run directory of `apclab train`")
    e.add_argument("--data", required=True, help="held-out episodes: a dataset (.npz), or a frames dataset "
                   "directory for a run of the image model")
    e.add_argument("--val-data", help="validation walks (a .npz collected with another --seed): the walks settings "
                   "are chosen on; their metrics are printed beside --data's as val_<metric>, so --data stays the "
                   "test set no choice has seen")
    e.add_argument("--no-prediction-errors", action="store_true", help="image model: skip s2 inferred by "
                   "prediction errors (the *_pe and *_pe_refined metrics: 50 gradient steps through the model for "
                   "every episode, twice, most of evaluate's time)")
    e.add_argument("--json", action="store_true", help="print one JSON object")
    e.set_defaults(func=cmd_evaluate)
    return p


def _out_of_memory(e: BaseException) -> bool:
    """A failed allocation: Python's MemoryError, torch's OutOfMemoryError (CUDA), or the RuntimeError of
    torch's CPU allocator ("can't allocate memory") and of other devices ("out of memory")."""
    import torch

    text = str(e)
    return (isinstance(e, MemoryError | torch.OutOfMemoryError) or "can't allocate memory" in text
            or "not enough memory" in text or "out of memory" in text.lower())


def _memory_message(e: BaseException) -> str:
    detail = " ".join(str(e).split())[:200]
    return (f"out of memory ({detail or type(e).__name__}): a size in the config, the flags or the data asks for "
            f"more than this machine has; what was complete before is kept")


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    argv = sys.argv[1:] if argv is None else list(argv)
    args = parser.parse_args(argv)
    args.argv = argv  # what `train --nproc N` hands on to each rank it starts
    import warnings

    from apclab.errors import ApclabWarning, Interrupted

    def show(message, category, filename, lineno, file=None, line=None):
        if issubclass(category, ApclabWarning):
            print(f"apclab: warning: {message}", file=sys.stderr)
        else:
            sys.stderr.write(warnings.formatwarning(message, category, filename, lineno, line))

    warnings.showwarning = show
    try:
        return args.func(args)
    except Interrupted as e:  # SIGTERM / SIGINT during training: a checkpoint was written; the conventional status
        print(f"apclab: {e}", file=sys.stderr)
        return 128 + e.signum
    except ApclabError as e:
        print(f"apclab: error: {e}", file=sys.stderr)
        return 2
    except OSError as e:  # an I/O fault no check foresaw (disk full, a file removed meanwhile): still one line
        import errno

        if e.errno == errno.ENOSPC:
            print(f"apclab: error: {e.filename or ''}: the disk is full (no space left on device); what was "
                  f"complete before is kept: free space or move the directory to a larger disk, then run the "
                  f"command again (train: with --resume)", file=sys.stderr)
            return 2
        print(f"apclab: error: {e.filename or ''}: {e.strerror or e}", file=sys.stderr)
        return 2
    except (MemoryError, RuntimeError) as e:  # a size asked for beyond this machine's memory (torch's allocators
        if not _out_of_memory(e):  # report it as a RuntimeError); any other RuntimeError is a bug: its traceback
            raise
        print(f"apclab: error: {_memory_message(e)}", file=sys.stderr)
        return 2
    except KeyboardInterrupt as e:  # Ctrl-C, or SIGTERM where a command turns it into an interrupt (`Stopped`)
        import signal

        signum = getattr(e, "signum", signal.SIGINT)
        print(f"apclab: interrupted by {signal.Signals(signum).name}", file=sys.stderr)
        return 128 + signum


if __name__ == "__main__":
    sys.exit(main())
