"""Mixed online / offline replay: every batch is an exact split, each side keeps its own PER.

RLPD-style symmetric sampling (Ball et al., 2023) as RTG trains (paper §4.3): a batch of B rows
holds exactly ``round(f·B)`` rows from the offline (RTG) buffer and the rest from the online one.
Each side is its own TorchRL buffer with its own :class:`~torchrl.data.PrioritizedSampler`, so
importance weights are normalised within the side they were drawn from, and priority updates are
routed back to the side each row came from (TorchRL 0.14's ``ReplayBufferEnsemble`` drops them:
its ``update_priority`` reaches a ``SamplerEnsemble`` that only warns it is not prioritized).
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import LazyTensorStorage, TensorDictPrioritizedReplayBuffer, TensorDictReplayBuffer, TensorStorage

__all__ = ["ONLINE", "OFFLINE", "MixedReplayBuffer", "prioritized_buffer"]

ONLINE, OFFLINE = 0, 1
SIDE_KEY = "side"


def prioritized_buffer(capacity: int, alpha: float = 0.6, beta: float = 0.4, data: TensorDictBase | None = None,
                       priority_key: str = "td_error", seed: int | None = None) -> TensorDictPrioritizedReplayBuffer:
    """A TorchRL prioritized buffer in RAM (optionally filled with ``data``).

    With ``seed`` its sampling draws from its own ``torch.Generator`` (in its ``state_dict``); without, TorchRL's
    CPU sampler draws from numpy's global RNG, which ``torch.manual_seed`` does not seed.

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> rb = prioritized_buffer(10, data=TensorDict({"x": torch.arange(4)}, [4]))
        >>> len(rb)
        4
    """
    if capacity < 1:
        raise ValueError(f"capacity must be >= 1, got {capacity}")
    generator = None if seed is None else torch.Generator().manual_seed(seed)
    rb = TensorDictPrioritizedReplayBuffer(alpha=alpha, beta=beta, storage=LazyTensorStorage(capacity),
                                           priority_key=priority_key, generator=generator)
    if data is not None:
        rb.extend(data)
    return rb


class MixedReplayBuffer:
    """Samples exactly ``offline_fraction`` of every batch from ``offline``, the rest from ``online``.

    Args:
        online: the buffer the agent's own experience goes to (:meth:`extend` writes here).
        offline: the RTG (or any offline) buffer, filled beforehand.
        offline_fraction: share of offline rows in every batch, in [0, 1].
        batch_size: default batch size of :meth:`sample`.

    ``sample`` returns one flat TensorDict with every key (nested ones included) that both sides
    hold — a user's own keys survive when both sides have them — plus ``"side"`` (``ONLINE`` = 0,
    ``OFFLINE`` = 1) and, for prioritized sides, ``"index"`` and ``"priority_weight"``.

    Example:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> make = lambda n, v: TensorDict({"obs": torch.full((n, 2), float(v)), "mine": torch.zeros(n)}, [n])
        >>> rb = MixedReplayBuffer(prioritized_buffer(100, data=make(10, 0)), prioritized_buffer(100, data=make(10, 1)))
        >>> batch = rb.sample(8)
        >>> batch["side"].tolist()
        [0, 0, 0, 0, 1, 1, 1, 1]
        >>> batch["td_error"] = torch.rand(8)
        >>> rb.update_tensordict_priority(batch)
    """

    def __init__(self, online: TensorDictReplayBuffer, offline: TensorDictReplayBuffer, offline_fraction: float = 0.5,
                 batch_size: int | None = None):
        if not 0.0 <= offline_fraction <= 1.0:
            raise ValueError(f"offline_fraction must be in [0, 1], got {offline_fraction}")
        if batch_size is not None and batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        self.online, self.offline = online, offline
        self.offline_fraction, self.batch_size = float(offline_fraction), batch_size

    def __len__(self) -> int:
        return len(self.online) + len(self.offline)

    def extend(self, data: TensorDictBase) -> torch.Tensor:
        """Add the agent's experience to the online side."""
        return self.online.extend(data)

    def split(self, batch_size: int) -> tuple[int, int]:
        """``(online rows, offline rows)`` of a batch of ``batch_size``."""
        n_off = round(self.offline_fraction * batch_size)
        return batch_size - n_off, n_off

    def sample(self, batch_size: int | None = None) -> TensorDict:
        """One batch: ``split(batch_size)`` rows from each side, concatenated (online first)."""
        batch_size = batch_size or self.batch_size
        if batch_size is None or batch_size < 1:
            raise ValueError(f"batch_size must be >= 1 (give it here or to the constructor), got {batch_size}")
        sides = [(side, rb, n) for side, rb, n in zip((ONLINE, OFFLINE), (self.online, self.offline),
                                                       self.split(batch_size)) if n]
        for side, rb, n in sides:
            if len(rb) == 0:
                name = "online" if side == ONLINE else "offline"
                raise RuntimeError(f"the {name} buffer is empty but the split asks it for {n} rows")
        if all(_gathers_directly(rb) for _, rb, _ in sides):
            parts = [_draw(rb, n) for _, rb, n in sides]
        else:
            parts = [dict(rb.sample(n).items(True, True)) for _, rb, n in sides]
        keys = [k for k in parts[0] if all(k in part for part in parts[1:])]
        batch = TensorDict({}, batch_size=[batch_size])
        for key in keys:
            batch.set(key, torch.cat([part[key] for part in parts]) if len(parts) > 1 else parts[0][key])
        batch.set(SIDE_KEY, torch.cat([torch.full((n,), side, dtype=torch.long) for side, _, n in sides]))
        return batch

    def update_tensordict_priority(self, data: TensorDictBase) -> None:
        """Send each row's priority (the side's ``priority_key``) back to the side it came from.

        Raises:
            KeyError: if ``data`` lacks the priority key (TorchRL would silently reset those
                priorities to the maximum).
        """
        side_of_row = data[SIDE_KEY]
        for side, rb in ((ONLINE, self.online), (OFFLINE, self.offline)):
            rows = side_of_row == side
            if not rows.any() or not hasattr(rb, "update_tensordict_priority"):
                continue
            key = getattr(rb, "priority_key", "td_error")
            if key not in data.keys(True):
                raise KeyError(f"data has no {key!r} entry to update priorities from")
            index, priority = data["index"][rows], data[key][rows]
            if _gathers_directly(rb) and priority.numel() == index.numel():  # (one value a row: TorchRL's reduction
                rb.update_priority(index, priority.reshape(-1))              # over a row's values is that value)
            else:
                rb.update_tensordict_priority(TensorDict({"index": index, key: priority}, batch_size=index.shape))

    def state_dict(self) -> dict:
        return {"online": self.online.state_dict(), "offline": self.offline.state_dict(),
                "offline_fraction": self.offline_fraction}

    def load_state_dict(self, state: dict) -> None:
        self.online.load_state_dict(state["online"])
        self.offline.load_state_dict(state["offline"])
        self.offline_fraction = state["offline_fraction"]


def _gathers_directly(rb) -> bool:
    """Whether :func:`_draw` reproduces ``rb.sample``: a TensorDict buffer over one flat tensor storage,
    without transforms or sample units."""
    storage = getattr(rb, "storage", None)
    return (isinstance(rb, TensorDictReplayBuffer) and isinstance(storage, TensorStorage) and storage.ndim == 1
            and not len(rb._transform or ()) and getattr(rb, "_sample_unit", None) is None
            and not rb._writer.tracks_generations and isinstance(storage._storage, TensorDictBase))


def _draw(rb: TensorDictReplayBuffer, n: int) -> dict:
    """``rb.sample(n)`` as ``{key: tensor}``: the same draw from its sampler (indices and, for a prioritized
    one, importance weights), gathered from the storage's tensors by ``index_select`` instead of through
    TorchRL's TensorDict indexing and info setting (``bench/resumed_run.py`` times the loop's sampling);
    a test holds the two equal."""
    index, info = rb.sampler.sample(rb.storage, n)
    stored = rb.storage._storage  # (only the rows written so far are drawn)
    rows = {key: stored.get(key).index_select(0, index) for key in stored.keys(True, True) if key != "index"}
    return rows | {"index": index} | {key: torch.as_tensor(value) for key, value in info.items()}
