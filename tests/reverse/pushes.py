"""Pushes generated forward, shared by the reverse-simulator tests."""

import torch

import rtg
from rtg.envs import decode_discrete
from rtg.reverse import PushTrajectory
from rtg.sim import drive_pusher, pusher_start


def chain_pushes(count=16, seed=3):
    """ArtManip pushes from p(s0): the env, start states, their pushes and the pushes' sub-step trajectories."""
    env = rtg.make_env("artmanip", num_envs=count, seed=0)
    s0 = env.task.sample_initial_states(count, torch.Generator().manual_seed(seed))
    action = torch.randint(env.num_actions, (count,), generator=torch.Generator().manual_seed(seed + 1))
    body, angle = decode_discrete(action, env.task.num_objects)
    displacement = env.push_stride * torch.stack([torch.cos(angle), torch.sin(angle)], -1)
    start = pusher_start(env.sim, s0, body, displacement / env.push_stride)
    pushed = drive_pusher(env.sim, s0, start, displacement, env.dynamics.substeps)
    s1 = torch.zeros_like(s0)
    s1[..., :3] = pushed.trajectory[:, -1]
    problem = PushTrajectory(env.sim, s1, displacement, env.dynamics.substeps, body=body)
    return env, s0, s1, problem, problem.pack(pushed.trajectory, start), pushed.converged
