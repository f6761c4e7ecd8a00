"""apclab: Active Predictive Coding (APC) for hierarchical world models.

Rao et al., "Learning Hierarchical Abstractions of Complex Dynamics using Active Predictive Coding":
a higher-level abstract state `s2` generates, through a hypernetwork, the lower-level transition
function, and is itself inferred from the prediction errors of that function.

## Public modules

The Python API (`make docs` builds this reference; docs/api.md):

- `apclab.config`: frozen config dataclasses and the presets (`preset("small")`).
- `apclab.errors`: `ApclabError`, raised on every bad input, and the signals' interrupts.
- `apclab.envs.layouts`: rooms and world files (`load_rooms`, `load_world`).
- `apclab.envs.gridworld`: the vectorized gridworld (`Layout`) and its Gymnasium env `GridEnv`, registered as
  `apclab/GridRoom-v0` and `apclab/GridWorld-v0`.
- `apclab.envs.context_goal`: a goal whose side depends on a room the observation does not show
  (`ContextGoalEnv`).
- `apclab.envs.gym_adapter`: Gymnasium env ids as contexts, as collection makes them (`make`).
- `apclab.data`: the `.npz` dataset of random walks.
- `apclab.collect`: random walks from rooms, worlds, floors, Gymnasium envs and the 3D home.
- `apclab.models.apc`: the two-level APC world model.
- `apclab.models.abstract`: abstract actions, the subgoal policy and the abstract transition model f2.
- `apclab.inference`: `s2` from prediction errors, batched and online (`OnlineInference`).
- `apclab.training`: learning into a run directory (`train`, `load_run`).
- `apclab.evaluation`: the metrics of `apclab evaluate`.
- `apclab.agents.learn`: the subgoal policy, learned through the model.
- `apclab.agents.hierarchy`: exploration and planning over abstract actions (`explore`, `Planner`).
- `apclab.agents.options`: abstract actions learned as inferred `a2` (`OptionNet`, `infer_a2`, `OptionPlanner`).
- `apclab.envs.building`: floors and buildings of floors, one level up (`random_floor`, `Building`).
- `apclab.wrappers`: `S2Observation`, a Gymnasium wrapper that appends the online `s2` to each observation.
- `apclab.vision.frames`: the frames dataset of the image model.
- `apclab.vision.training`: the image model's trainer.
- `apclab.reproduce`: every paper experiment and the HTML report.
"""

import os

# Before torch loads libgomp: idle OpenMP threads sleep instead of spinning. With spinning, two torch processes
# on a 2-core machine (a test runner beside a training run) were measured 40x slower (docs/performance.md).
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

__version__ = "0.1.0"

from apclab.errors import ApclabError  # noqa: E402

__all__ = ["ApclabError", "__version__"]



def _register_envs() -> None:
    """Register `apclab/GridRoom-v0` and `apclab/GridWorld-v0` with Gymnasium (idempotent; by entry-point string,
    so nothing of apclab.envs is imported until an env is made)."""
    import gymnasium as gym

    for env_id, entry in (
        ("apclab/GridRoom-v0", "apclab.envs.gridworld:make_room_env"),
        ("apclab/GridWorld-v0", "apclab.envs.gridworld:make_world_env"),
    ):
        if env_id not in gym.registry:
            gym.register(id=env_id, entry_point=entry, max_episode_steps=None)


_register_envs()
