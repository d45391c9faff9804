"""The Reverse Rigid-Body Simulator: batched SQP over push trajectories, then forward replay."""

from rtg.reverse.guesses import ChainShot, ChainShotOptions, InitialGuess, StraightPush
from rtg.reverse.push_model import PushModel
from rtg.reverse.simulator import STATUS, ReverseSimulator, replay_gap
from rtg.reverse.sqp import SQPOptions, SQPResult, solve_sqp
from rtg.reverse.trajectory import PushTrajectory

__all__ = ["STATUS", "ChainShot", "ChainShotOptions", "InitialGuess", "PushModel", "PushTrajectory", "ReverseSimulator",
           "SQPOptions", "SQPResult", "StraightPush", "replay_gap", "solve_sqp"]
