"""The pushing tasks: Gathering, Sorting and ArtManip (paper §5.1)."""

from rtg.envs.tasks.artmanip import ArtManip, chain_poses
from rtg.envs.tasks.base import GoalRegion, Task
from rtg.envs.tasks.gathering import Gathering
from rtg.envs.tasks.sorting import Sorting

TASK_CLASSES: dict[str, type[Task]] = {"gathering": Gathering, "sorting": Sorting, "artmanip": ArtManip}

__all__ = ["TASK_CLASSES", "ArtManip", "Gathering", "GoalRegion", "Sorting", "Task", "chain_poses"]
