"""Environments: room and world files, vectorized gridworld dynamics, Gymnasium envs and adapters."""

import gymnasium as gym


def register_envs() -> None:
    """Register `apclab/GridRoom-v0` and `apclab/GridWorld-v0` with Gymnasium (idempotent)."""
    for env_id, entry in (
        ("apclab/GridRoom-v0", "apclab.envs.gridworld:make_room_env"),
        ("apclab/GridWorld-v0", "apclab.envs.gridworld:make_world_env"),
    ):
        if env_id not in gym.registry:
            gym.register(id=env_id, entry_point=entry, max_episode_steps=None)
