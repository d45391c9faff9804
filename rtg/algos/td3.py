"""TD3 (Fujimoto et al., 2018) for the continuous push (x, y, Δx, Δy), from TorchRL parts (paper §5.3).

The same agent interface as :class:`rtg.algos.DQNAgent` (``policy``, ``exploration``, ``greedy``,
``update``, ``state_dict``), so ``recipes/train.py`` runs either. Its critics can learn log Q, as the
log-Q Double DQN does (:class:`LogValueTD0`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModule, TensorDictSequential
from torchrl.modules import MLP, AdditiveGaussianModule, TanhModule, ValueOperator
from torchrl.objectives import LossModule, SoftUpdate, TD3Loss
from torchrl.objectives.value import TD0Estimator

from rtg.algos.networks import ObjectActor, ObjectCritic
from rtg.algos.q_step import log_value_target, start_at_floor
from rtg.data.mixed import OFFLINE, SIDE_KEY
from rtg.envs.push_env import PushEnv

__all__ = ["CHAIN_ACTION_KEY", "TD3_ARCHITECTURES", "TD3_VALUE_TRANSFORMS", "LogValueTD0", "TD3Agent", "chain_actions",
           "make_td3"]

TD3_ARCHITECTURES = ("mlp", "objects")
TD3_VALUE_TRANSFORMS = ("none", "log")
CHAIN_ACTION_KEY = ("next", "chain_action")  # the push an RTG chain takes next, from the row's next state (NaN: none)
CHAIN_VALUE_KEY = ("next", "chain_value")  # the target critics' value of that push (-inf: none)


def chain_actions(data: TensorDict) -> torch.Tensor:
    """``(n, 4)``: for each row of an RTG dataset, the action of its ``parent`` row, the push its chain takes
    next from the row's next state; NaN for the rows without a parent.

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> data = TensorDict({"action": torch.arange(8.0).view(2, 4), "parent": torch.tensor([-1, 0])}, [2])
        >>> chain_actions(data)
        tensor([[nan, nan, nan, nan],
                [0., 1., 2., 3.]])
    """
    parent = data["parent"]
    out = torch.full_like(data["action"], float("nan"))
    out[parent >= 0] = data["action"][parent[parent >= 0]]
    return out


class LogValueTD0(TD0Estimator):
    """TD(0) targets for critics that output ``u = log Q``: ``log(r + γ (1 − terminated) exp(u'))``, kept in
    ``[log_floor, log_ceiling]`` (:func:`rtg.algos.q_step.log_value_target`, the log-Q Double DQN's target).

    :class:`~torchrl.objectives.TD3Loss` gives it ``u'``, the smaller of the twin target critics at the
    target actor's smoothed action, so the twin minimum and the smoothing are TD3's own. Under a sparse
    0/1 reward ``Q* = γ^k``: in log space a push more to go costs ``log γ`` at every depth, where in Q
    it costs a gap that shrinks as γ^k — and the actor, which climbs the critic's gradient in the action,
    gets a gradient of the same size far from the goal as next to it. Where the batch holds the target
    critics' value of a second candidate next push (``("next", "chain_value")``, written by
    :meth:`TD3Agent.update` from an RTG chain's next push), the target takes the larger of the two: a
    max over two actions instead of one, still a Bellman optimality backup.

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> estimator = LogValueTD0(gamma=0.5, log_floor=-10.0)
        >>> estimator.set_keys(value="state_action_value")
        >>> td = TensorDict({"next": {"reward": torch.tensor([[0.0], [1.0]]), "done": torch.zeros(2, 1, dtype=torch.bool),
        ...                           "terminated": torch.tensor([[False], [True]]),
        ...                           "state_action_value": torch.tensor([[0.0], [-3.0]])}}, [2])
        >>> estimator.value_estimate(td).squeeze(-1).exp()  # 0.5 * e^0, and the goal's reward alone
        tensor([0.5000, 1.0000])
    """

    def __init__(self, gamma: float, log_floor: float, log_ceiling: float = 0.0):
        super().__init__(gamma=gamma, value_network=None)
        if not 0.0 < gamma < 1.0 or not log_floor < log_ceiling:
            raise ValueError(f"gamma must be in (0, 1) and log_floor < log_ceiling, got {gamma}, {log_floor}, "
                             f"{log_ceiling}")
        self.log_floor, self.log_ceiling = float(log_floor), float(log_ceiling)

    def value_estimate(self, tensordict, target_params=None, next_value=None, **kwargs) -> torch.Tensor:
        if next_value is None:
            next_value = self._next_value(tensordict, target_params, kwargs=kwargs)
        chain = tensordict.get(CHAIN_VALUE_KEY, None)
        if chain is not None:
            next_value = torch.maximum(next_value, chain.reshape(next_value.shape))
        reward = tensordict.get(("next", self.tensor_keys.reward))
        alive = ~tensordict.get(("next", self.tensor_keys.terminated))
        return log_value_target(reward, alive, next_value, float(self.gamma), self.log_floor, self.log_ceiling)


@dataclass
class TD3Agent:
    """Actor, twin critics, their targets and optimisers; the actor is updated every ``actor_delay`` steps
    (the object actor's every proposal and score: :meth:`_proposals_loss`). With ``chain_targets``, rows that hold an RTG chain's next push (``("next", "chain_action")``) are
    backed up from the better of it and the target actor's push (:class:`LogValueTD0`)."""

    actor: TensorDictSequential
    policy: TensorDictSequential
    exploration: AdditiveGaussianModule
    loss: TD3Loss
    target_update: SoftUpdate
    actor_optimizer: torch.optim.Optimizer
    critic_optimizer: torch.optim.Optimizer
    actor_delay: int = 2
    bc_weight: float = 0.0
    action_scale: torch.Tensor | None = None
    chain_targets: bool = False
    steps: int = 0

    @property
    def greedy(self) -> TensorDictSequential:
        return self.actor

    @property
    def log_values(self) -> bool:
        """Whether the critics output log Q (:class:`LogValueTD0`) rather than Q."""
        return isinstance(self.loss.value_estimator, LogValueTD0)

    def update(self, batch: TensorDict) -> float:
        """One critic step (and every ``actor_delay``-th an actor step and target update); writes
        ``batch["td_error"]`` (|δ|, the larger of the two critics) for priorities."""
        if self.chain_targets and CHAIN_ACTION_KEY in batch.keys(True):
            batch.set(CHAIN_VALUE_KEY, self._chain_values(batch))
        critic_loss, meta = self.loss.value_loss(batch)
        self.critic_optimizer.zero_grad(set_to_none=True)
        critic_loss.backward()
        self.critic_optimizer.step()
        batch.set("td_error", meta["td_error"].detach().max(0)[0].sqrt())  # TD3Loss gives δ² per critic
        self.steps += 1
        if self.steps % self.actor_delay == 0:
            actor_loss = self._proposals_loss(batch) if self.proposer is not None else self.loss.actor_loss(batch)[0]
            offline = batch.get(SIDE_KEY, None)
            if self.bc_weight and offline is not None and (offline == OFFLINE).any():
                actor_loss = self._with_behaviour_cloning(batch, actor_loss, offline == OFFLINE)
            self.actor_optimizer.zero_grad(set_to_none=True)
            actor_loss.backward()
            self.actor_optimizer.step()
            self.target_update.step()
        return float(critic_loss.detach())

    @property
    def proposer(self) -> ObjectActor | None:
        """The object actor, whose every proposal the actor step trains (None: an actor of one action)."""
        module = self.actor.module[0].module
        return module if isinstance(module, ObjectActor) else None

    def _proposals_loss(self, batch: TensorDict) -> torch.Tensor:
        """The object actor's step on the batch's first ``B / N`` states (as many pushes as an actor of one push
        is trained on): ``−mean Q1(s, a_i)`` over every object's proposal ``a_i`` (P-DQN's), and each score's
        squared error against that value (no gradient to the critic's weights)."""
        observation = batch["observation"][: -(-batch.batch_size[0] // self.proposer.scene.num_objects)]
        proposals, scores = self.proposer.propose(observation)
        qnet = self.loss.qvalue_network
        with self.loss.qvalue_network_params.detach().unbind(0)[0].to_module(qnet):
            value = qnet.module(observation.unsqueeze(-2).expand(*proposals.shape[:-1], -1), proposals).squeeze(-1)
        return -value.mean() + (scores - value.detach()).pow(2).mean()

    @torch.no_grad()
    def _chain_values(self, batch: TensorDict) -> torch.Tensor:
        """``(B, 1)``: the smaller target critic's value of each row's chain push from its next state, -inf
        where the row holds none."""
        chain = batch.get(CHAIN_ACTION_KEY)
        known = ~chain.isnan().any(-1)
        value = torch.full((batch.batch_size[0], 1), -math.inf)
        if known.any():
            qnet = self.loss.qvalue_network
            td = TensorDict({"observation": batch["next", "observation"][known], "action": chain[known]},
                            [int(known.sum())])
            twins = []
            for params in self.loss.target_qvalue_network_params.unbind(0):
                with params.to_module(qnet):
                    twins.append(qnet(td.clone(False))["state_action_value"])
            value[known] = torch.stack(twins).amin(0)
        return value

    def _with_behaviour_cloning(self, batch: TensorDict, actor_loss: torch.Tensor, offline: torch.Tensor
                                ) -> torch.Tensor:
        """TD3+BC (Fujimoto & Gu, 2021): ``−λ Q(s, π(s)) + ‖(π(s) − a) / scale‖²`` on the offline rows, with
        ``λ = bc_weight / mean |Q|`` (``actor_loss`` is ``−mean Q``) and the action box's half widths as scale;
        for the object actor, π(s) is the proposal of the object that the data's push ``a`` aims at."""
        data = batch["action"][offline]
        if self.proposer is None:
            action = self.actor(batch.select("observation").clone())["action"][offline]
        else:  # the proposal of the object the data's push was aimed at
            observation = batch["observation"][offline]
            action = self.proposer.push_of(observation, self.proposer.aimed_object(observation, data))
        clone = (((action - data) / self.action_scale) ** 2).sum(-1).mean()
        return self.bc_weight / actor_loss.detach().abs().clamp_min(1e-6) * actor_loss + clone

    def state_dict(self) -> dict:
        return {"loss": self.loss.state_dict(), "actor_optimizer": self.actor_optimizer.state_dict(),
                "critic_optimizer": self.critic_optimizer.state_dict(), "exploration": self.exploration.state_dict(),
                "steps": self.steps}

    def load_state_dict(self, state: dict) -> None:
        self.loss.load_state_dict(state["loss"])
        self.actor_optimizer.load_state_dict(state["actor_optimizer"])
        self.critic_optimizer.load_state_dict(state["critic_optimizer"])
        self.exploration.load_state_dict(state["exploration"])
        self.steps = state["steps"]


def make_td3(env: PushEnv, gamma: float, lr: float = 3e-4, num_cells=(256, 256), exploration_sigma: float = 0.1,
             policy_noise: float = 0.2, noise_clip: float = 0.5, tau: float = 0.005, bc_weight: float = 0.0,
             architecture: str = "mlp", value_transform: str = "none", floor_pushes: int = 0,
             chain_targets: bool = False) -> TD3Agent:
    """A TD3 agent for a continuous-action env; exploration adds Gaussian noise and stays in the action box.

    ``bc_weight`` > 0 adds TD3+BC's behaviour-cloning term (Fujimoto & Gu, 2021; α = 2.5 there) on the
    rows of a batch that came from the offline side (``batch["side"]``, :class:`rtg.data.MixedReplayBuffer`);
    0 is plain TD3, the paper's. ``architecture``: ``"mlp"`` (the paper's: MLPs of ``num_cells`` over the
    flat observation and action) or ``"objects"`` (:class:`~rtg.algos.networks.ObjectActor` and
    :class:`~rtg.algos.networks.ObjectCritic` of width ``num_cells[0]``: pushes proposed by, and valued
    from, each object; its exploration and target-smoothing noise perturb the displacement only).
    ``value_transform``: ``"none"`` (the paper's TD3) or ``"log"`` (the critics learn log Q,
    :class:`LogValueTD0`, starting at the floor ``floor_pushes · log γ``; 0: the env's horizon).
    ``chain_targets`` (log critics only): rows with an RTG chain's next push (``("next", "chain_action")``,
    :func:`chain_actions`) back up from the better of it and the target actor's push (not in the paper).

    Example:
        >>> import rtg
        >>> env = rtg.make_env("gathering", num_envs=2, seed=0, action_mode="continuous")
        >>> agent = make_td3(env, gamma=0.8, num_cells=(32,))
        >>> agent.policy(env.reset())["action"].shape
        torch.Size([2, 4])
    """
    if env.action_mode != "continuous":
        raise ValueError("TD3 needs a continuous-action env (action_mode='continuous')")
    if not bc_weight >= 0:
        raise ValueError(f"bc_weight must be >= 0, got {bc_weight!r}")
    if architecture not in TD3_ARCHITECTURES:
        raise ValueError(f"architecture must be one of {TD3_ARCHITECTURES}, got {architecture!r}")
    if value_transform not in TD3_VALUE_TRANSFORMS:
        raise ValueError(f"value_transform must be one of {TD3_VALUE_TRANSFORMS}, got {value_transform!r}")
    if floor_pushes < 0 or (floor_pushes and value_transform != "log"):
        raise ValueError(f"floor_pushes must be >= 0 and is for value_transform='log' only, got {floor_pushes}")
    if chain_targets and value_transform != "log":
        raise ValueError("chain_targets needs value_transform='log' (LogValueTD0 takes the max)")
    spec = env.action_spec_unbatched
    obs, act = env.task.observation_size, spec.shape[-1]
    if architecture == "objects":
        n, width = env.task.num_objects, int(num_cells[0])
        actor = TensorDictSequential(TensorDictModule(
            ObjectActor(n, env.sim, env.workspace, env.push_stride, width=width),
            ["observation"], ["action"]))
        qvalue = ValueOperator(ObjectCritic(n, width), in_keys=["observation", "action"])
    else:
        actor = TensorDictSequential(
            TensorDictModule(MLP(in_features=obs, out_features=act, num_cells=list(num_cells)), ["observation"],
                             ["param"]),
            TanhModule(in_keys=["param"], out_keys=["action"], spec=spec))
        qvalue = ValueOperator(MLP(in_features=obs + act, out_features=1, num_cells=list(num_cells)),
                               in_keys=["observation", "action"])
    if value_transform == "log":
        floor = (floor_pushes or env.horizon) * math.log(gamma)
        start_at_floor(qvalue, floor)
    loss = TD3Loss(actor, qvalue, action_spec=spec, num_qvalue_nets=2, policy_noise=policy_noise,
                   noise_clip=noise_clip, loss_function="l2", delay_actor=True, delay_qvalue=True)
    loss.make_value_estimator(gamma=gamma)
    if value_transform == "log":
        estimator = LogValueTD0(gamma, floor)
        estimator.set_keys(**{k: getattr(loss.value_estimator.tensor_keys, k)
                              for k in ("value", "reward", "done", "terminated")})
        # (the property's setter, called as such: ``loss.value_estimator = ...`` would register a submodule of
        # that name through nn.Module.__setattr__, which the property never reads)
        LossModule.value_estimator.fset(loss, estimator)
    scale = float((spec.space.high - spec.space.low).mean() / 2)
    exploration = AdditiveGaussianModule(spec=spec, sigma_init=exploration_sigma * scale,
                                         sigma_end=exploration_sigma * scale)
    if architecture == "objects":  # noise on the push, not on where it starts: a start nudged toward its object
        moves = torch.tensor([0.0, 0.0, 1.0, 1.0])  # overlaps it (a no-op), and ObjectActor's starts are clear
        loss.policy_noise = policy_noise * moves
        exploration.std = moves
    actor_opt = torch.optim.Adam(loss.actor_network_params.flatten_keys().values(), lr=lr)
    critic_opt = torch.optim.Adam(loss.qvalue_network_params.flatten_keys().values(), lr=lr)
    return TD3Agent(actor, TensorDictSequential(actor, exploration), exploration, loss, SoftUpdate(loss, tau=tau),
                    actor_opt, critic_opt, bc_weight=float(bc_weight), chain_targets=bool(chain_targets),
                    action_scale=(spec.space.high - spec.space.low) / 2)
