"""Scalar contact barriers on the squared distance ``s = d²``, each with value and two derivatives.

``ipc``: the clamped IPC barrier ``b(s) = -(s - ŝ)² ln(s / ŝ)`` for ``0 < s < ŝ`` and 0 beyond,
C² at ``ŝ = d̂²`` and exerting no force past the activation distance d̂ (Li et al. 2020).
``log``: the paper's plain barrier ``-log d = -½ ln s``, active at every distance (kept for the
ablation; it pushes every pair apart however far they are).
"""

from __future__ import annotations

import math

import numba as nb
import torch

__all__ = ["BARRIERS", "barrier", "barrier_compiled"]

BARRIERS = ("ipc", "log")


def barrier(s: torch.Tensor, s_hat: float, kind: str = "ipc") -> tuple[torch.Tensor, ...]:
    """Value, first and second derivative with respect to ``s`` of the chosen barrier.

    Args:
        s: squared distances, > 0.
        s_hat: squared activation distance ``d̂²`` (ignored by ``"log"``).
        kind: ``"ipc"`` or ``"log"``.

    Returns:
        ``(b, db/ds, d²b/ds²)``, each shaped like ``s``.

    Example:
        >>> import torch
        >>> b, d1, d2 = barrier(torch.tensor([0.5, 2.0]), s_hat=1.0)
        >>> [abs(t[1].item()) for t in (b, d1, d2)]   # inactive beyond s_hat
        [0.0, 0.0, 0.0]
        >>> bool(b[0] > 0 and d1[0] < 0 < d2[0])     # repulsive and convex inside
        True
    """
    if kind == "ipc":
        active = s < s_hat
        r = torch.where(active, s, torch.full_like(s, s_hat)) / s_hat  # s / ŝ, 1 where inactive
        log_r = torch.log(r)
        ds = s_hat - torch.where(active, s, torch.full_like(s, s_hat))  # ŝ - s, 0 where inactive
        value = -ds * ds * log_r + 0.0  # + 0.0 turns -0.0 into 0.0 beyond the activation distance
        d1 = ds * (2 * log_r + 1 - 1 / r)
        d2 = (1 / r) * (1 / r + 2) - 2 * log_r - 3
        return value, d1, torch.where(active, d2, torch.zeros_like(d2))
    if kind == "log":
        return -0.5 * torch.log(s), -0.5 / s, 0.5 / (s * s)
    raise ValueError(f"barrier must be one of {BARRIERS}, got {kind!r}")


@nb.njit(cache=True)
def barrier_compiled(s, s_hat):
    """The compiled ``ipc`` :func:`barrier` of one squared distance ``s``: ``(b, b', b'')``."""
    if s >= s_hat:
        return 0.0, 0.0, 0.0
    r = s / s_hat
    log_r = math.log(r)
    ds = s_hat - s
    return -ds * ds * log_r, ds * (2 * log_r + 1 - 1 / r), (1 / r) * (1 / r + 2) - 2 * log_r - 3
