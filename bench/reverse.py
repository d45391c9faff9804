"""Reverse-simulator benchmark: 48-candidate expansions (every action of a goal state) per task.

For each task and each of ``--goals`` goal states (``task.sample_goal_states``), all 48 discrete
actions are reversed in one batched ``ReverseSimulator.reverse`` call; then the expansions of
``--batch`` goal states go in one call of ``batch × 48`` candidates, as the beam search batches
them (its rows report wall time per 48-candidate expansion). An untimed expansion of another goal
state per task runs first (warm-up: numba's cached kernels load, thread pools start). Reported: wall time,
ms per candidate, converged / infeasible / iteration-cap / saddle / shot-missed counts, SQP iterations of converged
candidates (median, max), constraint violation and replay gap (median over converged), and
whether any predecessor overlaps or is non-finite, and how many converged ones are not admissible
states (`Task.admissible`: a chain with an open hinge), and how many candidates, converged or not,
replay within the beam search's gap tolerance 0.02 from a valid push at an admissible predecessor
(``≤ 0.02``: what ``beam_search(require_converged=False)`` may expand). (The block-tridiagonal solver itself is
benchmarked by ``bench/linalg.py``.)

With ``--action-mode continuous`` each expansion is instead 48 sampled object-relative pushes
(:func:`rtg.search.sample_pushes`, the candidates of the continuous variant's beam search) reversed by
``ReverseSimulator.reverse_pushes``; the results go to ``bench/results/reverse_continuous.json``.

Peer (discrete mode): the first converged Gathering candidate is solved again, alone, by
``scipy.optimize.minimize(method="SLSQP")`` on the same constraints with the same exact Jacobian,
from the same initial guess; the table gives both times and violations.

Usage:
    python bench/reverse.py [--tasks gathering sorting artmanip] [--goals 1] [--batch 8] [--max-iterations 100]
                            [--action-mode discrete|continuous] [--json PATH]

Writes bench/results/reverse.json next to this file.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

import numpy as np
import torch
from scipy.optimize import minimize

import rtg
from rtg.envs import decode_discrete
from rtg.machine import machine_info
from rtg.reverse import STATUS, PushTrajectory, ReverseSimulator, SQPOptions
from rtg.search import GAP_TOLERANCE, sample_pushes

CANDIDATES = 48  # per expansion in continuous mode, as in the discrete one


def within_tolerance(env, out) -> torch.Tensor:
    """Candidates whose replay lands within ``GAP_TOLERANCE`` from a valid push at an admissible
    predecessor: what ``beam_search(require_converged=False)`` may expand."""
    return out["push_valid"] & env.task.admissible(out["prev_state"]) & (out["gap"] <= GAP_TOLERANCE)


def expansion(task: str, goal_seeds: list[int], max_iterations: int, action_mode: str = "discrete") -> dict:
    """Every action (or 48 sampled pushes) of each goal state ``task.sample_goal_states(1, seed)``, in one call."""
    env = rtg.make_env(task, num_envs=1, seed=0, action_mode=action_mode)
    goal = torch.cat([env.task.sample_goal_states(1, torch.Generator().manual_seed(g)) for g in goal_seeds])
    rs = ReverseSimulator(env, SQPOptions(max_iterations=max_iterations))
    per_goal = env.num_actions if action_mode == "discrete" else CANDIDATES
    states = goal.repeat_interleave(per_goal, 0)
    if action_mode == "discrete":
        t0 = time.perf_counter()
        out = rs.reverse(states, torch.arange(env.num_actions).repeat(len(goal_seeds)))
    else:
        body, displacement = sample_pushes(states.shape[0], env, torch.Generator().manual_seed(goal_seeds[0]))
        t0 = time.perf_counter()
        out = rs.reverse_pushes(states, body, displacement)
    wall = time.perf_counter() - t0
    conv = out["converged"]
    counts = {name: int((out["status"] == i).sum()) for i, name in enumerate(STATUS)}
    med = lambda t: statistics.median(t.tolist()) if t.numel() else None
    return {
        "task": task, "action_mode": action_mode, "goal_seeds": goal_seeds, "candidates": states.shape[0],
        "wall_s": wall,
        "wall_s_per_expansion": wall / len(goal_seeds), "ms_per_candidate": 1e3 * wall / states.shape[0], **counts,
        "iterations_median": med(out["iterations"][conv].double()),
        "iterations_max": int(out["iterations"].max()),
        "violation_median": med(out["constraint_violation"][conv]),
        "gap_median": med(out["gap"][conv]), "gap_max": float(out["gap"][conv].max()) if conv.any() else None,
        "overlapping_predecessors": int(env.task.overlaps(out["prev_state"]).sum()),
        "inadmissible_converged": int((conv & ~env.task.admissible(out["prev_state"])).sum()),  # e.g. torn chains
        # what the beam search may expand with require_converged=False: valid, admissible, replayed within 0.02
        "replayed_within_tolerance": int(within_tolerance(env, out).sum()),
        "non_finite": bool(~torch.isfinite(out["prev_state"]).all()),
    }


def slsqp_peer(task: str = "gathering", goal_seed: int = 0) -> dict:
    """One converged candidate: our SQP alone vs SciPy's SLSQP on the same problem."""
    env = rtg.make_env(task, num_envs=1, seed=0)
    goal = env.task.sample_goal_states(1, torch.Generator().manual_seed(goal_seed))
    rs = ReverseSimulator(env)
    out = rs.reverse(goal.expand(env.num_actions, -1, -1).clone(), torch.arange(env.num_actions))
    action = int(out["converged"].nonzero()[0])
    state, act = goal, torch.tensor([action])
    t0 = time.perf_counter()
    ours = rs.reverse(state, act)
    ours_s = time.perf_counter() - t0
    body, angle = decode_discrete(act, env.sim.num_bodies - 1)
    disp = env.push_stride * torch.stack([torch.cos(angle), torch.sin(angle)], -1)
    problem = PushTrajectory(env.sim, state, disp, rs.substeps, body=body)
    v0, _, _ = rs.guess(problem, state, body)
    free = ~problem.pinned.flatten()
    rows = problem.rows.flatten()
    idx = torch.arange(1)

    def unpack(x):
        v = v0.clone().flatten()
        v[free] = torch.from_numpy(x)
        return v.reshape(v0.shape)

    g = rs.objective_gradient(problem).flatten()[free].numpy()  # the same linear objective as ours

    def fun(x):
        return float(g @ x)

    def cons(x):
        return problem.constraints(unpack(x), idx).flatten()[rows].numpy()

    def jac(x):
        j = problem.jacobians(unpack(x), idx)
        S, n = v0.shape[1], v0.shape[2]
        dense = torch.zeros(S * n, S * n, dtype=torch.float64)
        for k in range(S):
            dense[k * n:(k + 1) * n, k * n:(k + 1) * n] = j.own[0, k]
            if k:
                dense[k * n:(k + 1) * n, (k - 1) * n:k * n] = j.previous[0, k - 1]
        return dense[rows][:, free].numpy()

    x0 = v0.flatten()[free].numpy()
    t0 = time.perf_counter()
    res = minimize(fun, x0, jac=lambda x: g, method="SLSQP",
                   constraints=[{"type": "eq", "fun": cons, "jac": jac}], options={"maxiter": 500, "ftol": 1e-14})
    slsqp_s = time.perf_counter() - t0
    return {"task": task, "action": action, "ours_s": ours_s, "ours_violation": float(ours["constraint_violation"]),
            "ours_iterations": int(ours["iterations"]), "slsqp_s": slsqp_s,
            "slsqp_violation": float(np.abs(cons(res.x)).max()), "slsqp_iterations": int(res.nit),
            "slsqp_message": str(res.message), "speedup": slsqp_s / ours_s}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--tasks", nargs="+", default=list(rtg.TASKS), choices=rtg.TASKS)
    parser.add_argument("--goals", type=int, default=1, help="expansions timed one by one per task")
    parser.add_argument("--batch", type=int, default=8, help="expansions timed together in one call")
    parser.add_argument("--max-iterations", type=int, default=100)
    parser.add_argument("--action-mode", choices=rtg.envs.ACTION_MODES, default="discrete")
    parser.add_argument("--json", type=Path, default=None,
                        help="where to write the results (default bench/results/reverse[_continuous].json)")
    args = parser.parse_args()
    rows = []
    print(f"{args.action_mode} actions")
    print(f"{'task':>10} {'goals':>7} {'s / 48':>7} {'ms/cand':>8} {'conv':>5} {'infeas':>6} {'cap':>4} {'saddle':>6} {'missed':>6} "
          f"{'its med':>7} {'gap med':>9} {'overlap':>7} {'torn':>6} {'≤ 0.02':>6}")
    for task in args.tasks:
        expansion(task, [10_000], args.max_iterations, args.action_mode)  # warm-up, untimed
        runs = [[g] for g in range(args.goals)] + ([list(range(args.batch))] if args.batch > 1 else [])
        for seeds in runs:
            r = expansion(task, seeds, args.max_iterations, args.action_mode)
            rows.append(r)
            gap = "-" if r["gap_median"] is None else f"{r['gap_median']:.1e}"
            its = "-" if r["iterations_median"] is None else f"{r['iterations_median']:.0f}"
            goals = str(seeds[0]) if len(seeds) == 1 else f"{seeds[0]}-{seeds[-1]}"
            print(f"{task:>10} {goals:>7} {r['wall_s_per_expansion']:>7.2f} {r['ms_per_candidate']:>8.1f} "
                  f"{r['converged']:>5} {r['infeasible']:>6} {r['iteration_cap']:>4} {r['saddle']:>6} {r['shot_missed']:>6} {its:>7} {gap:>9} "
                  f"{r['overlapping_predecessors']:>7} {r['inadmissible_converged']:>6} "
                  f"{r['replayed_within_tolerance']:>6}", flush=True)
    command = (f"python bench/reverse.py --tasks {' '.join(args.tasks)} --goals {args.goals} --batch {args.batch} "
               f"--max-iterations {args.max_iterations} --action-mode {args.action_mode}")
    report = {"command": command, "machine": machine_info(), "results": rows}
    name = "reverse.json" if args.action_mode == "discrete" else "reverse_continuous.json"
    if args.action_mode == "discrete":
        report["slsqp_peer"] = peer = slsqp_peer()
        print(f"single candidate (gathering, action {peer['action']}): ours {peer['ours_s']:.2f} s, violation "
              f"{peer['ours_violation']:.1e}, {peer['ours_iterations']} its | SLSQP {peer['slsqp_s']:.2f} s, violation "
              f"{peer['slsqp_violation']:.1e}, {peer['slsqp_iterations']} its ({peer['slsqp_message']}) | "
              f"SLSQP / ours = {peer['speedup']:.1f}x", flush=True)
    out = args.json or Path(__file__).parent / "results" / name
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=2))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
