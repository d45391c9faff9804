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
from rtg.sim import Simulator
from rtg.sim.push import aimed_body, object_starts, pusher_start_compiled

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

    Each object proposes, with weights shared by all objects (as :class:`ObjectQNetwork`), a push of
    itself: a direction (an angle) and a length within ``travel`` (fractions of ``stride``), starting
    where the discrete pushes and the continuous RTG data's start (the α rule of
    :func:`rtg.sim.pusher_start`: behind the object's centre, moved back until the pusher is clear of
    every body), so no proposal is a no-op (a start that overlaps a body simulates nothing, nor does a
    push of no length). The action is the proposal of the object that scores highest, and the actor
    step (:class:`rtg.algos.TD3Agent`) trains every proposal to raise the critic's value of it and
    every score to predict that value, so the choice is the critic's, amortised: P-DQN's maximum over
    a discrete choice with continuous parameters (Xiong et al., 2018) without evaluating the critic
    N times per action. Which object to push is a discrete choice, which the deterministic policy
    gradient does not learn (a straight-through softmax over the scores picked the data's object at
    one push from the goal less often than chance). The start's derivative turns it about the
    centre with the direction (its distance held).

    Args:
        num_objects: N.
        sim: the scene's simulator (its polygons place the starts).
        workspace, stride: the action box: starts within ±workspace, displacements within ±stride.
        travel: ``(low, high)``, the push lengths as fractions of ``stride``, 0 < low <= high <= 1.
        width: hidden width.
        features: observation features per object (x, y, cos θ, sin θ first).

    Example:
        >>> import torch, rtg
        >>> env = rtg.make_env("gathering", seed=0, action_mode="continuous")
        >>> actor = ObjectActor(6, env.sim, env.workspace, env.push_stride, width=32)
        >>> obs = env.reset()["observation"]  # (1, 24)
        >>> proposals, scores = actor.propose(obs)
        >>> proposals.shape, bool((actor(obs) == proposals[0, scores.argmax()]).all())
        (torch.Size([1, 6, 4]), True)
    """

    def __init__(self, num_objects: int, sim: Simulator, workspace: float, stride: float,
                 travel: tuple[float, float] = (0.5, 1.0), width: int = 256, features: int = 4):
        super().__init__()
        if sim.num_bodies != num_objects + 1:
            raise ValueError(f"sim must hold the pusher and num_objects={num_objects} bodies, got {sim.num_bodies}")
        if not (workspace > 0 and stride > 0):
            raise ValueError(f"workspace and stride must be > 0, got {workspace}, {stride}")
        if not 0 < travel[0] <= travel[1] <= 1:
            raise ValueError(f"travel must be (low, high) with 0 < low <= high <= 1, got {travel!r}")
        self.scene = ObjectQNetwork(num_objects, width, features, outputs=3)  # angle, length, score
        self.sim = sim
        self.workspace, self.stride, self.travel = float(workspace), float(stride), (float(travel[0]), float(travel[1]))

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        heads = self._heads(observation)
        return self._push(observation, heads, heads[2].argmax(-1))

    def push_of(self, observation: torch.Tensor, objects: torch.Tensor) -> torch.Tensor:
        """``(..., 4)``: the proposal of object ``objects (...)`` (0-based), as :meth:`propose` gives it."""
        return self._push(observation, self._heads(observation), objects)

    def propose(self, observation: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``(..., N, 4)`` pushes ``(x, y, Δx, Δy)``, one per object, differentiable in their directions and
        lengths, and ``(..., N)`` their scores."""
        toward, displacement, scores = self._heads(observation)
        state = self._state(observation)
        start = self._start(state[..., 1:, :2], object_starts(self.sim, state, toward), toward)
        return torch.cat([start, displacement], -1), scores

    def _heads(self, observation: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Each object's ``(..., N, 2)`` unit direction and displacement, and ``(..., N)`` score."""
        out = self.scene.output(self.scene.hidden(observation)).unflatten(-1, (self.scene.num_objects, 3))
        toward = torch.stack([out[..., 0].cos(), out[..., 0].sin()], -1)
        low, high = self.travel
        displacement = (self.stride * (low + (high - low) * torch.sigmoid(out[..., 1]))).unsqueeze(-1) * toward
        return toward, displacement, out[..., 2]

    def _push(self, observation: torch.Tensor, heads: tuple[torch.Tensor, torch.Tensor, torch.Tensor],
              objects: torch.Tensor) -> torch.Tensor:
        """The proposal of object ``objects`` from its ``heads``, only its start placed (the α rule is most of the
        cost of a proposal)."""
        toward, displacement, _ = heads

        def chosen(x: torch.Tensor) -> torch.Tensor:
            return x.gather(-2, objects[..., None, None].expand(*objects.shape, 1, x.shape[-1])).squeeze(-2)

        state = self._state(observation)
        toward = chosen(toward)
        placed = pusher_start_compiled(self.sim, state, objects + 1, toward)
        return torch.cat([self._start(chosen(state[..., 1:, :2]), placed, toward), chosen(displacement)], -1)

    def _start(self, centre: torch.Tensor, placed: torch.Tensor, toward: torch.Tensor) -> torch.Tensor:
        """The α-rule start ``placed`` of a push along ``toward`` of the object at ``centre``, with the
        derivative that turns it about the centre with the direction (its distance behind held)."""
        centre, placed = centre.to(toward.dtype), placed.to(toward.dtype)
        behind = ((placed - centre) * toward.detach()).sum(-1, keepdim=True)  # α (negative), held
        return (centre + behind * toward).clamp(-self.workspace, self.workspace)

    def aimed_object(self, observation: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """``(...)``: the object (0-based) that each push ``(..., 4)`` aims at (:func:`rtg.sim.push.aimed_body`)."""
        return aimed_body(self.sim, self._state(observation), action) - 1

    def _state(self, observation: torch.Tensor) -> torch.Tensor:
        """``(..., N + 1, 6)`` float64 states of the observed poses (the pusher's row and velocities zero)."""
        objects = observation.detach().unflatten(-1, (self.scene.num_objects, self.scene.features)).double()
        pose = torch.cat([objects[..., :2], torch.atan2(objects[..., 3], objects[..., 2]).unsqueeze(-1)], -1)
        return F.pad(pose, (0, 3, 1, 0))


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
