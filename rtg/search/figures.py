"""Figures of a generated dataset: the replay-gap histogram (paper Fig. 16) and a generated chain."""

from __future__ import annotations

from pathlib import Path

import torch
from tensordict import TensorDict

from rtg.envs.render import render_state
from rtg.envs.tasks import Task
from rtg.search.beam import GAP_TOLERANCE, genuine

__all__ = ["chain", "save_chain", "save_gap_histogram"]


def chain(data: TensorDict, gap_tolerance: float = GAP_TOLERANCE) -> torch.Tensor:
    """States ``(d + 1, N, 6)`` of the deepest chain in ``data``, in forward order, ending in the goal.

    Starts from the best-ranked genuine predecessor (:func:`rtg.search.genuine`) at the
    largest depth and follows ``parent`` to depth 1; each state goes to the next by a true
    transition whose replay lands within the tolerance of it.
    """
    good = genuine(data, gap_tolerance)
    if not good.any():
        raise ValueError("data holds no genuine predecessor (rtg.search.genuine: a replay within the gap "
                         "tolerance, and converged where the search required it)")
    depth = torch.where(good, data["depth"], 0)
    deepest = (depth == depth.max()).nonzero().squeeze(-1)
    row = int(deepest[data["rank"][deepest].argmin()])
    states = []
    while row >= 0:
        states.append(data["state"][row])
        last = row
        row = int(data["parent"][row])
    states.append(data["next", "state"][last])
    return torch.stack(states)


def save_chain(task: Task, states: torch.Tensor, path: Path, size: int = 192, fps: float = 2.0) -> None:
    """Write ``path.png`` (a strip of the states) and ``path.gif`` (the states as frames)."""
    from PIL import Image

    frames = [Image.fromarray(render_state(task, s, size=size)) for s in states]
    strip = Image.new("RGB", (size * len(frames), size), "white")
    for k, f in enumerate(frames):
        strip.paste(f, (k * size, 0))
    path = Path(path)
    strip.save(path.with_suffix(".png"))
    frames[0].save(path.with_suffix(".gif"), save_all=True, append_images=frames[1:], duration=int(1000 / fps), loop=0)


def save_gap_histogram(data: TensorDict, path: Path, tolerance: float) -> None:
    """Histogram of the replay gaps of converged candidates (log scale), with the tolerance marked."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    gap = data["gap"][data["converged"]].double().clamp_min(1e-12)
    fig, ax = plt.subplots(figsize=(6, 3.5))
    ax.hist(gap.log10().numpy(), bins=60, color="#4477aa")
    ax.axvline(torch.tensor(tolerance).log10().item(), color="#cc3311", ls="--", label=f"tolerance {tolerance}")
    ax.set_xlabel("log10 replay gap (mean object-centre distance)")
    ax.set_ylabel("converged reverse steps")
    ax.set_title(f"{gap.numel()} converged reverse steps; median {gap.median().item():.1e}")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
