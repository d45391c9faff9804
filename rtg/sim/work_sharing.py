"""Work split into chunks that the thread running it and one helping thread take from one queue.

``recipes/train.py --overlap`` steps the envs on a thread of their own while the main thread takes
the gradient steps; where the pushes cost more than those steps (Gathering late in a run), the main
thread would then wait idle. Instead it helps: :meth:`SharedChunks.help_until` takes the compiled
push's remaining batch elements (:func:`rtg.sim.fast_push.drive_pusher_compiled` splits its batch
through :func:`run_shared` on a thread registered with :func:`share_with`) until the env step is
done. Each element of a push is computed alone, so the result does not depend on who computed it.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from concurrent.futures import Future

import numba

__all__ = ["SharedChunks", "run_shared", "share_with"]

_REGISTERED = threading.local()


class _Job:
    def __init__(self, work: Callable[[int], None], count: int):
        self.work, self.count = work, count
        self.taken = self.done = 0
        self.error: BaseException | None = None


class SharedChunks:
    """``run(work, count)`` calls ``work(i)`` for every i < count, taking the chunks in turn with a thread
    inside :meth:`help_until` (which runs them with numba on one thread).

    Example:
        >>> from concurrent.futures import ThreadPoolExecutor
        >>> chunks, seen = SharedChunks(), []
        >>> with ThreadPoolExecutor(1) as pool:
        ...     future = pool.submit(chunks.run, seen.append, 8)
        ...     chunks.help_until(future)
        >>> sorted(seen)
        [0, 1, 2, 3, 4, 5, 6, 7]
    """

    def __init__(self):
        self._changed = threading.Condition()
        self._job: _Job | None = None

    def run(self, work: Callable[[int], None], count: int) -> None:
        """``work(i)`` for i < count, here and in the helping thread; returns when all are done and raises
        the first error any of them raised."""
        job = _Job(work, count)
        with self._changed:
            self._job = job
            self._changed.notify_all()
        try:
            while self._take_one(job):
                pass
            with self._changed:
                self._changed.wait_for(lambda: job.done == job.taken)
        finally:
            with self._changed:
                self._job = None
        if job.error is not None:
            raise job.error

    def help_until(self, future: Future) -> None:
        """Take chunks of the work that ``run`` posts until ``future`` is done (then return without
        waiting for its result)."""
        future.add_done_callback(lambda _: self._notify())
        threads = numba.get_num_threads()
        numba.set_num_threads(1)  # (the other core runs the env thread)
        try:
            while True:
                with self._changed:
                    self._changed.wait_for(lambda: future.done() or self._open() is not None)
                    job = self._open()
                    if job is None:
                        return
                self._take_one(job)
        finally:
            numba.set_num_threads(threads)

    def _open(self) -> _Job | None:
        job = self._job
        return job if job is not None and job.taken < job.count and job.error is None else None

    def _take_one(self, job: _Job) -> bool:
        """Run the next chunk of ``job``; False when none is left."""
        with self._changed:
            if job.taken >= job.count or job.error is not None:
                return False
            index, job.taken = job.taken, job.taken + 1
        try:
            job.work(index)
        except BaseException as error:  # (handed to run's caller)
            job.error = job.error or error
        with self._changed:
            job.done += 1
            self._changed.notify_all()
        return True

    def _notify(self) -> None:
        with self._changed:
            self._changed.notify_all()


def share_with(chunks: SharedChunks | None) -> None:
    """Make :func:`run_shared` on the calling thread split its work through ``chunks`` (None: no longer)."""
    _REGISTERED.chunks = chunks


def run_shared(work: Callable[[int], None], count: int) -> bool:
    """``work(i)`` for i < count through the calling thread's :class:`SharedChunks`; False (nothing run)
    where none is registered."""
    chunks = getattr(_REGISTERED, "chunks", None)
    if chunks is None:
        return False
    chunks.run(work, count)
    return True
