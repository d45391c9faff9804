"""Offline baselines on the RTG data (paper Table 1): behaviour cloning and discrete CQL.

Neither touches the env while training. BC fits the actions of the *demonstrations*, the RTG
transitions that lie on a chain into the goal (:func:`rtg.search.genuine` rows: each
such transition's successor is a kept beam node, whose own transition is again one of them); CQL
(Kumar et al., 2020) learns from every RTG transition with TorchRL's ``DiscreteCQLLoss``.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from tensordict import TensorDict
from torchrl.modules import QValueActor
from torchrl.objectives import DiscreteCQLLoss, HardUpdate, ValueEstimators

from rtg.algos.dqn import DQNAgent, q_network
from rtg.envs.push_env import PushEnv
from rtg.search.beam import GAP_TOLERANCE, genuine

__all__ = ["BCAgent", "demonstrations", "make_bc", "make_cql"]


def demonstrations(data: TensorDict, gap_tolerance: float = GAP_TOLERANCE) -> TensorDict:
    """The rows of an RTG dataset that lie on a chain into the goal (:func:`rtg.search.genuine`).

    Raises:
        ValueError: if there is none.
    """
    good = genuine(data, gap_tolerance)
    if not good.any():
        raise ValueError("the dataset holds no genuine predecessor (converged, replay within the gap tolerance)")
    return data[good]


@dataclass
class BCAgent:
    """A softmax policy over the discrete pushes, fitted by cross-entropy; ``greedy`` takes its mode."""

    qnet: QValueActor  # its action values are the policy's logits
    optimizer: torch.optim.Optimizer

    @property
    def greedy(self) -> QValueActor:
        return self.qnet

    def update(self, batch: TensorDict) -> float:
        """One gradient step of ``−log π(a | s)`` on ``batch`` (writes no priorities: sampling stays uniform)."""
        logits = self.qnet(batch.select("observation"))["action_value"]
        loss = F.cross_entropy(logits, batch["action"])
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.optimizer.step()
        return float(loss.detach())

    def state_dict(self) -> dict:
        return {"qnet": self.qnet.state_dict(), "optimizer": self.optimizer.state_dict()}

    def load_state_dict(self, state: dict) -> None:
        self.qnet.load_state_dict(state["qnet"])
        self.optimizer.load_state_dict(state["optimizer"])


def make_bc(env: PushEnv, lr: float = 5e-5, num_cells=(512, 512, 128)) -> BCAgent:
    """A behaviour-cloning agent with the Q network's architecture.

    Example:
        >>> import rtg
        >>> env = rtg.make_env("gathering", num_envs=2, seed=0)
        >>> agent = make_bc(env, num_cells=(32,))
        >>> agent.greedy(env.reset())["action"].shape
        torch.Size([2])
    """
    qnet = q_network(env, num_cells)
    return BCAgent(qnet, torch.optim.Adam(qnet.parameters(), lr=lr))


def make_cql(env: PushEnv, gamma: float, lr: float = 5e-5, num_cells=(512, 512, 128),
             target_update_interval: int = 2_500) -> DQNAgent:
    """A discrete CQL agent (``DiscreteCQLLoss``: TD(0) loss plus the CQL regulariser, hard target updates).

    Its ``policy`` (ε-greedy) is never used for training, which is offline.

    Example:
        >>> import rtg
        >>> env = rtg.make_env("gathering", num_envs=2, seed=0)
        >>> agent = make_cql(env, gamma=0.8, num_cells=(32,))
        >>> agent.greedy(env.reset())["action"].shape
        torch.Size([2])
    """
    if not 0.0 <= gamma < 1.0:
        raise ValueError(f"gamma must be in [0, 1), got {gamma}")
    qnet = q_network(env, num_cells)
    loss = DiscreteCQLLoss(qnet, loss_function="l2", delay_value=True)
    loss.make_value_estimator(ValueEstimators.TD0, gamma=gamma)
    return DQNAgent.assemble(env, qnet, loss, HardUpdate(loss, value_network_update_interval=target_update_interval),
                             lr)
