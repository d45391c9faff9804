"""Replay for RTG training: the exact online / offline mixer and prioritized buffers."""

from rtg.data.mixed import OFFLINE, ONLINE, MixedReplayBuffer, prioritized_buffer

__all__ = ["OFFLINE", "ONLINE", "MixedReplayBuffer", "prioritized_buffer"]
