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

from apclab.envs import register_envs as _register_envs  # noqa: E402

_register_envs()
