"""apclab: Active Predictive Coding (APC) for hierarchical world models.

Rao et al., "Learning Hierarchical Abstractions of Complex Dynamics using Active Predictive Coding":
a higher-level abstract state `s2` generates, through a hypernetwork, the lower-level transition
function, and is itself inferred from the prediction errors of that function.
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
