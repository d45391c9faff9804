"""Agents for the pushing tasks: DQN / Double DQN and TD3 on TorchRL modules and losses (paper Table 2, §5.3)."""

from rtg.algos.baselines import iher_rewards, random_transitions
from rtg.algos.dqn import METHODS, DQNAgent, evaluate, make_dqn
from rtg.algos.td3 import TD3Agent, make_td3

__all__ = [
    "METHODS", "DQNAgent", "TD3Agent", "evaluate", "iher_rewards", "make_dqn", "make_td3", "random_transitions",
]
