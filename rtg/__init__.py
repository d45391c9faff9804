"""rtg: Reverse Trajectory Generation for sparse-reward rigid-body manipulation."""

from rtg import linalg, sim

__version__ = "0.1.0"
__all__ = ["linalg", "sim", "__version__"]
