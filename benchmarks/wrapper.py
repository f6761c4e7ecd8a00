"""What `S2Observation` costs per step, as a ratio to the wrapped env's own step, measured in one process.

    python benchmarks/wrapper.py [--run RUN | --preset debug|small|paper] [--steps N] [--vec N_ENVS]

Without --run it trains a model of `--preset`'s size (default debug) for 20 updates first (seconds; the weights
barely change the time, the preset's inference settings do: `small` takes 4 steps a transition over every
transition seen, `paper` and `debug` one step on the newest). Prints one JSON line: the env's median step time,
the wrapped env's, and their ratio (rounds alternate, so a busy moment hits both)."""

from __future__ import annotations

import argparse
import json
import statistics
import tempfile
import time

import numpy as np

from apclab import collect
from apclab.config import parse_set, preset
from apclab.envs.gridworld import make_room_env
from apclab.envs.layouts import INFERENCE_ROOMS, load_rooms, select_rooms
from apclab.training import load_run, train
from apclab.wrappers import S2Observation


def per_step(env, actions) -> float:
    env.reset(seed=0)
    t0 = time.perf_counter()
    for a in actions:
        _, _, term, trunc, _ = env.step(int(a))
        if term or trunc:
            env.reset()
    return (time.perf_counter() - t0) / len(actions)


def per_vec_step(venv, actions) -> float:
    """Seconds per step of an SB3 VecEnv (all its envs at once) under the same action for every env."""
    venv.reset()
    t0 = time.perf_counter()
    for a in actions:
        venv.step(np.full(venv.num_envs, int(a)))
    return (time.perf_counter() - t0) / len(actions)


def vec_rows(model, inf, n_envs: int, actions, rounds: int) -> dict[str, float]:
    """One VecEnv step of `n_envs` gridworld envs (SB3's DummyVecEnv): bare, under `S2VecObservation` (one
    batched torch inference for all) and with each env wrapped in `S2Observation` (one compiled call each),
    median us of alternating rounds."""
    from dataclasses import replace

    from stable_baselines3.common.vec_env import DummyVecEnv

    from apclab.wrappers import S2VecObservation

    inf = replace(inf, window="current", final_steps=0)  # S2VecObservation's requirement
    make = [lambda: make_room_env(room="kitchen")] * n_envs
    venvs = {"bare": DummyVecEnv(make), "S2VecObservation": S2VecObservation(DummyVecEnv(make), model, inf),
             "S2Observation each": DummyVecEnv([lambda: S2Observation(make_room_env(room="kitchen"), model, inf)]
                                               * n_envs)}
    times: dict[str, list[float]] = {k: [] for k in venvs}
    for _ in range(rounds):
        for k, v in venvs.items():
            times[k].append(per_vec_step(v, actions))
    return {f"{k}_us": statistics.median(t) * 1e6 for k, t in times.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--run", help="a trained gridworld run (default: train one of --preset's size)")
    ap.add_argument("--preset", default="debug", choices=["debug", "small", "paper"])
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--vec", type=int, default=0, help="also an SB3 VecEnv of this many envs: bare, under "
                    "S2VecObservation, and with S2Observation in each env (inference window 'current')")
    args = ap.parse_args()
    run = args.run
    if run is None:
        run = tempfile.mkdtemp() + "/run"
        rooms = select_rooms(load_rooms(), INFERENCE_ROOMS, "b")
        cfg = preset(args.preset)
        episodes = 20 * cfg.train.batch_size
        train(collect.rooms(rooms, 400, 5, seed=1), parse_set([f"train.episodes={episodes}"], cfg), run)
    model, cfg, _ = load_run(run)
    actions = np.random.default_rng(0).integers(0, 4, size=args.steps)
    raw = make_room_env(room="kitchen")
    wrapped = S2Observation(make_room_env(room="kitchen"), model, cfg.inference)
    env_t, wrap_t = [], []
    for _ in range(args.rounds):
        env_t.append(per_step(raw, actions))
        wrap_t.append(per_step(wrapped, actions))
    e, w = statistics.median(env_t), statistics.median(wrap_t)
    vec = {"vec_envs": args.vec, **vec_rows(model, cfg.inference, args.vec, actions[:500], args.rounds)} \
        if args.vec else {}
    print(json.dumps({"env_step_us": e * 1e6, "wrapped_step_us": w * 1e6, "ratio": w / e, **vec,
                      "model": {"d": model.cfg.d, "hyper_hidden": model.cfg.hyper_hidden,
                                "hyper_layers": model.cfg.hyper_layers, "n_basis": model.cfg.n_basis},
                      "inference": {"window": cfg.inference.window,
                                    "steps_per_transition": cfg.inference.steps_per_transition},
                      "steps": args.steps}))


if __name__ == "__main__":
    main()
