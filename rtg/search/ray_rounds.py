"""Generation rounds as Ray tasks: the same rounds and shards as local worker processes, on a cluster.

Each round is one task of one CPU that runs single-threaded (as a local worker does, so its
arithmetic, and the dataset, are the same) and ships back its transitions and record; the driver
writes the shard and the metadata, so the workers need no shared disk. What goes out per task is
the round's settings (a few hundred bytes); what comes back is its shard (about 1 MB per 1,000
transitions). A task lost with its worker process is retried by Ray (``MAX_RETRIES``); finished
rounds are on disk and never redone, and an interrupted generation resumes from them.

Needs the optional extra: ``pip install -e ".[ray]"``; :func:`rtg.distributed.connect` joins a cluster.
"""

from __future__ import annotations

import ray

from rtg.distributed import connect
from rtg.search.dataset import write_shard
from rtg.search.generate import SINGLE_THREADED, schedule, search_round

MAX_RETRIES = 3  # times a round lost with its worker (killed, out of memory, node gone) is started again


@ray.remote(num_cpus=1, max_retries=MAX_RETRIES, runtime_env={"env_vars": SINGLE_THREADED})
def _round_task(search: tuple, r: int):
    return search_round(*search, r)


def run_in_ray(job: tuple, todo, workers: int, short, record, bar) -> None:
    """:func:`rtg.search.generate.schedule` over Ray tasks, ``workers`` in flight."""
    connect(num_cpus=workers)
    out, search = job[0], job[1:]  # (the workers get the search settings, not the driver's folder)

    def result(ref) -> dict:
        data, entry = ray.get(ref)
        write_shard(out, entry["round"], data, entry)
        return entry

    schedule(lambda r: _round_task.remote(search, r), lambda ref: bool(ray.wait([ref], timeout=0)[0]),
             result, lambda ref: ray.cancel(ref, force=True), todo, workers, short, record, bar)
