"""DQN and Double DQN (Mnih et al., 2015; van Hasselt et al., 2016) from TorchRL parts.

:func:`make_dqn` assembles the Q network (MLP [512, 512, 128] of the paper's Table 2), its
ε-greedy exploration, :class:`torchrl.objectives.DQNLoss` with a TD(0) target (double or not) and
the hard target update, into a :class:`DQNAgent` with one :meth:`DQNAgent.update` per gradient
step. :func:`evaluate` runs the greedy policy from fixed initial states.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictSequential
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import MLP, EGreedyModule, QValueActor
from torchrl.objectives import DQNLoss, HardUpdate, LossModule, ValueEstimators
from torchrl.objectives.utils import distance_loss

from rtg.algos.networks import BFloat16Hidden, ObjectQNetwork
from rtg.algos.q_step import RETURN_BOUND_KEY, QStep, log_value_target, start_at_floor
from rtg.envs.push_env import PushEnv

__all__ = ["ARCHITECTURES", "LOSS_FUNCTIONS", "METHODS", "PRECISIONS", "RETURN_BOUND_KEY", "TABLE2_GAMMA",
           "VALUE_TRANSFORMS", "DQNAgent", "LogValueDQNLoss", "evaluate", "make_dqn", "q_network"]

LOSS_FUNCTIONS = ("l2", "smooth_l1")
VALUE_TRANSFORMS = ("none", "log")
ARCHITECTURES = ("mlp", "objects")
PRECISIONS = ("float32", "bfloat16")
TABLE2_GAMMA = {"gathering": 0.8, "sorting": 0.9, "artmanip": 0.9}  # the paper's discount of each task
# rtg: the RTG dataset in the mixed replay and the reset pool; vanilla: online data only; iher: online
# data with the implicit-HER reward; random: like rtg with random-policy transitions instead; rtg_dr:
# rtg with domain-randomised initial states; rcg, backplay: start-state curricula (rtg.algos.curricula);
# bc, cql: offline on the RTG data (rtg.algos.offline); scripted: like rtg with push-home demonstrations
# from p(s0) instead (a data ablation: rtg.algos.scripted_transitions)
METHODS = ("rtg", "vanilla", "iher", "random", "rtg_dr", "rcg", "backplay", "bc", "cql", "scripted")


@dataclass
class DQNAgent:
    """The pieces of a DQN agent; ``policy`` explores, ``qnet`` is greedy."""

    qnet: QValueActor
    policy: TensorDictSequential
    exploration: EGreedyModule
    loss: LossModule  # DQNLoss, or DiscreteCQLLoss (rtg.algos.offline)
    target_update: HardUpdate
    optimizer: torch.optim.Optimizer
    max_grad_norm: float = 0.0  # > 0: clip the gradient's global norm to this before each step
    q_step: QStep | None = None  # the loss on plain tensors (DQN / DDQN); None: ``loss`` itself (CQL)

    @classmethod
    def assemble(cls, env: PushEnv, qnet: QValueActor, loss: LossModule, target_update: HardUpdate, lr: float,
                 eps_init: float = 1.0, eps_end: float = 0.05, eps_steps: int = 35_000,
                 max_grad_norm: float = 0.0) -> DQNAgent:
        """The agent around ``qnet`` and ``loss``: ε-greedy exploration and Adam on the loss's parameters."""
        exploration = EGreedyModule(env.action_spec_unbatched, eps_init=eps_init, eps_end=eps_end,
                                    annealing_num_steps=eps_steps)
        optimizer = torch.optim.Adam(loss.parameters(), lr=lr, fused=True)
        q_step = QStep(loss) if type(loss) in (DQNLoss, LogValueDQNLoss) else None
        return cls(qnet, TensorDictSequential(qnet, exploration), exploration, loss, target_update, optimizer,
                   float(max_grad_norm), q_step)

    @property
    def greedy(self) -> QValueActor:
        return self.qnet

    def update(self, batch: TensorDict) -> float:
        """One gradient step on ``batch`` (the sum of the loss's ``loss*`` terms); writes
        ``batch["td_error"]`` as |δ| (for priorities)."""
        if self.q_step is not None:
            loss, td_error = self.q_step(batch)
        else:
            out = self.loss(batch)
            loss = sum(v for k, v in out.items() if k.startswith("loss"))
            td_error = batch.get("td_error").detach().sqrt()  # the TorchRL losses write δ²
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        if self.max_grad_norm > 0:
            torch.nn.utils.clip_grad_norm_(self.loss.parameters(), self.max_grad_norm)
        self.optimizer.step()
        self.target_update.step()
        batch.set("td_error", td_error.reshape(-1, 1))
        return float(loss.detach())

    def state_dict(self) -> dict:
        return {"loss": self.loss.state_dict(), "optimizer": self.optimizer.state_dict(),
                "exploration": self.exploration.state_dict(), "target_update": self.target_update.counter}

    def load_state_dict(self, state: dict) -> None:
        self.loss.load_state_dict(state["loss"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.exploration.load_state_dict(state["exploration"])
        self.target_update.counter = state["target_update"]


class LogValueDQNLoss(DQNLoss):
    """Double-DQN loss on ``u = log Q``: the transformed Bellman operator (Pohlen et al., 2018) with h = log.

    The network outputs ``u(s, a)``; its target is ``log(r + γ (1 − terminated) exp(u_target(s',
    argmax_a' u(s', a'))))``, kept within ``[log_floor, log_ceiling]`` (the ceiling: log of the
    largest return, 0 for a 0/1 success reward; without it the max over noisy values near the goal
    compounds into Q > 1, measured as mean Q 1.4 two pushes from the goal at 100k interactions).
    Greedy actions are unchanged (log is monotone). Under a sparse 0/1 reward, ``Q* = γ^k`` with k
    the pushes to go, so ``u* = k log γ``: a fit error in u is a *relative* error in Q, the same at
    the start states as next to the goal, and a wasted push costs ``log γ`` everywhere instead of a
    gap that shrinks with γ^k. Writes ``td_error`` as δ² (in u), like
    :class:`~torchrl.objectives.DQNLoss`. Rows that hold ``"return_lower_bound"`` (a return that
    some known sequence of pushes from ``(s, a)`` achieves, such as
    :func:`rtg.search.return_lower_bound` of an RTG chain; 0 where none is known) learn toward at
    least it: ``Q* >= bound`` keeps ``Q*`` the fixed point. :func:`make_dqn` builds it with
    ``value_transform="log"``.

    Example:
        >>> import torch, rtg
        >>> env = rtg.make_env("gathering", num_envs=4, seed=0)
        >>> agent = make_dqn(env, gamma=0.8, num_cells=(16,), value_transform="log")
        >>> td = env.reset()
        >>> td["action"] = torch.zeros(4, dtype=torch.long)
        >>> batch = env.step(td)
        >>> loss = agent.loss(batch)["loss"]        # writes batch["td_error"]
        >>> bool(loss >= 0), batch["td_error"].shape
        (True, torch.Size([4, 1]))
    """

    def __init__(self, value_network: QValueActor, gamma: float, log_floor: float, log_ceiling: float = 0.0,
                 loss_function: str = "l2"):
        super().__init__(value_network, loss_function=loss_function, delay_value=True, double_dqn=True)
        self.gamma, self.log_floor, self.log_ceiling = float(gamma), float(log_floor), float(log_ceiling)

    def forward(self, tensordict: TensorDict) -> TensorDict:
        with self.value_network_params.to_module(self.value_network):
            u_all = self.value_network(tensordict.select("observation").clone(False))["action_value"]
        u = u_all.gather(-1, tensordict["action"].reshape(-1, 1))[:, 0]
        with torch.no_grad():
            nxt = tensordict.select(("next", "observation"))["next"]
            with self.value_network_params.data.to_module(self.value_network):
                greedy = self.value_network(nxt.clone(False))["action_value"].argmax(-1, keepdim=True)
            with self.target_value_network_params.to_module(self.value_network):
                u_next = self.value_network(nxt.clone(False))["action_value"].gather(-1, greedy)[:, 0]
            bound = tensordict.get(RETURN_BOUND_KEY, None)
            target = log_value_target(tensordict["next", "reward"].reshape(-1),
                                      ~tensordict["next", "terminated"].reshape(-1), u_next, self.gamma,
                                      self.log_floor, self.log_ceiling, None if bound is None else bound.reshape(-1))
        tensordict.set("td_error", (u - target).detach().pow(2)[:, None])
        loss = distance_loss(u, target, self.loss_function)
        weights = tensordict.get("priority_weight", None)
        loss = (loss * weights.reshape(-1)).mean() if weights is not None else loss.mean()
        return TensorDict(loss=loss)


def make_dqn(env: PushEnv, gamma: float, lr: float = 5e-5, double: bool = True, num_cells=(512, 512, 128),
             eps_init: float = 1.0, eps_end: float = 0.05, eps_steps: int = 35_000,
             target_update_interval: int = 2_500, loss_function: str = "l2", max_grad_norm: float = 0.0,
             value_transform: str = "none", floor_pushes: int = 0, layer_norm: bool = False,
             architecture: str = "mlp", precision: str = "float32") -> DQNAgent:
    """A DQN (``double=False``) or Double DQN agent for a discrete-action env.

    Args:
        env: the env (its observation size and number of actions set the network).
        gamma: discount factor.
        lr: Adam learning rate.
        num_cells: hidden sizes of the MLP.
        eps_init, eps_end, eps_steps: linear ε schedule over env interactions.
        target_update_interval: gradient steps between hard target-network updates.
        loss_function: ``"l2"`` or ``"smooth_l1"`` (Huber) on the TD error.
        max_grad_norm: > 0 clips the gradient's global norm (0: no clipping).
        value_transform: ``"none"`` (TorchRL's ``DQNLoss``) or ``"log"`` (:class:`LogValueDQNLoss`,
            Double DQN on log Q, floored at the value of a success ``floor_pushes`` pushes away,
            where its output starts).
        floor_pushes: with ``value_transform="log"``, the pushes to success whose value is the
            floor, ``γ^floor_pushes`` (0: the env's horizon).
        layer_norm: LayerNorm after every hidden layer of the Q network (:func:`q_network`).
        architecture: ``"mlp"`` or ``"objects"`` (:func:`q_network`).
        precision: ``"float32"`` or ``"bfloat16"`` (hidden layers in bfloat16, :func:`q_network`).

    Example:
        >>> import rtg
        >>> env = rtg.make_env("gathering", num_envs=2, seed=0)
        >>> agent = make_dqn(env, gamma=0.8, num_cells=(32,))
        >>> agent.policy(env.reset())["action"].shape
        torch.Size([2])
    """
    if not 0.0 <= gamma < 1.0:
        raise ValueError(f"gamma must be in [0, 1), got {gamma}")
    if loss_function not in LOSS_FUNCTIONS:
        raise ValueError(f"loss_function must be one of {LOSS_FUNCTIONS}, got {loss_function!r}")
    if not max_grad_norm >= 0:
        raise ValueError(f"max_grad_norm must be >= 0, got {max_grad_norm}")
    if value_transform not in VALUE_TRANSFORMS:
        raise ValueError(f"value_transform must be one of {VALUE_TRANSFORMS}, got {value_transform!r}")
    if value_transform == "log" and not (double and gamma > 0):
        raise ValueError("value_transform='log' needs double=True and gamma > 0")
    if floor_pushes < 0 or (floor_pushes and value_transform != "log"):
        raise ValueError(f"floor_pushes must be >= 0 and is for value_transform='log' only, got {floor_pushes}")
    qnet = q_network(env, num_cells, layer_norm, architecture, precision)
    if value_transform == "log":
        floor = (floor_pushes or env.horizon) * math.log(gamma)
        start_at_floor(qnet, floor)
        loss = LogValueDQNLoss(qnet, gamma, log_floor=floor, loss_function=loss_function)
    else:
        loss = DQNLoss(qnet, loss_function=loss_function, delay_value=True, double_dqn=double)
        loss.make_value_estimator(ValueEstimators.TD0, gamma=gamma)
    target = HardUpdate(loss, value_network_update_interval=target_update_interval)
    return DQNAgent.assemble(env, qnet, loss, target, lr, eps_init, eps_end, eps_steps, max_grad_norm)


def q_network(env: PushEnv, num_cells=(512, 512, 128), layer_norm: bool = False,
              architecture: str = "mlp", precision: str = "float32") -> QValueActor:
    """The network from observations to one value per discrete push, as a greedy TorchRL Q actor.

    Args:
        env: a discrete-action env.
        num_cells: hidden sizes of the MLP (``architecture="mlp"``); the object network uses the
            last one as its width.
        layer_norm: a LayerNorm after every hidden layer of the MLP (before its ReLU), as RLPD's
            critic (Ball et al., 2023), which bounds how far values extrapolate beyond the data.
        architecture: ``"mlp"`` (the paper's flat MLP) or ``"objects"``
            (:class:`rtg.algos.networks.ObjectQNetwork`, one head shared by every object).
        precision: ``"float32"``, or ``"bfloat16"``: the hidden layers run in bfloat16 and the
            output layer in float32 (:class:`rtg.algos.networks.BFloat16Hidden`; parameters stay
            float32).
    """
    if env.action_mode != "discrete":
        raise ValueError("a Q network needs a discrete-action env (action_mode='discrete')")
    if architecture not in ARCHITECTURES:
        raise ValueError(f"architecture must be one of {ARCHITECTURES}, got {architecture!r}")
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {PRECISIONS}, got {precision!r}")
    if architecture == "objects":
        if layer_norm:
            raise ValueError("layer_norm applies to architecture='mlp' only")
        net = ObjectQNetwork(env.task.num_objects, width=int(num_cells[-1]))
    else:
        norm = {"norm_class": torch.nn.LayerNorm, "norm_kwargs": [{"normalized_shape": n} for n in num_cells]} \
            if layer_norm else {}
        net = MLP(in_features=env.task.observation_size, out_features=env.num_actions, num_cells=list(num_cells),
                  activation_class=torch.nn.ReLU, **norm)
    if precision == "bfloat16":
        net = BFloat16Hidden(net)
    return QValueActor(net, in_keys=["observation"], spec=env.action_spec_unbatched)


@torch.no_grad()
def evaluate(env: PushEnv, policy, states: torch.Tensor, skip_finished: bool = True) -> dict:
    """Episodes of ``policy`` (a greedy Q actor or a deterministic actor, run in deterministic
    exploration mode) from ``states (env.num_envs, N, 6)``: success rate, mean length and return.

    An episode ends at success (reward 1), at another termination (``terminate_outside``) or at
    the env's horizon; its length counts pushes. Finished episodes are not pushed on (TorchRL's
    partial step), unless ``skip_finished`` is False: the same scores, for comparison
    (``bench/evaluation.py``).
    """
    if states.shape[0] != env.num_envs:
        raise ValueError(f"states must hold one state per env ({env.num_envs}), got {states.shape[0]}")
    td = env.reset(TensorDict({"state": states}, [env.num_envs]), set_state=True)
    alive = torch.ones(env.num_envs, dtype=torch.bool)
    length = torch.zeros(env.num_envs)
    ret = torch.zeros(env.num_envs)
    success = torch.zeros(env.num_envs, dtype=torch.bool)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        for _ in range(env.horizon):
            out = env.step(policy(td).set("_step", alive.clone() if skip_finished else torch.ones_like(alive)))
            nxt = out["next"]
            length += alive.float()
            ret += nxt["reward"][:, 0] * alive
            success |= (nxt["reward"][:, 0] > 0) & alive
            alive &= ~nxt["done"][:, 0]
            if not alive.any():
                break
            td = nxt
    return {"success_rate": float(success.float().mean()), "episode_length": float(length.mean()),
            "return": float(ret.mean())}
