"""rtg.sim.work_sharing: chunks taken by two threads, and compiled pushes that come out the same shared."""

import threading
import time
from concurrent.futures import ThreadPoolExecutor

import pytest
import torch

import rtg
from rtg.sim.work_sharing import SharedChunks, run_shared, share_with


def _pool(chunks: SharedChunks) -> ThreadPoolExecutor:
    return ThreadPoolExecutor(1, initializer=share_with, initargs=(chunks,))


def pool_thread(pool: ThreadPoolExecutor) -> int:
    return pool.submit(threading.get_ident).result()


def test_every_chunk_runs_once_and_an_error_in_either_thread_reaches_run():
    chunks, seen, lock = SharedChunks(), [], threading.Lock()

    def work(i: int) -> None:
        time.sleep(0.002)  # (long enough for the helping thread to wake and take its share)
        with lock:
            seen.append((i, threading.get_ident()))

    with _pool(chunks) as pool:
        for _ in range(20):
            future = pool.submit(run_shared, work, 16)
            chunks.help_until(future)
            assert future.result() is True
        assert sorted(i for i, _ in seen) == sorted(list(range(16)) * 20)
        assert {ident for _, ident in seen} == {threading.get_ident(), pool_thread(pool)}  # both took chunks

        def failing(i: int) -> None:
            if i == 3:
                raise ArithmeticError("chunk 3")

        future = pool.submit(run_shared, failing, 8)
        chunks.help_until(future)
        with pytest.raises(ArithmeticError, match="chunk 3"):
            future.result()
    assert run_shared(work, 4) is False  # (no SharedChunks on this thread: the caller runs it whole)


@pytest.mark.parametrize("task", ["gathering", "artmanip"])
def test_a_shared_compiled_push_equals_the_push_of_one_thread_bit_for_bit(task):
    env = rtg.make_env(task, num_envs=12, seed=0)
    td = env.reset()
    td["action"] = torch.randint(env.num_actions, (12,), generator=torch.Generator().manual_seed(1))
    alone = env.step(td.clone())
    chunks = SharedChunks()
    with _pool(chunks) as pool:
        future = pool.submit(env.step, td.clone())
        chunks.help_until(future)
        shared = future.result()
    assert torch.equal(shared["next", "observation"], alone["next", "observation"])
    assert torch.equal(shared["next", "reward"], alone["next", "reward"])
