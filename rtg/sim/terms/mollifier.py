"""IPC's C¹ friction mollifier ``f0`` (Li et al. 2020, eq. 14), with its first two derivatives."""

from __future__ import annotations

import numba as nb
import torch

__all__ = ["friction_mollifier", "friction_mollifier_compiled"]


def friction_mollifier(y: torch.Tensor, eps: float) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``f0(y)``, ``f0'(y)`` and ``f0''(y)`` for slip magnitudes ``y >= 0``.

    ``f0(y) = -y³/(3ε²) + y²/ε + ε/3`` below ``ε`` and ``y`` above, so the friction force
    ``μλ f0'(y)`` rises smoothly from 0 to the Coulomb bound ``μλ`` over a slip of ``ε``.

    Example:
        >>> import torch
        >>> [round(float(t), 6) for t in friction_mollifier(torch.tensor(2.0), eps=1.0)]
        [2.0, 1.0, 0.0]
    """
    inside = y < eps
    yc = torch.clamp(y, max=eps)
    f0 = torch.where(inside, -yc**3 / (3 * eps**2) + yc**2 / eps + eps / 3, y)
    f1 = torch.where(inside, yc / eps * (2 - yc / eps), torch.ones_like(y))
    f2 = torch.where(inside, 2 / eps * (1 - yc / eps), torch.zeros_like(y))
    return f0, f1, f2


@nb.njit(cache=True)
def friction_mollifier_compiled(y, eps):
    """The compiled :func:`friction_mollifier` of one slip magnitude ``y``: ``(f0, f0', f0'')``."""
    if y < eps:
        return -y**3 / (3 * eps**2) + y**2 / eps + eps / 3, y / eps * (2 - y / eps), 2 / eps * (1 - y / eps)
    return y, 1.0, 0.0
