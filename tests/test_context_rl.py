"""The context-rl task and experiment: a goal whose side depends on a room the observation does not show."""

from __future__ import annotations

import json

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from apclab.config import preset
from apclab.envs.context_goal import ContextGoalEnv
from apclab.envs.layouts import parse_rooms
from apclab.errors import ApclabError
from apclab.experiments import run_experiment

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")


def test_the_task_passes_check_env_and_starts_on_the_bottom_row():
    env = ContextGoalEnv()
    check_env(env, skip_render_check=True)
    rooms = set()
    for seed in range(40):
        obs, info = env.reset(seed=seed)
        assert info["pos"][0] == 6 and obs.shape == (35,) and obs.sum() == 1
        rooms.add(info["room"])
    assert rooms == {"west", "east"}
    a, b = ContextGoalEnv(), ContextGoalEnv()
    assert a.reset(seed=7)[1] == b.reset(seed=7)[1]  # reset(seed=) names the episode


def test_the_observation_does_not_show_the_room_above_the_cue_row():
    """Position observations: the same cell gives the same observation in both rooms, and above the cue row (row
    5) both rooms have the same free cells: 5 in row 4, the gap in row 3, 15 in rows 0-2."""
    env = ContextGoalEnv()
    seen = {}
    rng = np.random.default_rng(0)
    for seed in range(100):
        obs, info = env.reset(seed=seed)
        for a in rng.integers(0, 4, size=60):
            obs, *_, info = env.step(int(a))
            if info["pos"][0] <= 4:
                seen.setdefault(info["pos"], set()).add((info["room"], obs.tobytes()))
    assert len(seen) == 21
    assert all(len({r for r, _ in cells}) == 2 and len({o for _, o in cells}) == 1 for cells in seen.values())


def test_the_goal_rewards_and_terminates_and_other_steps_cost():
    env = ContextGoalEnv()
    seed = next(s for s in range(1000) if env.reset(seed=s)[1] == {"slot": 1, "room": "east", "pos": (6, 4)})
    env.reset(seed=seed)
    rewards = [env.step(a)[1:3] for a in (0, 0, 2, 2, 0, 0, 3, 3, 0, 0)]  # up the east side, through the gap
    assert rewards == [(-0.01, False)] * 9 + [(1.0, True)]
    seed = next(s for s in range(1000) if env.reset(seed=s)[1] == {"slot": 0, "room": "west", "pos": (6, 1)})
    env.reset(seed=seed)
    rewards = [env.step(a)[1:3] for a in (0, 0, 3, 0, 0, 3, 3, 0, 0)]  # to (0,4): in west, east's goal is a trap
    assert rewards == [(-0.01, False)] * 8 + [(-1.0, True)]


def test_the_optimal_return_is_the_hand_worked_one():
    """Shortest paths from the bottom row through the cue row and the gap (3, 2), by hand: west 10, 9, 10, 9, 10
    steps to (0, 0); east 10, 9, 8, 9, 10 to (0, 4); the return of L steps is 1 - 0.01 (L - 1)."""
    west = np.mean([1 - 0.01 * (n - 1) for n in (10, 9, 10, 9, 10)])
    east = np.mean([1 - 0.01 * (n - 1) for n in (10, 9, 8, 9, 10)])
    assert ContextGoalEnv().optimal_return() == pytest.approx((west + east) / 2, abs=1e-12)


def test_bad_goals_are_refused_by_name():
    rooms = list(parse_rooms("[a]\n...\n.#.\n...\n[b]\n...\n...\n...\n", "t.rooms").values())
    with pytest.raises(ApclabError, match=r"^ContextGoalEnv: no goal given for room 'b'$"):
        ContextGoalEnv(rooms, {"a": (0, 0)})
    with pytest.raises(ApclabError, match=r"^ContextGoalEnv: the goal \(1, 1\) of room 'a' is a wall$"):
        ContextGoalEnv(rooms, {"a": (1, 1), "b": (0, 0)})


def test_context_rl_debug_reports_every_agent_per_seed(tmp_path):
    out = tmp_path / "context-rl"
    m = run_experiment("context-rl", out, preset("debug"), "debug", {})
    on_disk = json.loads((out / "metrics.json").read_text())
    assert (out / "context_rl.png").is_file()
    for agent in ("ppo_raw", "ppo_stack", "ppo_s2"):
        summary = on_disk[agent]
        assert len(summary["final_return_seeds"]) == 2  # the debug preset's two PPO seeds
        assert summary["final_return"] == pytest.approx(np.mean(summary["final_return_seeds"]))
        assert all(-1.3 - 1e-9 <= r <= 1.0 for r in summary["final_return_seeds"])  # a trap after 30 steps .. goal
        assert len(summary["curve_seeds"][0]) == 4
    assert m["optimal_return"] == pytest.approx(0.916)
    assert m["s2_beats_raw"] == (min(m["ppo_s2"]["final_return_seeds"]) > max(m["ppo_raw"]["final_return_seeds"]))
