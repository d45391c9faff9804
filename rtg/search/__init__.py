"""Reverse Trajectory Generation: beam search backwards from goals, and the dataset it writes."""

from rtg.search.beam import (GAP_TOLERANCE, SearchSettings, SearchStats, beam_search, genuine, rank, sample_pushes,
                             transitions)
from rtg.search.dataset import FORMAT_VERSION, load_dataset, read_metadata
from rtg.search.generate import branching, generate_dataset
from rtg.search.returns import pushes_to_goal, return_lower_bound

__all__ = [
    "FORMAT_VERSION", "GAP_TOLERANCE", "SearchSettings", "SearchStats", "beam_search", "branching",
    "generate_dataset", "genuine", "load_dataset", "pushes_to_goal", "rank", "read_metadata", "return_lower_bound",
    "sample_pushes", "transitions",
]
