"""APC models: the hypernetwork H(s2), the lower-level transition functions, and the world model joining them."""

from apclab.models.apc import APC

__all__ = ["APC"]
