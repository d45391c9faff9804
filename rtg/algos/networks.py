"""An object-centric Q network: one shared per-object head scores the 8 pushes of each object.

A push of object i is scored from object i's own features and a summary of all objects, with the
same weights for every object (Deep Sets, Zaheer et al., 2017): what the paper's flat MLP must
learn once per object slot, this network learns once. Each object's features are its observation
``(x, y, cos θ, sin θ)`` and a one-hot of its slot, so objects that differ (Sorting's labels,
ArtManip's links) stay distinguishable.
"""

from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F

from rtg.envs.dynamics import DIRECTIONS

__all__ = ["ObjectQNetwork"]


class ObjectQNetwork(nn.Module):
    """``(..., 4 N)`` observations to ``(..., 8 N)`` push values, ordered as the discrete actions (8 i + j).

    Args:
        num_objects: N.
        width: hidden width of the per-object encoder and head.
        features: observation features per object.

    Example:
        >>> import torch
        >>> net = ObjectQNetwork(num_objects=6, width=32)
        >>> net(torch.randn(5, 24)).shape
        torch.Size([5, 48])
    """

    def __init__(self, num_objects: int, width: int = 256, features: int = 4):
        super().__init__()
        if num_objects < 1 or width < 1 or features < 1:
            raise ValueError(f"num_objects, width and features must be >= 1, got {num_objects}, {width}, {features}")
        self.num_objects, self.features = num_objects, features
        self.register_buffer("slots", torch.eye(num_objects))
        self.encoder = nn.Sequential(nn.Linear(features + num_objects, width), nn.ReLU(),
                                     nn.Linear(width, width), nn.ReLU())
        self.head = nn.Sequential(nn.Linear(3 * width, width), nn.ReLU(), nn.Linear(width, width), nn.ReLU(),
                                  nn.Linear(width, DIRECTIONS))

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        objects = observation.unflatten(-1, (self.num_objects, self.features))
        slots = self.slots.expand(*objects.shape[:-1], self.num_objects)
        h = self.encoder(torch.cat([objects, slots], -1))  # (..., N, width)
        context = torch.cat([h.mean(-2), h.amax(-2)], -1)  # (..., 2 width): the whole scene
        # The head's first layer on [h_i, context] is W_h h_i + W_c context + b; the context term is
        # taken once per scene instead of once per object (1.4x faster forward + backward at N = 6).
        join, width = self.head[0], h.shape[-1]
        scene = F.linear(context, join.weight[:, width:], join.bias).unsqueeze(-2)
        q = self.head[1:](F.linear(h, join.weight[:, :width]) + scene)
        return q.flatten(-2)  # (..., N · 8): object i's direction j at 8 i + j
