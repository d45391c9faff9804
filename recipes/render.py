"""Render a random-policy rollout of a task as a GIF (objects, labels, pusher and goal regions).

    python recipes/render.py --task gathering [--steps 20] [--seed 0] [--size 256] [--out outputs/render]

Writes ``<out>/<task>.gif`` (and prints where). Episodes that end are reset, as a collector would.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch
from PIL import Image

import rtg


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", choices=rtg.TASKS, default="gathering")
    parser.add_argument("--steps", type=int, default=20)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--size", type=int, default=256)
    parser.add_argument("--fps", type=float, default=3.0)
    parser.add_argument("--out", type=Path, default=Path("outputs/render"))
    args = parser.parse_args()
    if args.steps < 1:
        parser.error(f"--steps must be >= 1, got {args.steps}")

    env = rtg.make_env(args.task, num_envs=1, seed=args.seed)
    gen = torch.Generator().manual_seed(args.seed)
    td = env.reset()
    frames = [env.render(size=args.size)]
    for _ in range(args.steps):
        td["action"] = torch.randint(env.num_actions, (1,), generator=gen)
        td = env.step(td)["next"]
        frames.append(env.render(size=args.size))
        if td["done"].any():
            td = env.reset()
            frames.append(env.render(size=args.size))

    args.out.mkdir(parents=True, exist_ok=True)
    path = args.out / f"{args.task}.gif"
    images = [Image.fromarray(f) for f in frames]
    images[0].save(path, save_all=True, append_images=images[1:], duration=int(1000 / args.fps), loop=0)
    print(f"wrote {path} ({len(frames)} frames)")


if __name__ == "__main__":
    main()
