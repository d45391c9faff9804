"""Agents for the pushing tasks: DQN / Double DQN on TorchRL modules and losses (paper Table 2)."""

from rtg.algos.baselines import iher_rewards, random_transitions
from rtg.algos.dqn import METHODS, DQNAgent, evaluate, make_dqn

__all__ = ["METHODS", "DQNAgent", "evaluate", "iher_rewards", "make_dqn", "random_transitions"]
