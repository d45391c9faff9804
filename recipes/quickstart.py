"""Quickstart: a small RTG dataset for Gathering, RTG-DDQN vs vanilla DDQN on a small budget, a plot and a GIF.

    python recipes/quickstart.py [--transitions 3000] [--interactions 20000] [--out outputs/quickstart]

1. generates a small RTG dataset by beam search backwards from goal states (``recipes/generate.py``),
2. trains Double DQN with it (``--method rtg``) and without it (``--method vanilla``) for
   ``--interactions`` each (``recipes/train.py``; the paper trains for 350k), with the recipe's
   default learner, which learns within this budget: log Q and the object network of width 32
   (``--preset best``; the paper's MLP and TD loss, ``--preset paper``, need far more interactions,
   see results/archive/README.md),
3. plots both learning curves (``recipes/plot.py``) and renders one greedy episode of the RTG
   agent as a GIF.
Takes a few minutes on two CPU cores; every step resumes if interrupted.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
from pathlib import Path

import torch
from PIL import Image
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type

import rtg
from rtg.algos import TABLE2_GAMMA, make_dqn
from rtg.search import generate_dataset

sys.path.insert(0, str(Path(__file__).parent))
from train import Config, train  # noqa: E402  (the training recipe beside this file)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--transitions", type=int, default=3000)
    parser.add_argument("--interactions", type=int, default=20_000)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=Path("outputs/quickstart"))
    args = parser.parse_args()
    if args.transitions < 1 or args.interactions < 1000:
        parser.error("--transitions must be >= 1 and --interactions >= 1000")

    data = args.out / "data"
    meta = generate_dataset(data, "gathering", args.transitions, breadth=2, depth=8, pairs=4, seed=args.seed,
                            workers=min(2, os.cpu_count() or 1))  # two rounds at once, one core each
    print(f"RTG dataset: {meta['transitions']} transitions in {meta['wall_s']:.0f} s, "
          f"{meta['reward_fraction']:.1%} end in the goal")

    runs = args.out / "runs"
    for method in ("rtg", "vanilla"):
        cfg = Config(task="gathering", algo="ddqn", method=method, seed=args.seed, interactions=args.interactions,
                     eval_interval=args.interactions // 4, eval_episodes=50, learning_starts=1000,
                     dataset=str(data), out=str(runs))
        run = train(cfg)
        print(f"{method}-ddqn: {(run / 'metrics.csv').read_text().splitlines()[-1]}")
    subprocess.run([sys.executable, str(Path(__file__).parent / "plot.py"), "--runs", str(runs / "gathering")],
                   check=True)

    # one greedy episode of the RTG agent, rendered
    env = rtg.make_env("gathering", num_envs=1, seed=args.seed)
    ckpt = torch.load(runs / "gathering" / "rtg-ddqn" / f"seed{args.seed}" / "checkpoint.pt", weights_only=False)
    learner = ckpt["config"]  # (the options the run was trained with, the preset's filled in)
    agent = make_dqn(env, gamma=TABLE2_GAMMA["gathering"], double=True, precision=ckpt["precision"],
                     value_transform=learner["value_transform"], architecture=learner["network"],
                     num_cells=[int(h) for h in learner["hidden"].split(",")])
    agent.load_state_dict(ckpt["agent"])
    start = env.task.sample_initial_states(1, torch.Generator().manual_seed(args.seed + 7))
    td = env.reset(TensorDict({"state": start}, [1]), set_state=True)
    frames = [env.render(size=256)]
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        for _ in range(env.horizon):
            td = env.step(agent.qnet(td))["next"]
            frames.append(env.render(size=256))
            if td["done"].any():
                break
    gif = args.out / "rtg_policy.gif"
    images = [Image.fromarray(f) for f in frames]
    images[0].save(gif, save_all=True, append_images=images[1:], duration=400, loop=0)
    print(f"wrote {runs / 'gathering' / 'success_rate.png'} and {gif} "
          f"({'success' if bool(td['terminated'].any()) else 'no success'} in {len(frames) - 1} pushes)")


if __name__ == "__main__":
    main()
