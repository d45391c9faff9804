"""Which end orientations can one discrete push produce? A bound on what the reverse simulator can find.

Each object of a task is pushed alone (every other body parked far away) by the env's own push
(α rule, stride, sub-steps) along ``--directions`` directions, from ``--angles`` start orientations
spread over a full turn. The push turns the object, so its end orientation is a function of the
start one; a reverse step asking for end orientation φ has a predecessor only if φ is in that
function's image: the union of its continuous pieces, between neighbouring start angles whose
end angles differ by less than ``--jump``, a larger step being bisected to tell a steep piece
from a true jump (where the contact slides past a corner; :func:`image_pieces`). Its measure is
reported as the fraction of the full turn (``reachable``), with the largest turn a push gives
(``max |Δθ|``) and the true jumps per direction.

In free space a predecessor with the right position always exists (translating a start translates
the push), so ``reachable`` is the fraction of random orientations that one push of that object can
end in: of the end states a beam search asks for, that fraction at most has a predecessor.

Usage:
    python bench/push_reachability.py [--task gathering] [--angles 2880] [--directions 8] [--jump 0.01]

Writes bench/results/push_reachability.json next to this file.
"""

from __future__ import annotations

import argparse
import functools
import json
import math
import time
from pathlib import Path

import torch

import rtg
from rtg.machine import machine_info
from rtg.sim.placement import PARKED


def end_angles(env, body: int, start_angles: torch.Tensor, *, angle: float) -> torch.Tensor:
    """End orientations of ``body`` pushed alone from each start orientation along ``angle``."""
    n = env.sim.num_bodies
    k = start_angles.numel()
    state = torch.zeros(k, n, 6, dtype=torch.float64)
    state[:, :, :2] = torch.tensor(PARKED, dtype=torch.float64) + 10.0 * torch.arange(1, n + 1)[:, None]
    state[:, 0, :2] = torch.tensor(PARKED, dtype=torch.float64)
    state[:, body, :2] = 0.0
    state[:, body, 2] = start_angles
    out = env.dynamics.discrete(state, torch.full((k,), body), torch.full((k,), angle, dtype=torch.float64))
    if not out.valid.all():
        raise RuntimeError("a push of an object alone was invalid")
    return out.state[:, body, 2]


def wrapped(a: torch.Tensor) -> torch.Tensor:
    return torch.atan2(torch.sin(a), torch.cos(a))


def image_pieces(push, start: torch.Tensor, end: torch.Tensor, jump: float, refine: int = 24
                 ) -> tuple[torch.Tensor, torch.Tensor, int]:
    """The image of the periodic map ``push``: start → end angle, as pieces (first end angle, signed span).

    Neighbouring samples whose end angles differ by less than ``jump`` are one continuous piece.
    A larger step is bisected ``refine`` times: the half with the smaller step is a piece, the
    other is bisected again; a step that stays above ``jump`` down to a start interval of
    2π / len(start) / 2**refine is a true jump (the contact slid past a corner). A jump smaller
    than ``jump`` passes for continuous, so the image is overestimated by at most ``jump`` per
    such jump. Returns the pieces and the number of true jumps.
    """
    lo_s, hi_s = start, torch.roll(start, -1)
    hi_s = torch.where(hi_s < lo_s, hi_s + 2 * math.pi, hi_s)
    lo_e, hi_e = end, torch.roll(end, -1)
    step = wrapped(hi_e - lo_e)
    smooth = step.abs() < jump
    firsts, spans = [lo_e[smooth]], [step[smooth]]
    lo_s, hi_s, lo_e, hi_e = lo_s[~smooth], hi_s[~smooth], lo_e[~smooth], hi_e[~smooth]
    for _ in range(refine if lo_s.numel() else 0):
        mid_s = (lo_s + hi_s) / 2
        mid_e = push(mid_s)
        left, right = wrapped(mid_e - lo_e), wrapped(hi_e - mid_e)
        go_left = left.abs() >= right.abs()  # bisect on the side of the larger step
        rest_first, rest_span = torch.where(go_left, mid_e, lo_e), torch.where(go_left, right, left)
        keep = rest_span.abs() < jump
        firsts.append(rest_first[keep])
        spans.append(rest_span[keep])
        lo_s, hi_s = torch.where(go_left, lo_s, mid_s), torch.where(go_left, mid_s, hi_s)
        lo_e, hi_e = torch.where(go_left, lo_e, mid_e), torch.where(go_left, mid_e, hi_e)
    step = wrapped(hi_e - lo_e)
    healed = step.abs() < jump
    firsts.append(lo_e[healed])
    spans.append(step[healed])
    return torch.cat(firsts), torch.cat(spans), int((~healed).sum())


def covered_fraction(firsts: torch.Tensor, spans: torch.Tensor, bins: int = 36000) -> float:
    """Fraction of the full turn that the pieces cover (in ``bins`` bins)."""
    lo = torch.remainder(torch.minimum(firsts, firsts + spans), 2 * math.pi)
    first = (lo / (2 * math.pi) * bins).long()
    count = (spans.abs() / (2 * math.pi) * bins).long() + 1
    grid = torch.zeros(bins, dtype=torch.bool)
    offsets = torch.arange(int(count.max()) if count.numel() else 0)
    cells = (first[:, None] + offsets[None]) % bins
    grid[cells[offsets[None] < count[:, None]]] = True
    return float(grid.double().mean())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", default="gathering")
    parser.add_argument("--angles", type=int, default=2880)
    parser.add_argument("--directions", type=int, default=8)
    parser.add_argument("--jump", type=float, default=0.01, help="end-angle step (rad) counted as a jump")
    args = parser.parse_args()
    env = rtg.make_env(args.task, seed=0)
    start = torch.arange(args.angles, dtype=torch.float64) / args.angles * 2 * math.pi
    rows, t0 = [], time.perf_counter()
    print(f"{'body':>4} {'reachable':>9} {'min':>6} {'max':>6} {'max |Δθ|':>9} {'jumps':>6}")
    for body in range(1, env.sim.num_bodies):
        fractions, turn, jumps = [], 0.0, 0
        for j in range(args.directions):
            push = functools.partial(end_angles, env, body, angle=2 * math.pi * j / args.directions)
            end = push(start)
            turn = max(turn, float(wrapped(end - start).abs().max()))
            firsts, spans, true_jumps = image_pieces(push, start, end, args.jump)
            fractions.append(covered_fraction(firsts, spans))
            jumps += true_jumps
        row = {"body": body, "reachable_mean": sum(fractions) / len(fractions), "reachable_min": min(fractions),
               "reachable_max": max(fractions), "max_turn_rad": turn, "jumps_per_direction": jumps / args.directions}
        rows.append(row)
        print(f"{body:>4} {row['reachable_mean']:>9.1%} {row['reachable_min']:>6.1%} {row['reachable_max']:>6.1%} "
              f"{turn:>9.2f} {row['jumps_per_direction']:>6.1f}")
    out = Path(__file__).parent / "results" / "push_reachability.json"
    out.parent.mkdir(exist_ok=True)
    out.write_text(json.dumps({
        "command": f"python bench/push_reachability.py --task {args.task} --angles {args.angles} "
                   f"--directions {args.directions} --jump {args.jump}",
        "machine": machine_info(), "wall_s": time.perf_counter() - t0, "results": rows}, indent=2))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
