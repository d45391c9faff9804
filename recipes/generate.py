"""Generate an RTG dataset: beam search backwards from goal states (paper §4.3, Algorithm 1).

    python recipes/generate.py --task gathering --transitions 49144 --out data/gathering

Rounds of ``--pairs`` (goal, target initial state) pairs are searched and written as shards;
round r uses seed (``--seed``, r), so the dataset is reproducible, and rerunning the command
after an interruption resumes after the last finished round (a larger ``--transitions``
extends it). Writes under ``--out``: ``metadata.json`` (config, counts, statistics),
``shards/``, ``summary.txt``, ``replay_gap.png`` (the replay-gap histogram, paper Fig. 16) and
``trajectory.png`` / ``trajectory.gif`` (the deepest generated chain, played forward into the goal).
``--action-mode continuous`` generates data for the TD3 variant: each node is expanded into
``--candidates`` sampled pushes (x, y, Δx, Δy) instead of the 48 discrete actions. ``--workers 2``
searches two rounds at once, one single-threaded process each (what a 2-core machine does best).
``--backend ray`` makes each round a Ray task instead: on a local Ray of ``--num-cpus`` CPUs, or on
the cluster at ``--address`` (after ``ray start --head`` there); the dataset is the same.
ArtManip's chain shots are focused on the candidates that start closer to the target
(``--focus-shots``, the default), which leaves fewer genuine predecessors per node; its dataset's
command is ``recipes/reproduce.py``'s ``DATASETS`` (what each dataset cost: ``results/README.md``).
"""

from __future__ import annotations

import argparse
import inspect
from pathlib import Path

import rtg
from rtg.search import load_dataset
from rtg.search.figures import chain, save_chain, save_gap_histogram
from rtg.search.generate import GENERATION_BACKENDS, generate_dataset, summary_table


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", choices=rtg.TASKS, default="gathering")
    parser.add_argument("--transitions", type=int, default=49144, help="stop once the dataset holds this many")
    parser.add_argument("--out", type=Path, default=Path("data/gathering"))
    default = {k: v.default for k, v in inspect.signature(generate_dataset).parameters.items()}
    parser.add_argument("--breadth", type=int, default=default["breadth"], help="B: nodes kept per pair and depth")
    parser.add_argument("--depth", type=int, default=default["depth"], help="d_max: reverse steps at most")
    parser.add_argument("--min-improvement", type=float, default=default["min_improvement"],
                        help="δr: a pair stops below this gain")
    parser.add_argument("--gap-tolerance", type=float, default=default["gap_tolerance"],
                        help="replay gap within which a predecessor is a node")
    parser.add_argument("--patience", type=int, default=default["patience"],
                        help="stale depths in a row before a pair stops (1: Algorithm 1)")
    parser.add_argument("--pairs", type=int, default=default["pairs"], help="pairs searched together in one round")
    parser.add_argument("--seed", type=int, default=default["seed"])
    parser.add_argument("--workers", type=int, default=default["workers"],
                        help="rounds searched at once, one single-threaded process each (2 on this 2-core machine)")
    parser.add_argument("--backend", choices=GENERATION_BACKENDS, default="processes",
                        help="ray: each round a Ray task (pip install -e '.[ray]')")
    parser.add_argument("--address", help="ray: the cluster to run on (e.g. auto, or host:6379); default a local Ray")
    parser.add_argument("--num-cpus", type=int,
                        help="ray: rounds at once (default: --workers on a local Ray, every CPU of a cluster)")
    parser.add_argument("--action-mode", choices=rtg.envs.ACTION_MODES, default=default["action_mode"])
    parser.add_argument("--candidates", type=int, default=default["candidates"],
                        help="continuous: sampled pushes per node")
    parser.add_argument("--require-converged", action=argparse.BooleanOptionalAction,
                        default=default["require_converged"],
                        help="expand only candidates the SQP certified (default: the replay gap alone decides)")
    parser.add_argument("--focus-shots", action=argparse.BooleanOptionalAction, default=default["focus_shots"],
                        help="hinged scenes: the full chain shot only for candidates that start closer to the target")
    args = parser.parse_args()
    workers = args.workers
    if args.backend == "ray":
        from rtg.distributed import connect

        if args.num_cpus is not None and args.num_cpus < 1:
            parser.error(f"--num-cpus must be >= 1, got {args.num_cpus}")
        cpus = connect(args.address, args.num_cpus or (None if args.address else workers))
        workers = args.num_cpus or cpus
    elif args.address or args.num_cpus:
        parser.error("--address and --num-cpus need --backend ray")
    try:
        meta = generate_dataset(args.out, args.task, args.transitions, args.breadth, args.depth, args.min_improvement,
                                args.gap_tolerance, args.pairs, args.seed, patience=args.patience, workers=workers,
                                action_mode=args.action_mode, candidates=args.candidates,
                                require_converged=args.require_converged, focus_shots=args.focus_shots,
                                backend=args.backend)
    except (ValueError, RuntimeError, PermissionError) as err:
        parser.error(str(err))
    text = summary_table(meta)
    (args.out / "summary.txt").write_text(text)
    print(text)
    data = load_dataset(args.out, args.task, args.action_mode)
    save_gap_histogram(data, args.out / "replay_gap.png", args.gap_tolerance)
    env = rtg.make_env(args.task)
    save_chain(env.task, chain(data, args.gap_tolerance), args.out / "trajectory")
    print(f"wrote {args.out}/metadata.json, summary.txt, replay_gap.png, trajectory.png/.gif")


if __name__ == "__main__":
    main()
