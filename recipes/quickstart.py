"""Quickstart: a few random pushes in a six-object scene, printed as a table and drawn as a PNG strip.

    python recipes/quickstart.py [--pushes 6] [--seed 0] [--out outputs/quickstart]

(This is the package's main job at its current stage; it grows into RTG generation and training.)
"""

from __future__ import annotations

import argparse
import math
import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import torch  # noqa: E402

from rtg.sim import Simulator, mixed_scene, push, random_placements  # noqa: E402

COLORS = ["#444444", "#e6194b", "#3cb44b", "#4363d8", "#f58231", "#911eb4", "#42d4f4"]


def draw(ax, sim: Simulator, state: torch.Tensor, title: str) -> None:
    world = sim.world_vertices(state)
    for k in range(sim.num_bodies):
        pts = world[k][sim.scene.vertex_mask[k]].numpy()
        ax.fill(pts[:, 0], pts[:, 1], color=COLORS[k % len(COLORS)], alpha=0.9 if k else 0.6)
        if k:
            ax.text(*state[k, :2].tolist(), str(k), ha="center", va="center", color="white", fontsize=8)
    ax.set_xlim(-5, 5)
    ax.set_ylim(-5, 5)
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])
    ax.set_title(title, fontsize=8)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--pushes", type=int, default=6)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", type=Path, default=Path("outputs/quickstart"))
    args = parser.parse_args()
    if args.pushes < 1:
        parser.error(f"--pushes must be >= 1, got {args.pushes}")

    sim = Simulator(mixed_scene())
    gen = torch.Generator().manual_seed(args.seed)
    state = random_placements(sim, 1, gen, half_width=2.8)[0]
    frames = [(state, "start")]
    print(f"{'push':>4} {'object':>6} {'angle':>6} {'moved':>6} {'newton its':>10} {'ms':>7}")
    for k in range(args.pushes):
        body = int(torch.randint(1, sim.num_bodies, (1,), generator=gen))
        angle = 2 * math.pi * int(torch.randint(0, 8, (1,), generator=gen)) / 8
        t0 = time.perf_counter()
        out = push(sim, state, torch.tensor(body), torch.tensor(angle))
        ms = 1e3 * (time.perf_counter() - t0)
        moved = float((out.state[body, :2] - state[body, :2]).norm())
        print(f"{k + 1:>4} {body:>6} {math.degrees(angle):>5.0f}° {moved:>6.2f} {int(out.newton_iterations):>10} {ms:>7.1f}")
        state = out.state
        frames.append((state, f"push {k + 1}: object {body}, {math.degrees(angle):.0f}°"))

    fig, axes = plt.subplots(1, len(frames), figsize=(2.2 * len(frames), 2.4))
    for ax, (s, title) in zip(axes, frames):
        draw(ax, sim, s, title)
    args.out.mkdir(parents=True, exist_ok=True)
    path = args.out / "pushes.png"
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
