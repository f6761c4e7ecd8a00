"""`context-rl`: reinforcement learning where the right move depends on a context the observation does not show,
with Stable-Baselines3 PPO on the raw observation against PPO on `apclab.wrappers.S2Observation`.

The task (`envs.context_goal.ContextGoalEnv`, rooms `cue.rooms`): one of two 7x5 rooms per episode, the agent on
the bottom row, the goal in the top-left corner of `west` and the top-right corner of `east`, never shown; the
other corner is a trap that ends the episode at -1 (a T-maze). The observation is the position in the room, the
same in both rooms; the rooms differ only in the walls of the row above the start, and every way up then passes
one gap in the same place, so a memoryless policy cannot know, once through it, which corner to head for.

Three PPO agents, same hyperparameters, same budget of environment steps, same seeds:

- `ppo_raw`: the observation alone;
- `ppo_stack`: the last `stack` observations (a generic memory of the same history that `s2` is inferred from);
- `ppo_s2`: the observation and the APC model's online `s2` (eq. 1-2, one Adam step per transition). The model
  is trained first on random walks of the same rooms, with no reward; its training budget is reported.

Scored on the same `eval_episodes` episodes for every agent and seed (env seeds no training episode used): the
final return of the greedy policy and of the sampled one, beside the exact optimum of a policy that knows the room.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace

import gymnasium as gym
import matplotlib.pyplot as plt
import numpy as np
import torch

from apclab.envs.context_goal import GOAL_REWARD, STEP_REWARD, TRAP_REWARD, ContextGoalEnv, cue_rooms
from apclab.experiments.common import Context, train_rooms, write_results
from apclab.experiments.seeds import interval
from apclab.wrappers import S2Observation, S2VecObservation

NAME = "context-rl"
CLAIM = ("apclab.wrappers.S2Observation in an RL stack: where the right move depends on a room the observation "
         "does not show, PPO given APC's online s2 learns to head for the right goal; PPO on the raw observation "
         "cannot, and a stack of recent observations is the control with the same history.")
AGENTS = ("ppo_raw", "ppo_stack", "ppo_s2")
LABELS = {"ppo_raw": "PPO, raw observation", "ppo_stack": "PPO, last {stack} observations",
          "ppo_s2": "PPO, observation + APC s2"}
# its seeds are PPO's, run here for every agent on the same APC model: `--seeds N` sets ppo_seeds (training the
# APC model again per seed would leave the two agents without s2 with the same runs N times, an interval of 0)
SEEDS_INSIDE = "ppo_seeds"
EVAL_SEED = 1_000_000  # env seeds of the scored episodes: EVAL_SEED + i, never a training episode's


@dataclass(frozen=True)
class Params:
    tau: int = 10  # length of the random walks the APC model is trained on
    train_episodes: int = 16_000  # walks, and the training budget: one pass over them
    ppo_steps: int = 80_000  # environment steps per agent and seed
    ppo_seeds: int = 3
    n_envs: int = 8
    n_steps: int = 128  # PPO rollout per env and update
    batch_size: int = 256
    n_epochs: int = 4
    learning_rate: float = 1e-3
    ent_coef: float = 0.01
    gamma: float = 0.99
    stack: int = 8
    max_steps: int = 30
    eval_episodes: int = 200
    curve_bins: int = 20
    workers: int = 2  # processes the (agent, seed) runs are spread over


def params_for(preset: str) -> Params:
    if preset == "debug":
        return Params(train_episodes=2000, ppo_steps=2048, ppo_seeds=2, n_steps=64, eval_episodes=20, curve_bins=4,
                      workers=1)
    return Params()


def run(ctx: Context) -> dict:
    p = ctx.params
    rooms = cue_rooms()
    cfg = replace(ctx.cfg, train=replace(ctx.cfg.train, episodes=p.train_episodes))  # one pass over the walks
    train_rooms(ctx, "cue", rooms, p.tau, p.train_episodes, cfg)  # the PPO jobs load it from runs/cue
    online = replace(ctx.cfg.inference, steps_per_transition=1, window="current")  # eq. 1-2 as the paper runs it
    optimal = ContextGoalEnv(rooms, max_steps=p.max_steps).optimal_return()
    jobs = [(agent, seed) for seed in range(p.ppo_seeds) for agent in AGENTS]
    results: dict[str, list[dict]] = {a: [None] * p.ppo_seeds for a in AGENTS}
    run_dir = ctx.out / "runs" / "cue"
    if p.workers > 1:  # each (agent, seed) in its own process of one torch thread; results do not depend on it
        import multiprocessing
        from concurrent.futures import ProcessPoolExecutor, as_completed

        with ProcessPoolExecutor(p.workers, mp_context=multiprocessing.get_context("spawn"),
                                 initializer=_one_thread) as pool:
            futures = {pool.submit(_job, agent, seed, p, run_dir, online): (agent, seed) for agent, seed in jobs}
            for f in as_completed(futures):
                agent, seed = futures[f]
                results[agent][seed] = f.result()
                ctx.log(f"[context-rl] {agent}, seed {seed}: final return {results[agent][seed]['final_return']:.3f}")
    else:
        threads = torch.get_num_threads()
        _one_thread()
        try:
            for agent, seed in jobs:
                results[agent][seed] = _job(agent, seed, p, run_dir, online)
        finally:
            torch.set_num_threads(threads)
    metrics: dict = {"optimal_return": optimal, "apc_train_walks": p.train_episodes,
                     "apc_train_transitions": p.train_episodes * p.tau}
    for agent in AGENTS:
        metrics[agent] = _summary(results[agent])
        for key in ("final_return", "final_return_sampled", "success"):
            metrics[f"{agent}_{key}"] = metrics[agent][key]
        metrics[f"{agent}_seconds"] = float(sum(r["seconds"] for r in results[agent]))
    metrics["s2_gain"] = metrics["ppo_s2_final_return"] - metrics["ppo_raw_final_return"]
    metrics["s2_over_stack"] = metrics["ppo_s2_final_return"] - metrics["ppo_stack_final_return"]
    metrics["s2_over_optimal"] = metrics["ppo_s2_final_return"] / optimal
    # the claim holds only if every seed of the s2 agent beats every seed of the raw one
    metrics["s2_beats_raw"] = min(metrics["ppo_s2"]["final_return_seeds"]) > max(
        metrics["ppo_raw"]["final_return_seeds"])
    figure = _plot(ctx, results, optimal)
    return write_results(ctx, NAME, CLAIM, metrics, [figure])


def _stacked(env: gym.Env, k: int) -> gym.Env:
    """The last `k` observations, flattened (zeros before the first)."""
    return gym.wrappers.FlattenObservation(gym.wrappers.FrameStackObservation(env, k))


def _one_thread() -> None:
    torch.set_num_threads(1)  # PPO's small networks and one-row inference: one thread is the fastest


def _job(agent: str, seed: int, p: Params, run_dir, online) -> dict:
    """One agent and seed: PPO trained and scored (the APC model loaded from `run_dir` for `ppo_s2`)."""
    def make() -> gym.Env:
        return ContextGoalEnv(max_steps=p.max_steps)

    def stacked() -> gym.Env:
        return _stacked(make(), p.stack)

    if agent == "ppo_raw":
        return _train_and_score(make, p, seed, None, make)
    if agent == "ppo_stack":
        return _train_and_score(stacked, p, seed, None, stacked)
    from apclab.training import load_run

    model, _, _ = load_run(run_dir)
    small_batch_kernels(model)  # the RL loop infers s2 for n_envs rows at a time
    return _train_and_score(make, p, seed, lambda venv: S2VecObservation(venv, model, online),
                            lambda: S2Observation(make(), model, online))


def small_batch_kernels(model) -> None:
    """torch.matmul (MKL) for the model's products: a few rows at a time, where oneDNN's per-call weight
    reordering costs more than it saves (kernels.py; measured 2.6 -> 2.0 ms per step of 8 agents, Intel Xeon)."""
    model.hypernet.matmul = "torch"
    model.transition.matmul = "torch"


def _train_and_score(make, p: Params, seed: int, wrap, make_scored) -> dict:
    """PPO on `n_envs` copies of `make()` (wrapped as a VecEnv by `wrap`), scored on `make_scored()`: the same
    env and observation, one episode at a time."""
    from stable_baselines3 import PPO
    from stable_baselines3.common.vec_env import DummyVecEnv, VecMonitor

    venv = DummyVecEnv([make] * p.n_envs)
    venv = VecMonitor(wrap(venv) if wrap else venv)
    venv.seed(seed)
    curve = _Curve()
    ppo = PPO("MlpPolicy", venv, n_steps=p.n_steps, batch_size=p.batch_size, n_epochs=p.n_epochs,
              learning_rate=p.learning_rate, ent_coef=p.ent_coef, gamma=p.gamma, seed=seed, device="cpu", verbose=0)
    t0 = time.perf_counter()
    ppo.learn(p.ppo_steps, callback=curve.callback())
    seconds = time.perf_counter() - t0
    venv.close()
    env = make_scored()
    greedy, sampled = (_score(ppo, env, p.eval_episodes, deterministic) for deterministic in (True, False))
    return {"final_return": float(greedy.mean()), "success": float((greedy > 0).mean()),
            "final_return_sampled": float(sampled.mean()), "curve": curve.binned(p.ppo_steps, p.curve_bins),
            "seconds": seconds}


def _score(ppo, env: gym.Env, episodes: int, deterministic: bool) -> np.ndarray:
    """Returns of `episodes` episodes on env seeds EVAL_SEED + i (the same for every agent and seed)."""
    returns = np.zeros(episodes)
    for i in range(episodes):
        obs, _ = env.reset(seed=EVAL_SEED + i)
        done = False
        while not done:
            action, _ = ppo.predict(obs, deterministic=deterministic)
            obs, reward, terminated, truncated, _ = env.step(int(action))
            returns[i] += reward
            done = terminated or truncated
    return returns


class _Curve:
    """The return of every training episode, with the environment step at which it ended."""

    def __init__(self):
        self.steps: list[int] = []
        self.returns: list[float] = []

    def callback(self):
        from stable_baselines3.common.callbacks import BaseCallback

        curve = self

        class Record(BaseCallback):
            def _on_step(self) -> bool:
                for info in self.locals["infos"]:
                    if "episode" in info:
                        curve.steps.append(self.num_timesteps)
                        curve.returns.append(float(info["episode"]["r"]))
                return True

        return Record()

    def binned(self, total: int, bins: int) -> list[float | None]:
        """Mean return of the episodes that ended in each of `bins` equal spans of the training steps."""
        edges = np.linspace(0, total, bins + 1)
        steps, returns = np.array(self.steps), np.array(self.returns)
        out: list[float | None] = []
        for lo, hi in zip(edges[:-1], edges[1:], strict=True):
            m = (steps > lo) & (steps <= hi)
            out.append(float(returns[m].mean()) if m.any() else None)
        return out


def _summary(runs: list[dict]) -> dict:
    out: dict = {}
    for key in ("final_return", "final_return_sampled", "success"):
        values = [r[key] for r in runs]
        out[key], out[f"{key}_seeds"], out[f"{key}_ci95"] = float(np.mean(values)), values, interval(values)
    out["curve_seeds"] = [r["curve"] for r in runs]
    return out


def _plot(ctx: Context, results: dict[str, list[dict]], optimal: float) -> str:
    p = ctx.params
    fig, ax = plt.subplots(figsize=(7, 4.2))
    x = (np.arange(p.curve_bins) + 0.5) * p.ppo_steps / p.curve_bins
    for agent, color in zip(AGENTS, ("tab:gray", "tab:orange", "tab:blue"), strict=True):
        curves = np.array([[np.nan if v is None else v for v in r["curve"]] for r in results[agent]], dtype=float)
        mean = np.nanmean(curves, axis=0)
        bands = [interval(list(c[~np.isnan(c)])) for c in curves.T]
        lo = np.array([b[0] if b else m for b, m in zip(bands, mean, strict=True)])
        hi = np.array([b[1] if b else m for b, m in zip(bands, mean, strict=True)])
        label = LABELS[agent].format(stack=p.stack)
        ax.plot(x, mean, color=color, linewidth=2, label=f"{label} (mean of {len(curves)} seeds)")
        ax.fill_between(x, lo, hi, color=color, alpha=0.15)
        for c in curves:  # each seed, thin: a mean of a seed that learnt and one that did not is neither
            ax.plot(x, c, color=color, linewidth=0.7, alpha=0.6)
    ax.axhline(optimal, color="k", linestyle="--", linewidth=1, label=f"optimal, room known ({optimal:.3f})")
    ax.set_ylim(TRAP_REWARD + STEP_REWARD * (p.max_steps - 1) - 0.05, GOAL_REWARD + 0.05)  # the returns possible
    ax.set_xlabel("environment steps")
    ax.set_ylabel("return per training episode")
    ax.set_title("context-rl: the goal's side depends on a room the observation does not show\n"
                 "(thin: each seed; bands: 95% interval of the mean over seeds)", fontsize=10)
    ax.legend(fontsize=7, loc="lower right")
    fig.tight_layout()
    fig.savefig(ctx.out / "context_rl.png", dpi=120)
    plt.close(fig)
    return "context_rl.png"
