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

__all__ = ["BFloat16Hidden", "ObjectActor", "ObjectCritic", "ObjectQNetwork"]


class ObjectQNetwork(nn.Module):
    """``(..., 4 N)`` observations to ``(..., 8 N)`` push values, ordered as the discrete actions (8 i + j).

    Args:
        num_objects: N.
        width: hidden width of the per-object encoder and head.
        features: observation features per object.
        outputs: values per object (the 8 push directions; the TD3 networks below use the same body
            with other outputs).

    Example:
        >>> import torch
        >>> net = ObjectQNetwork(num_objects=6, width=32)
        >>> net(torch.randn(5, 24)).shape
        torch.Size([5, 48])
    """

    def __init__(self, num_objects: int, width: int = 256, features: int = 4, outputs: int = DIRECTIONS):
        super().__init__()
        if min(num_objects, width, features, outputs) < 1:
            raise ValueError(f"num_objects, width, features and outputs must be >= 1, got {num_objects}, {width}, "
                             f"{features}, {outputs}")
        self.num_objects, self.features = num_objects, features
        self.encoder = nn.Sequential(nn.Linear(features + num_objects, width), nn.ReLU(),
                                     nn.Linear(width, width), nn.ReLU())
        self.head = nn.Sequential(nn.Linear(3 * width, width), nn.ReLU(), nn.Linear(width, width), nn.ReLU(),
                                  nn.Linear(width, outputs))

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


class ObjectActor(nn.Module):
    """A TD3 actor for the continuous push that aims at objects: ``(..., 4 N)`` observations to
    ``(..., 4)`` actions ``(x, y, Δx, Δy)`` in the action box.

    Each object proposes, with weights shared by all objects (as :class:`ObjectQNetwork`), a push at
    itself and a score; the push is the proposal of the object that scores highest. A proposal is an
    approach: a direction (an angle), a lateral offset within ``±clearance`` of the line through the
    object's centre, and a length within ``travel`` (fractions of ``stride``, as the continuous RTG
    data's pushes, :func:`rtg.search.sample_pushes`); it starts ``clearance`` behind the centre along
    that line, so it never starts inside its own object. Both rule out no-op pushes (a start that
    overlaps a body simulates nothing, nor does a push of no length), which a TD3 actor otherwise
    learns near the goal, where a wrong push costs more than none (``results/README.md``). The
    choice is straight-through: its gradient reaches the scores as if the proposals were blended by a
    softmax over them, while the push itself is always one object's (a blend starts between objects,
    where a push touches nothing). A flat MLP must learn where the objects are before its pushes touch
    anything (a uniform continuous push moves an object on 11 % of Gathering's steps); this one aims
    at one from the first update.

    Args:
        num_objects: N.
        workspace, stride: the action box: starts within ±workspace, displacements within ±stride.
        clearance: per object (or one for all), how far from its centre its pushes start: its
            circumradius plus the pusher's (:func:`rtg.algos.make_td3` takes it from the scene).
        travel: ``(low, high)``, the push lengths as fractions of ``stride``, 0 < low <= high <= 1.
        width: hidden width.
        features: observation features per object (x, y first).

    Example:
        >>> import torch
        >>> actor = ObjectActor(num_objects=6, workspace=3.0, stride=2.0, clearance=0.8, width=32)
        >>> action = actor(torch.randn(5, 24))
        >>> action.shape, bool(action[:, 2:].norm(dim=-1).max() <= 2.0)
        (torch.Size([5, 4]), True)
    """

    def __init__(self, num_objects: int, workspace: float, stride: float, clearance=1.0,
                 travel: tuple[float, float] = (0.5, 1.0), width: int = 256, features: int = 4):
        super().__init__()
        clearance = torch.as_tensor(clearance, dtype=torch.float32).expand(num_objects).clone()
        if not (workspace > 0 and stride > 0 and bool((clearance > 0).all())):
            raise ValueError(f"workspace, stride and clearance must be > 0, got {workspace}, {stride}, {clearance}")
        if not 0 < travel[0] <= travel[1] <= 1:
            raise ValueError(f"travel must be (low, high) with 0 < low <= high <= 1, got {travel!r}")
        self.scene = ObjectQNetwork(num_objects, width, features, outputs=4)  # score, angle, offset, length
        self.workspace, self.stride, self.travel = float(workspace), float(stride), (float(travel[0]), float(travel[1]))
        self.register_buffer("clearance", clearance)

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        out = self.scene.output(self.scene.hidden(observation)).unflatten(-1, (self.scene.num_objects, 4))
        soft = torch.softmax(out[..., 0], -1)
        hard = F.one_hot(soft.argmax(-1), soft.shape[-1]).to(soft.dtype)
        weight = (hard + soft - soft.detach()).unsqueeze(-1)  # one-hot forward, the softmax's gradient backward
        centre = observation.unflatten(-1, (self.scene.num_objects, self.scene.features))[..., :2]
        toward = torch.stack([out[..., 1].cos(), out[..., 1].sin()], -1)  # the push direction
        across = torch.stack([-toward[..., 1], toward[..., 0]], -1)
        offset = (self.clearance * torch.tanh(out[..., 2])).unsqueeze(-1)
        start = centre - self.clearance.unsqueeze(-1) * toward + offset * across
        low, high = self.travel
        displacement = (self.stride * (low + (high - low) * torch.sigmoid(out[..., 3]))).unsqueeze(-1) * toward
        start, displacement = (weight * start).sum(-2), (weight * displacement).sum(-2)
        return torch.cat([start.clamp(-self.workspace, self.workspace), displacement], -1)


class ObjectCritic(nn.Module):
    """A TD3 critic for the continuous push that sees the push from each object: ``(observation (..., 4 N),
    action (..., 4))`` to ``(..., 1)`` values.

    Object i's features are extended by the push as it sees it (the start relative to its centre, and
    the displacement) and go through the :class:`ObjectQNetwork` body, weights shared by all objects;
    the value is the mean of one output per object. Whether a push touches an object, most of what its
    value depends on, is a function of that relative start, which a flat MLP over absolute coordinates
    must learn per slot.

    Example:
        >>> import torch
        >>> critic = ObjectCritic(num_objects=6, width=32)
        >>> critic(torch.randn(5, 24), torch.randn(5, 4)).shape
        torch.Size([5, 1])
    """

    def __init__(self, num_objects: int, width: int = 256, features: int = 4):
        super().__init__()
        self.features = features
        self.scene = ObjectQNetwork(num_objects, width, features + 4, outputs=1)

    def forward(self, observation: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        objects = observation.unflatten(-1, (self.scene.num_objects, self.features))
        start, displacement = action[..., None, :2], action[..., None, 2:].expand(*objects.shape[:-1], 2)
        seen = torch.cat([objects, start - objects[..., :2], displacement], -1).flatten(-2)
        return self.scene.output(self.scene.hidden(seen)).mean(-1, keepdim=True)
