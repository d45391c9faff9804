"""Agents for the pushing tasks: DQN / Double DQN and TD3 on TorchRL modules and losses (paper Table 2, §5.3),
and the baselines: curricula (RCG, Backplay), offline learners (BC, discrete CQL) and baseline data."""

from rtg.algos.baselines import home_directions, iher_rewards, push_home, random_transitions, scripted_transitions
from rtg.algos.curricula import StartCurriculum, backplay_stages, rcg_stages
from rtg.algos.dqn import (ARCHITECTURES, LOSS_FUNCTIONS, METHODS, PRECISIONS, RETURN_BOUND_KEY, TABLE2_GAMMA,
                           VALUE_TRANSFORMS, DQNAgent, LogValueDQNLoss, evaluate, make_dqn, q_network)
from rtg.algos.networks import BFloat16Hidden, ObjectActor, ObjectCritic, ObjectQNetwork
from rtg.algos.offline import BCAgent, demonstrations, make_bc, make_cql
from rtg.algos.td3 import (CHAIN_ACTION_KEY, TD3_ARCHITECTURES, TD3_VALUE_TRANSFORMS, LogValueTD0, TD3Agent,
                            chain_actions, make_td3)

__all__ = [
    "ARCHITECTURES", "CHAIN_ACTION_KEY", "LOSS_FUNCTIONS", "METHODS", "PRECISIONS", "RETURN_BOUND_KEY", "TABLE2_GAMMA", "TD3_ARCHITECTURES",
    "TD3_VALUE_TRANSFORMS", "VALUE_TRANSFORMS",
    "BCAgent",
    "BFloat16Hidden", "DQNAgent",
    "LogValueDQNLoss", "LogValueTD0", "ObjectActor", "ObjectCritic", "ObjectQNetwork", "StartCurriculum", "TD3Agent", "backplay_stages", "chain_actions", "demonstrations",
    "evaluate", "home_directions", "iher_rewards", "make_bc", "make_cql", "make_dqn", "make_td3", "push_home",
    "q_network", "random_transitions", "rcg_stages", "scripted_transitions",
]
