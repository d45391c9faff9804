"""The DQN / Double DQN loss on plain tensors: TorchRL's losses without their per-call TensorDict work.

:class:`torchrl.objectives.DQNLoss` (and :class:`~rtg.algos.dqn.LogValueDQNLoss`) run the Q network
three times per batch, each call inside a parameter swap (``to_module``) and a TensorDict module
that writes actions and chosen values back; with ``step_mdp``, clones and key lookups that Python
work outweighs the matrix products of a narrow network (``bench/train_step.py`` times both paths).
:class:`QStep` computes the same loss, TD errors and gradients from the same parameters: the
online network is the loss's own module (its parameters are the loss's), and the target network is
a copy of it whose tensors are bound, once, to the loss's target parameters, so TorchRL's
:class:`~torchrl.objectives.HardUpdate` and ``load_state_dict`` reach it in place. The TorchRL
losses stay the reference its tests compare with.
"""

from __future__ import annotations

import copy
import math

import torch
from tensordict import TensorDictBase
from torchrl.objectives import DQNLoss
from torchrl.objectives.utils import distance_loss

__all__ = ["QStep", "log_value_target", "start_at_floor"]

RETURN_BOUND_KEY = "return_lower_bound"


def log_value_target(reward: torch.Tensor, alive: torch.Tensor, u_next: torch.Tensor, gamma: float,
                     log_floor: float, log_ceiling: float, bound: torch.Tensor | None = None) -> torch.Tensor:
    """``log(r + γ alive exp(u_next))``, raised to ``bound`` (a return known to be reachable) and kept in
    ``[log_floor, log_ceiling]``: the target of :class:`~rtg.algos.dqn.LogValueDQNLoss`."""
    q_target = reward + gamma * alive * u_next.exp()
    if bound is not None:
        q_target = torch.maximum(q_target, bound.to(q_target.dtype))
    return q_target.clamp_min(math.exp(log_floor)).log().clamp_max(log_ceiling)


def start_at_floor(net: torch.nn.Module, log_floor: float) -> None:
    """Set the bias of ``net``'s last linear layer to ``log_floor``: a log-value network starts pessimistic,
    as Q = 0 does, and its values rise from the reward, one push per backup."""
    with torch.no_grad():
        [m for m in net.modules() if isinstance(m, torch.nn.Linear)][-1].bias.fill_(log_floor)


class QStep:
    """``loss, |δ| = step(batch)``: the loss of a :class:`~torchrl.objectives.DQNLoss` (TD(0), double or
    not) or :class:`~rtg.algos.dqn.LogValueDQNLoss` on a replay batch, differentiable in the online
    parameters, computed on the batch's tensors directly.

    Args:
        loss: the TorchRL loss whose parameters, target parameters and settings the step uses.

    Example:
        >>> import torch, rtg
        >>> from rtg.algos import make_dqn
        >>> env = rtg.make_env("gathering", num_envs=4, seed=0)
        >>> agent = make_dqn(env, gamma=0.8, num_cells=(16,), value_transform="log")
        >>> td = env.reset()
        >>> td["action"] = torch.zeros(4, dtype=torch.long)
        >>> loss, td_error = QStep(agent.loss)(env.step(td))
        >>> td_error.shape
        torch.Size([4])
    """

    def __init__(self, loss: DQNLoss):
        if not isinstance(loss, DQNLoss):
            raise TypeError(f"loss must be a torchrl DQNLoss (or LogValueDQNLoss), got {type(loss).__name__}")
        self.net = loss.value_network.module[0].module  # QValueActor -> TensorDictModule -> the network
        self.target = copy.deepcopy(self.net).requires_grad_(False)
        loss.target_value_network_params["module", "0", "module"].to_module(self.target)
        self.log = hasattr(loss, "log_floor")  # a LogValueDQNLoss
        self.double = bool(loss.double_dqn)
        self.loss_function = loss.loss_function
        self.gamma = float(loss.gamma if self.log else loss.value_estimator.gamma)
        self.log_floor, self.log_ceiling = (loss.log_floor, loss.log_ceiling) if self.log else (0.0, 0.0)

    def __call__(self, batch: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
        """The scalar loss and each row's TD error |δ| (detached), for ``batch`` of B rows."""
        q_all = self.net(batch["observation"])
        q = q_all.gather(-1, batch["action"].reshape(-1, 1))[:, 0]
        with torch.no_grad():
            next_obs = batch["next", "observation"]
            target_all = self.target(next_obs)
            if self.double:
                next_value = target_all.gather(-1, self.net(next_obs).argmax(-1, keepdim=True))[:, 0]
            else:
                next_value = target_all.amax(-1)
            reward = batch["next", "reward"].reshape(-1)
            alive = ~batch["next", "terminated"].reshape(-1)
            if self.log:
                bound = batch.get(RETURN_BOUND_KEY, None)
                target = log_value_target(reward, alive, next_value, self.gamma, self.log_floor, self.log_ceiling,
                                          None if bound is None else bound.reshape(-1))
            else:
                target = reward + self.gamma * alive.int() * next_value
        per_row = distance_loss(q, target, self.loss_function)
        weights = batch.get("priority_weight", None)
        if weights is None:
            loss = per_row.mean()
        elif self.log:  # (LogValueDQNLoss: the weighted mean over rows)
            loss = (per_row * weights.reshape(-1)).mean()
        else:  # (TorchRL: normalised by the weights' sum)
            weights = weights.reshape(-1)
            loss = (per_row * weights).sum() / weights.sum()
        return loss, (q - target).detach().abs()
