"""Golden outputs: a fixed set of forward and reverse pushes per task, stored, for restructurings.

A refactoring that must not change behaviour (one definition of the physics, the reverse
simulator in parts) is checked against ``tests/golden/pushes.pt``: on the machine that stored it
(the same CPU model and flags, torch and numba) every output must come out bit for bit; on another
machine the forward pushes are compared to 1e-9 and the reverse steps only where both converged
(LAPACK, BLAS and numba differ in the last bit across CPUs, and the SQP amplifies it).

Regenerate (only where behaviour is meant to change, saying why in the commit):
    python tests/test_golden.py --write
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numba
import torch

import rtg
from rtg.envs import decode_discrete
from rtg.machine import machine_info
from rtg.reverse import ReverseSimulator
from rtg.sim import push

GOLDEN = Path(__file__).parent / "golden" / "pushes.pt"
PUSHES = 4  # per task: forward from p(s0), reverse from goal states
REVERSE_KEYS = ("prev_state", "replayed_state", "gap", "status", "iterations", "converged")


def fingerprint() -> dict:
    info = machine_info()
    return {"cpu": info["cpu"], "cpu_flags": info["cpu_flags"], "torch": torch.__version__,
            "numba": numba.__version__, "threads": torch.get_num_threads()}


def outputs() -> dict[str, dict[str, torch.Tensor]]:
    """Per task: the forward pushes (compiled and torch backends) and the reverse steps of fixed inputs."""
    result = {}
    for task in rtg.TASKS:
        env = rtg.make_env(task, seed=0)
        gen = torch.Generator().manual_seed(7)
        start = env.task.sample_initial_states(PUSHES, gen)
        goal = env.task.sample_goal_states(PUSHES, gen)
        action = torch.randint(env.num_actions, (PUSHES,), generator=gen)
        body, angle = decode_discrete(action, env.task.num_objects)
        row = {"start": start, "goal": goal, "action": action}
        for backend in ("compiled", "torch"):
            out = push(env.sim, start, body, angle, stride=env.push_stride, backend=backend)
            row[f"forward_{backend}"] = out.state
        reverse = ReverseSimulator(env).reverse(goal, action)
        row |= {f"reverse_{k}": reverse[k] for k in REVERSE_KEYS}
        result[task] = row
    return result


def test_pushes_are_the_stored_golden_ones():
    stored = torch.load(GOLDEN, weights_only=False)
    same_machine = stored["fingerprint"] == fingerprint()
    now = outputs()
    for task, row in stored["outputs"].items():
        for key in ("start", "goal", "action"):
            assert torch.equal(now[task][key], row[key]), f"{task}: the sampled {key} changed"
        for key, value in row.items():
            if same_machine:
                assert torch.equal(now[task][key], value), f"{task} {key} differs from the golden output"
            elif key.startswith("forward_"):
                torch.testing.assert_close(now[task][key], value, rtol=0, atol=1e-9, msg=f"{task} {key}")
        if not same_machine:
            both = now[task]["reverse_converged"] & row["reverse_converged"]
            torch.testing.assert_close(now[task]["reverse_prev_state"][both], row["reverse_prev_state"][both],
                                       rtol=0, atol=1e-6, msg=f"{task} converged reverse steps")


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--write", action="store_true", help="store this machine's outputs as the golden ones")
    if parser.parse_args().write:
        GOLDEN.parent.mkdir(exist_ok=True)
        torch.save({"fingerprint": fingerprint(), "outputs": outputs()}, GOLDEN)
        print(f"wrote {GOLDEN} ({GOLDEN.stat().st_size:,} bytes) on {fingerprint()['cpu']}")
