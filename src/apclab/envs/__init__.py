"""Environments: room and world files, vectorized gridworld dynamics, Gymnasium envs and adapters, the egocentric
3D home. One environment per file; Gymnasium registration of the gridworld envs is in apclab/__init__.py."""
