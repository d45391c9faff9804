"""rtg: Reverse Trajectory Generation for sparse-reward rigid-body manipulation."""

from rtg import data, envs, linalg, reverse, search, sim
from rtg.envs import TASKS, make_env

__version__ = "0.1.0"
__all__ = ["TASKS", "data", "envs", "linalg", "make_env", "reverse", "search", "sim", "__version__"]
