"""The RTG dataset on disk: memory-mapped TensorDict shards plus a metadata file.

Layout of a dataset directory::

    metadata.json        task, format version, package version, config, seed, counts, statistics
    shards/00000/ ...    one memory-mapped TensorDict per finished generation round

A round is written to a temporary directory and renamed into place only when complete, so an
interrupted run never leaves a half-written shard and resumes after the last finished one.
:func:`load_dataset` concatenates the shards into one TensorDict (the transitions of
:func:`rtg.search.beam_search`), ready for ``ReplayBuffer.extend``.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import torch
from tensordict import TensorDict

__all__ = ["FORMAT_VERSION", "finished_shards", "load_dataset", "read_metadata", "write_metadata", "write_shard"]

FORMAT_VERSION = 1


def write_shard(path: str | Path, index: int, data: TensorDict) -> Path:
    """Write round ``index``'s transitions atomically (temporary directory, then rename)."""
    shards = Path(path) / "shards"
    shards.mkdir(parents=True, exist_ok=True)
    final, tmp = shards / f"{index:05d}", shards / f".{index:05d}.tmp"
    for stale in (tmp, final):  # a half-written shard, or one whose round was never recorded
        if stale.exists():
            shutil.rmtree(stale)
    data.memmap(tmp)
    tmp.rename(final)
    return final


def finished_shards(path: str | Path) -> list[int]:
    """Indices of the complete shards under ``path`` (sorted)."""
    shards = Path(path) / "shards"
    if not shards.is_dir():
        return []
    return sorted(int(p.name) for p in shards.iterdir() if p.is_dir() and p.name.isdigit())


def write_metadata(path: str | Path, metadata: dict) -> None:
    """Write ``metadata.json`` atomically, adding the format version."""
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    tmp = path / ".metadata.json.tmp"
    tmp.write_text(json.dumps({"format_version": FORMAT_VERSION, **metadata}, indent=2))
    tmp.replace(path / "metadata.json")


def read_metadata(path: str | Path, task: str | None = None, action_mode: str | None = None) -> dict:
    """The metadata of the dataset at ``path``, checked against ``task``, ``action_mode`` and the format version.

    Raises:
        FileNotFoundError: if ``path`` holds no dataset.
        ValueError: if the dataset was built for another task or action mode, or in another format version.
    """
    file = Path(path) / "metadata.json"
    if not file.is_file():
        raise FileNotFoundError(f"no RTG dataset at {path} (missing metadata.json)")
    meta = json.loads(file.read_text())
    version = meta.get("format_version")
    if version != FORMAT_VERSION:
        raise ValueError(f"dataset at {path} has format version {version!r}; this rtg reads version {FORMAT_VERSION}")
    if task is not None and meta.get("task") != task:
        raise ValueError(f"dataset at {path} was generated for task {meta.get('task')!r}, not {task!r}")
    mode = meta.get("config", {}).get("action_mode", "discrete")  # (datasets older than action_mode are discrete)
    if action_mode is not None and mode != action_mode:
        raise ValueError(f"dataset at {path} holds {mode} actions, not {action_mode} ones; generate one with "
                         f"action_mode={action_mode!r}")
    return meta


def load_dataset(path: str | Path, task: str | None = None, action_mode: str | None = None) -> TensorDict:
    """All transitions of the dataset at ``path`` as one TensorDict (see :func:`rtg.search.beam_search`):
    its finished shards, of the rounds its metadata records where it lists them.

    Args:
        path: the dataset directory (``recipes/generate.py --out``).
        task: if given, the task the dataset must have been generated for.
        action_mode: if given, the env action mode (``"discrete"`` or ``"continuous"``) it must hold.

    Example:
        >>> import tempfile, torch, rtg
        >>> from rtg.search import beam_search, load_dataset
        >>> from rtg.search.dataset import write_metadata, write_shard
        >>> env = rtg.make_env("gathering", seed=0)
        >>> g = torch.Generator().manual_seed(0)
        >>> data = beam_search(env, env.task.sample_goal_states(1, g), env.task.sample_initial_states(1, g),
        ...                    breadth=1, depth=1)
        >>> out = tempfile.mkdtemp()
        >>> _ = write_shard(out, 0, data); write_metadata(out, {"task": "gathering"})
        >>> load_dataset(out, task="gathering").batch_size == data.batch_size
        True
    """
    meta = read_metadata(path, task, action_mode)
    shards = finished_shards(path)
    if "rounds" in meta:  # only recorded rounds: a worker stopped after writing its shard left no record
        recorded = {r["round"] for r in meta["rounds"]}
        shards = [i for i in shards if i in recorded]
    if not shards:
        raise ValueError(f"dataset at {path} has no finished shards")
    parts, offset = [], 0
    for i in shards:
        part = TensorDict.load_memmap(Path(path) / "shards" / f"{i:05d}").to_tensordict()
        if "parent" in part.keys():  # rows of a shard point within it; make them point within the dataset
            part["parent"] = torch.where(part["parent"] >= 0, part["parent"] + offset, part["parent"])
        parts.append(part)
        offset += part.batch_size[0]
    return torch.cat(parts)
