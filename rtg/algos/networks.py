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

__all__ = ["BFloat16Hidden", "ObjectQNetwork"]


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
        self.encoder = nn.Sequential(nn.Linear(features + num_objects, width), nn.ReLU(),
                                     nn.Linear(width, width), nn.ReLU())
        self.head = nn.Sequential(nn.Linear(3 * width, width), nn.ReLU(), nn.Linear(width, width), nn.ReLU(),
                                  nn.Linear(width, DIRECTIONS))

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        return self.output(self.hidden(observation))

    def output(self, hidden: torch.Tensor) -> torch.Tensor:
        """The last layer: ``(..., N, width)`` hidden features to ``(..., 8 N)`` push values."""
        return self.head[-1](hidden).flatten(-2)  # object i's direction j at 8 i + j

    def hidden(self, observation: torch.Tensor) -> torch.Tensor:
        """``(..., N, width)`` features of each object's pushes, before the last layer."""
        objects = observation.unflatten(-1, (self.num_objects, self.features))
        # The encoder's first layer on [x_i, one-hot(i)] is W_x x_i + W_s[:, i] + b: slot i's column of W_s is
        # a bias of its own, added instead of concatenating and multiplying one-hots.
        embed = self.encoder[0]
        first = F.linear(objects, embed.weight[:, :self.features], embed.bias) + embed.weight[:, self.features:].T
        h = self.encoder[1:](first)  # (..., N, width)
        context = torch.cat([h.mean(-2), h.amax(-2)], -1)  # (..., 2 width): the whole scene
        # The head's first layer on [h_i, context] is W_h h_i + W_c context + b; the context term is
        # taken once per scene instead of once per object (1.4x faster forward + backward at N = 6).
        join, width = self.head[0], h.shape[-1]
        scene = F.linear(context, join.weight[:, width:], join.bias).unsqueeze(-2)
        return self.head[1:-1](F.linear(h, join.weight[:, :width]) + scene)


class BFloat16Hidden(nn.Module):
    """A Q network whose hidden layers run in bfloat16 (autocast) and whose last layer runs in float32.

    The parameters stay float32 (autocast casts them per matrix product, and their gradients
    accumulate in float32); only the hidden activations are rounded to bfloat16's 8-bit mantissa.
    The values come out of a float32 layer, so they keep float32 resolution: a log-Q of −13 is
    represented to ~1e-6, where bfloat16 would round it to 0.06, a quarter of the action gap
    log 0.8 = −0.22. On this project's CPU (AMX) a gradient step is about 1.4× faster
    (``bench/train_step.py``).

    Args:
        net: an :class:`ObjectQNetwork`, or an ``nn.Sequential`` whose last module is its output layer
            (as TorchRL's ``MLP``).

    Example:
        >>> import torch
        >>> net = BFloat16Hidden(ObjectQNetwork(num_objects=6, width=32))
        >>> net(torch.randn(5, 24)).dtype
        torch.float32
    """

    def __init__(self, net: nn.Module):
        super().__init__()
        if not isinstance(net, (ObjectQNetwork, nn.Sequential)):
            raise TypeError(f"net must be an ObjectQNetwork or an nn.Sequential, got {type(net).__name__}")
        self.net = net

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        if isinstance(self.net, ObjectQNetwork):
            hidden, output = self.net.hidden, self.net.output
        else:  # a Sequential: every layer but the last (slicing would rebuild a TorchRL MLP through its constructor)
            *layers, output = self.net
            hidden = nn.Sequential(*layers)
        with torch.autocast(observation.device.type, dtype=torch.bfloat16):
            h = hidden(observation)
        return output(h.float())
