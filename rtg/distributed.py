"""Ray, for work that outgrows one machine: connecting, and commands run as Ray tasks.

Needs the optional extra: ``pip install -e ".[ray]"``. On one machine a local Ray instance is
started; on a cluster (``ray start --head`` on one node, ``ray start --address HEAD:6379`` on the
others) pass its address. Generation rounds (:mod:`rtg.search.ray_rounds`) ship their results back
to the driver; commands (:func:`submit_command`) write where they run, so across machines they need
the checkout and the results folder on a shared disk.
"""

from __future__ import annotations

import os
import subprocess

import ray


def connect(address: str | None = None, num_cpus: int | None = None) -> int:
    """Connect this process to Ray (a cluster at ``address``, else a local instance of ``num_cpus``
    CPUs) unless it is already; returns the CPUs the instance has.

    A local instance runs its workers at normal priority, as local worker processes do (Ray's
    default niceness, 15, starves them beside any other work on the machine).

    Example:
        >>> import ray
        >>> from rtg.distributed import connect
        >>> connect(num_cpus=1)
        1
        >>> ray.shutdown()
    """
    if not ray.is_initialized():
        if address is None:
            os.environ.setdefault("RAY_worker_niceness", "0")
            ray.init(num_cpus=num_cpus, include_dashboard=False, log_to_driver=False)
        else:
            ray.init(address=address, log_to_driver=False)
    return int(ray.cluster_resources().get("CPU", 0))


def address() -> str:
    """The address of the Ray instance this process is connected to (for a subprocess to join it)."""
    return ray.get_runtime_context().gcs_address


@ray.remote(max_retries=0)
def _run(argv: list[str], log: str, env: dict[str, str], cwd: str) -> int:
    with open(log, "a") as f:
        return subprocess.run(argv, stdout=f, stderr=subprocess.STDOUT, env=env, cwd=cwd).returncode


class RemoteCommand:
    """A command running as a Ray task of ``num_cpus`` CPUs, polled as a ``subprocess.Popen`` is."""

    def __init__(self, argv: list[str], log: str, env: dict[str, str], num_cpus: int):
        self._ref = _run.options(num_cpus=num_cpus).remote(argv, str(log), env, os.getcwd())
        self.returncode: int | None = None

    def poll(self) -> int | None:
        """The command's exit status once it has ended, else ``None``."""
        if self.returncode is None and ray.wait([self._ref], timeout=0)[0]:
            self.returncode = ray.get(self._ref)
        return self.returncode
