"""TorchRL pushing environments: tasks, push-action semantics, rendering, Gymnasium and Box2D.

``rtg.make_env(task, num_envs, seed, device, action_mode, **overrides)`` is the entry point.
"""

from rtg.envs.dynamics import DYNAMICS_BACKENDS, Box2DDynamics, NativeDynamics, decode_discrete, make_dynamics
from rtg.envs.factory import TASKS, make_env, task_options
from rtg.envs.gym import GYM_IDS, PushGymEnv, register_envs
from rtg.envs.push_env import ACTION_MODES, PushEnv
from rtg.envs.render import render_state
from rtg.envs.tasks import ArtManip, Gathering, GoalRegion, Sorting, Task

register_envs()

__all__ = [
    "ACTION_MODES",
    "DYNAMICS_BACKENDS",
    "GYM_IDS",
    "TASKS",
    "ArtManip",
    "Box2DDynamics",
    "Gathering",
    "GoalRegion",
    "NativeDynamics",
    "PushEnv",
    "PushGymEnv",
    "Sorting",
    "Task",
    "decode_discrete",
    "make_dynamics",
    "make_env",
    "register_envs",
    "render_state",
    "task_options",
]
