"""Writing files so that a kill at any moment loses nothing: atomic replacement and one writer per folder."""

from __future__ import annotations

import contextlib
import fcntl
import os
from collections.abc import Iterator
from pathlib import Path

__all__ = ["atomic_write_text", "exclusive_lock"]


def atomic_write_text(path: str | Path, text: str) -> None:
    """Replace ``path`` by ``text`` in one step: a reader (or a kill) sees the old file or the new one.

    Example:
        >>> import tempfile
        >>> f = Path(tempfile.mkdtemp()) / "a.txt"
        >>> atomic_write_text(f, "one"); atomic_write_text(f, "two"); f.read_text()
        'two'
    """
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "w") as f:
        f.write(text)
        f.flush()
        os.fsync(f.fileno())
    tmp.replace(path)


@contextlib.contextmanager
def exclusive_lock(folder: str | Path, what: str) -> Iterator[None]:
    """Hold ``folder/.lock`` while writing to ``folder``, so that two processes never write one folder.

    The lock dies with its process (``flock``), so a killed run never leaves a stale one. Taking it
    also proves the folder writable before any work starts.

    Args:
        folder: the folder (created if missing).
        what: what writes there, for the error message (e.g. ``"a dataset generation"``).

    Raises:
        PermissionError: if ``folder`` cannot be written.
        RuntimeError: if another process holds the lock.

    Example:
        >>> import tempfile
        >>> folder = tempfile.mkdtemp()
        >>> with exclusive_lock(folder, "an example"):
        ...     pass
    """
    folder = Path(folder)
    try:
        folder.mkdir(parents=True, exist_ok=True)
        handle = open(folder / ".lock", "a+")
    except OSError as error:
        raise PermissionError(f"cannot write to {folder}: {error.strerror}; choose a writable folder") from error
    with handle:
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            handle.seek(0)
            holder = handle.read().strip() or "another process"
            raise RuntimeError(f"{folder} is in use by {what} ({holder}); wait for it or use another folder") from None
        handle.seek(0)
        handle.truncate()
        handle.write(f"pid {os.getpid()}")
        handle.flush()
        try:
            yield
        finally:
            fcntl.flock(handle, fcntl.LOCK_UN)
