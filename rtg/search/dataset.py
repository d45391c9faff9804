"""The RTG dataset on disk: memory-mapped TensorDict shards plus a metadata file.

Layout of a dataset directory::

    metadata.json             task, format version, package version, config, seed, target, counts, statistics
    shards/00000/ ...         one memory-mapped TensorDict per finished generation round
    shards/00000/round.json   that round's record and the size and SHA-256 of each of its files

A round is written to a temporary directory and renamed into place only when complete, so an
interrupted run never leaves a half-written shard and resumes after the last finished one.
:func:`load_dataset` checks every recorded shard against its checksums (a truncated, altered or
missing shard is refused, naming the file) and refuses a dataset whose generation has not
finished, then concatenates the shards into one TensorDict (the transitions of
:func:`rtg.search.beam_search`), ready for ``ReplayBuffer.extend``.
"""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

import torch
from tensordict import TensorDict

from rtg.files import atomic_write_text

__all__ = ["FORMAT_VERSION", "finished_shards", "is_complete", "load_dataset", "read_metadata", "read_round",
           "write_metadata", "write_shard"]

FORMAT_VERSION = 2  # 2: shards carry round.json with checksums; metadata says whether generation finished
_READABLE = (1, FORMAT_VERSION)  # version 1 datasets load without checksums
ROUND_FILE = "round.json"


def _digest(file: Path) -> str:
    h = hashlib.sha256()
    with open(file, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _files(shard: Path) -> list[Path]:
    return sorted(p for p in shard.rglob("*") if p.is_file() and p.name != ROUND_FILE)


def write_shard(path: str | Path, index: int, data: TensorDict, record: dict | None = None) -> Path:
    """Write round ``index``'s transitions atomically (temporary directory, then rename), with
    ``record`` (the round's statistics) and the size and SHA-256 of every file in ``round.json``."""
    shards = Path(path) / "shards"
    shards.mkdir(parents=True, exist_ok=True)
    final, tmp = shards / f"{index:05d}", shards / f".{index:05d}.tmp"
    for stale in (tmp, final):  # a half-written shard, or one whose round was never recorded
        if stale.exists():
            shutil.rmtree(stale)
    data.memmap(tmp)
    files = {str(f.relative_to(tmp)): {"bytes": f.stat().st_size, "sha256": _digest(f)} for f in _files(tmp)}
    (tmp / ROUND_FILE).write_text(json.dumps({"round": index, "rows": data.batch_size[0], "record": record,
                                              "files": files}, indent=1))
    tmp.rename(final)
    return final


def finished_shards(path: str | Path) -> list[int]:
    """Indices of the complete shards under ``path`` (sorted)."""
    shards = Path(path) / "shards"
    if not shards.is_dir():
        return []
    return sorted(int(p.name) for p in shards.iterdir() if p.is_dir() and p.name.isdigit())


def read_round(path: str | Path, index: int) -> dict | None:
    """The ``round.json`` of shard ``index`` (None for a shard of format version 1, which has none)."""
    file = Path(path) / "shards" / f"{index:05d}" / ROUND_FILE
    return json.loads(file.read_text()) if file.is_file() else None


def _verified(path: Path, index: int, legacy: bool) -> Path:
    """The directory of shard ``index``, checked against its ``round.json``."""
    shard = path / "shards" / f"{index:05d}"
    if not shard.is_dir():
        raise ValueError(f"dataset at {path}: shard {shard} is recorded in metadata.json but missing; rerun the "
                         "generation command that made the dataset to search that round again")
    info = read_round(path, index)
    if info is None:
        if legacy:
            return shard
        raise ValueError(f"dataset at {path}: shard {shard} has no {ROUND_FILE} (its checksums); regenerate it")
    for name, expected in info["files"].items():
        file = shard / name
        if not file.is_file():
            raise ValueError(f"dataset at {path}: {file} is missing")
        size = file.stat().st_size
        if size != expected["bytes"]:
            raise ValueError(f"dataset at {path}: {file} is truncated or extended ({size} bytes, "
                             f"{expected['bytes']} written)")
        if _digest(file) != expected["sha256"]:
            raise ValueError(f"dataset at {path}: {file} was altered since it was written (SHA-256 mismatch)")
    return shard


def write_metadata(path: str | Path, metadata: dict) -> None:
    """Write ``metadata.json`` atomically, adding the format version."""
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    atomic_write_text(path / "metadata.json", json.dumps({**metadata, "format_version": FORMAT_VERSION}, indent=2))


def read_metadata(path: str | Path, task: str | None = None, action_mode: str | None = None) -> dict:
    """The metadata of the dataset at ``path``, checked against ``task``, ``action_mode`` and the format version.

    Raises:
        FileNotFoundError: if ``path`` holds no dataset.
        ValueError: if the dataset was built for another task or action mode, or in another format version.
    """
    file = Path(path) / "metadata.json"
    if not file.is_file():
        raise FileNotFoundError(f"no RTG dataset at {path} (missing metadata.json)")
    try:
        meta = json.loads(file.read_text())
    except json.JSONDecodeError as error:
        raise ValueError(f"{file} is not valid JSON ({error})") from None
    version = meta.get("format_version")
    if version not in _READABLE:
        raise ValueError(f"{file} has format version {version!r}; this rtg reads versions {_READABLE}")
    if task is not None and meta.get("task") != task:
        raise ValueError(f"{file}: the dataset was generated for task {meta.get('task')!r}, not {task!r}")
    mode = meta.get("config", {}).get("action_mode", "discrete")  # (datasets older than action_mode are discrete)
    if action_mode is not None and mode != action_mode:
        raise ValueError(f"{file}: the dataset holds {mode} actions, not {action_mode} ones; generate one with "
                         f"action_mode={action_mode!r}")
    return meta


def is_complete(meta: dict) -> bool:
    """Whether the generation that wrote ``meta`` reached its target (datasets of version 1 say nothing: True)."""
    return meta.get("complete", True)


def load_dataset(path: str | Path, task: str | None = None, action_mode: str | None = None,
                 partial: bool = False) -> TensorDict:
    """All transitions of the dataset at ``path`` as one TensorDict (see :func:`rtg.search.beam_search`):
    the shards of the rounds its metadata records, each checked against its checksums.

    Args:
        path: the dataset directory (``recipes/generate.py --out``).
        task: if given, the task the dataset must have been generated for.
        action_mode: if given, the env action mode (``"discrete"`` or ``"continuous"``) it must hold.
        partial: also load a dataset whose generation was interrupted (its finished rounds).

    Raises:
        ValueError: if the metadata names another task or action mode, if a recorded shard is
            missing, truncated or altered (the message names the file), or if the generation has
            not finished and ``partial`` is False.

    Example:
        >>> import tempfile, torch, rtg
        >>> from rtg.search import beam_search, load_dataset
        >>> from rtg.search.dataset import write_metadata, write_shard
        >>> env = rtg.make_env("gathering", seed=0)
        >>> g = torch.Generator().manual_seed(0)
        >>> data = beam_search(env, env.task.sample_goal_states(1, g), env.task.sample_initial_states(1, g),
        ...                    breadth=1, depth=1)
        >>> out = tempfile.mkdtemp()
        >>> _ = write_shard(out, 0, data); write_metadata(out, {"task": "gathering", "rounds": [{"round": 0}]})
        >>> load_dataset(out, task="gathering").batch_size == data.batch_size
        True
    """
    path = Path(path)
    meta = read_metadata(path, task, action_mode)
    if not partial and not is_complete(meta):
        raise ValueError(f"dataset at {path} is unfinished: {meta.get('transitions', 0)} of its target "
                         f"{meta.get('target_transitions')} transitions (its generation was interrupted); rerun the "
                         "generation command to finish it, or pass partial=True")
    legacy = meta.get("format_version") == 1
    shards = [r["round"] for r in meta["rounds"]] if "rounds" in meta else finished_shards(path)
    if not shards:
        raise ValueError(f"dataset at {path} has no finished shards")
    parts, offset = [], 0
    for i in shards:
        part = TensorDict.load_memmap(_verified(path, i, legacy)).to_tensordict()
        if "parent" in part.keys():  # rows of a shard point within it; make them point within the dataset
            part["parent"] = torch.where(part["parent"] >= 0, part["parent"] + offset, part["parent"])
        parts.append(part)
        offset += part.batch_size[0]
    return torch.cat(parts)
