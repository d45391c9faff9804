"""Training-loop benchmark: where the wall time of a ``recipes/train.py`` run goes, and its floor.

Runs the recipe itself (``train()``) for ``--interactions`` on a small RTG dataset, once per
learner, and reads the time of each phase of its loop from the run's metrics: policy, env step,
replay extend, sample, gradient step, priority update, evaluation and checkpoint. The per-interaction
costs are projected to a full run (``--budget``, 350k; one evaluation and checkpoint every 25k
interactions). Beside it, the floor of the gradient steps: the FLOPs of one Double DQN step
(forward and backward of the online network on the batch, and the online and target networks'
forwards on the next states, counted from every linear layer's shape) at the float32 matrix-product
throughput measured here on the network's own layer shapes.

Usage:
    python bench/train_loop.py [--interactions 6000] [--learners objects-log mlp-none]
    python bench/train_loop.py --learners objects-log objects-log:num_envs=8,hidden=128 objects-log:overlap=1

A learner is a name of ``LEARNERS``, optionally followed by ``:option=value,...`` overrides of the
recipe's options (``recipes/train.py --help``), so settings are compared side by side in one run.

Writes bench/results/train_loop.json next to this file.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib.util
import json
import statistics
import sys
import tempfile
import time
import typing
from pathlib import Path

import torch

import rtg
from rtg.algos import make_dqn
from rtg.machine import machine_info
from rtg.search import generate_dataset

ROOT = Path(__file__).resolve().parents[1]
LEARNERS = {"objects-log": {"preset": "best"},  # the recommended learner (recipes/train.py's PRESETS)
            "mlp-none": {"preset": "paper"}}  # the paper's Table 2
FORWARDS_PER_STEP = 5  # forward + backward (2 forwards' worth) on the batch, online and target forwards on next states


def recipe_module():
    """``recipes/train.py`` as a module."""
    spec = importlib.util.spec_from_file_location("train_recipe", ROOT / "recipes" / "train.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules["train_recipe"] = module
    spec.loader.exec_module(module)
    return module


def linear_shapes(agent, observation: torch.Tensor) -> list[tuple[int, int, int]]:
    """``(rows, in, out)`` of every linear layer in one forward of the Q network on ``observation``."""
    shapes = []
    hooks = [m.register_forward_hook(lambda m, args, out: shapes.append((args[0].numel() // m.in_features,
                                                                        m.in_features, m.out_features)))
             for m in agent.qnet.modules() if isinstance(m, torch.nn.Linear)]
    with torch.no_grad():
        agent.qnet(observation)
    for h in hooks:
        h.remove()
    return shapes


def learner_options(spec: str, config_type) -> dict:
    """``name[:option=value,...]`` to the recipe options of ``LEARNERS[name]`` with the overrides applied."""
    name, _, overrides = spec.partition(":")
    if name not in LEARNERS:
        raise ValueError(f"learner must be one of {tuple(LEARNERS)} (optionally ':option=value,...'), got {spec!r}")
    options = dict(LEARNERS[name])
    fields = {f.name: f.type for f in dataclasses.fields(config_type)}
    for item in filter(None, overrides.split(",")):
        key, _, value = item.partition("=")
        if key not in fields:
            raise ValueError(f"{key!r} in {spec!r} is not a recipe option; options: {sorted(fields)}")
        kind = fields[key] if isinstance(fields[key], type) else eval(fields[key])  # noqa: S307 (field annotations)
        kind = next(k for k in typing.get_args(kind) if k is not type(None)) if typing.get_args(kind) else kind
        if kind is bool and value not in ("0", "1", "false", "true"):
            raise ValueError(f"{key} in {spec!r} is a flag: 0 / 1 or false / true, got {value!r}")
        options[key] = value if kind is str else value in ("1", "true") if kind is bool else kind(value)
    return options


def matmul_gflops(shapes: list[tuple[int, int, int]], repeats: int = 20) -> float:
    """float32 GFLOP/s of the forward products of ``shapes`` (median of ``repeats``), as torch reaches them here."""
    mats = [(torch.randn(r, i), torch.randn(i, o)) for r, i, o in shapes]
    flops = sum(2 * r * i * o for r, i, o in shapes)
    times = []
    for _ in range(repeats + 2):
        t0 = time.perf_counter()
        for a, b in mats:
            a @ b
        times.append(time.perf_counter() - t0)
    return flops / statistics.median(times[2:]) / 1e9


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--interactions", type=int, default=6000, help="interactions timed per learner")
    parser.add_argument("--learning-starts", type=int, default=1000)
    parser.add_argument("--budget", type=int, default=350_000, help="the run the costs are projected to")
    parser.add_argument("--learners", nargs="+", default=list(LEARNERS),
                        help=f"names of {tuple(LEARNERS)}, each optionally with ':option=value,...'")
    parser.add_argument("--dataset", type=Path, default=None, help="an RTG dataset (default: a small one, generated)")
    args = parser.parse_args()
    if args.interactions <= args.learning_starts or args.budget < args.interactions:
        parser.error("--interactions must exceed --learning-starts, and --budget be >= --interactions")
    recipe = recipe_module()
    try:
        learners = {spec: learner_options(spec, recipe.Config) for spec in args.learners}
    except ValueError as error:
        parser.error(str(error))
    work = Path(tempfile.mkdtemp(prefix="train_loop_"))
    dataset = args.dataset or work / "data"
    if args.dataset is None:
        generate_dataset(dataset, "gathering", 3000, breadth=2, depth=8, pairs=4, progress=False, workers=2)

    rows = []
    for index, (name, options) in enumerate(learners.items()):
        cfg = recipe.Config(task="gathering", method="rtg", interactions=args.interactions,
                            learning_starts=args.learning_starts, eval_interval=args.interactions,
                            dataset=str(dataset), out=str(work / str(index)), precision="float32", **options)
        t0 = time.perf_counter()
        run = recipe.train(cfg)
        wall = time.perf_counter() - t0
        last = json.loads((run / "metrics.jsonl").read_text().splitlines()[-1])
        seconds = {phase: last[f"time_{phase}_s"] for phase in recipe.PHASES}
        steps = last["grad_steps"]
        evaluations = args.budget // 25_000  # the recipe's default evaluation interval
        full_steps = (args.budget - args.learning_starts) // cfg.train_frequency
        projected = {p: seconds[p] / args.interactions * args.budget for p in ("policy", "env", "extend")}
        projected |= {p: seconds[p] / steps * full_steps for p in ("sample", "grad", "priority")}
        projected |= {p: seconds[p] * evaluations for p in ("eval", "checkpoint")}
        env = rtg.make_env("gathering", num_envs=cfg.batch_size, seed=0)
        agent = make_dqn(env, 0.8, num_cells=[int(h) for h in cfg.hidden.split(",")], architecture=cfg.network,
                         value_transform=cfg.value_transform)
        shapes = linear_shapes(agent, env.reset()["observation"])
        gflop_step = FORWARDS_PER_STEP * sum(2 * r * i * o for r, i, o in shapes) / 1e9
        throughput = matmul_gflops(shapes)
        floor = full_steps * gflop_step / throughput
        row = {"learner": name, **options, "network": cfg.network, "value_transform": cfg.value_transform,
               "hidden": cfg.hidden, "timed_interactions": args.interactions, "timed_wall_s": wall,
               "grad_steps_timed": steps, "ms_per_grad_step": 1e3 * seconds["grad"] / steps,
               "seconds_timed": seconds, "projected_s": projected, "projected_total_s": sum(projected.values()),
               "gflop_per_grad_step": gflop_step, "matmul_gflops": throughput, "grad_floor_s": floor,
               "grad_over_floor": projected["grad"] / floor, "evaluations_projected": evaluations}
        rows.append(row)

    wide = max(len(row["learner"]) for row in rows)
    print(f"{'learner':>{wide}} " + " ".join(f"{p:>10}" for p in recipe.PHASES) + f" {'total min':>10} "
          f"{'GFLOP/step':>10} {'GFLOP/s':>8} {'floor min':>9} {'grad/floor':>10}")
    for row in rows:
        print(f"{row['learner']:>{wide}} " + " ".join(f"{row['projected_s'][p] / 60:>9.1f}m" for p in recipe.PHASES)
              + f" {row['projected_total_s'] / 60:>10.1f} {row['gflop_per_grad_step']:>10.2f} "
              f"{row['matmul_gflops']:>8.0f} {row['grad_floor_s'] / 60:>9.1f} {row['grad_over_floor']:>10.2f}")
    print(f"(minutes per {args.budget:,}-interaction run, projected from {args.interactions:,} timed interactions; "
          "evaluation and checkpoint at this buffer size)")
    out = Path(__file__).parent / "results" / "train_loop.json"
    out.write_text(json.dumps({"command": "python bench/train_loop.py " + " ".join(sys.argv[1:]),
                               "machine": machine_info(), "budget": args.budget, "rows": rows}, indent=1) + "\n")
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
