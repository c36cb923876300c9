"""Ray, for ``ccbf eval --backend ray`` and ``ccbf train --backend rllib``.

Ray is the optional extra ``ccbf-env[ray]``; it is imported only here and in
:mod:`training.rllib_train`, and only when a Ray backend runs.

:func:`ray_session` connects to a cluster (``address``: ``"auto"``, ``"HOST:6379"`` or a
``ray://`` client address, or the ``RAY_ADDRESS`` environment variable) or starts a local
instance on this machine's CPUs when none is given, and shuts down only what it started. Every
node of a cluster needs the same ccbf-env installed (``pip install "ccbf-env[ray]"``), since
workers import ``ccbf_env``, ``policies`` and ``training`` by name.
"""

from __future__ import annotations

import logging
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from typing import Any, TypeVar

from ccbf_env.errors import DependencyNotInstalled

RAY_INSTALL = 'pip install torch==2.13.0 && pip install "ccbf-env[ray]"'

Job = TypeVar("Job")


def import_ray() -> Any:
    """The ``ray`` module, or :class:`DependencyNotInstalled` with the install command."""
    try:
        import ray
    except ImportError as exc:
        raise DependencyNotInstalled(f"the Ray backends need ray: {RAY_INSTALL}") from exc
    return ray


@contextmanager
def ray_session(address: str | None = None) -> Iterator[Any]:
    """Ray connected to ``address`` (None: ``RAY_ADDRESS`` or a new local instance).

    An already initialised Ray (a user's own ``ray.init``) is used as it is and left running.
    """
    ray = import_ray()
    if ray.is_initialized():
        yield ray
        return
    ray.init(address=address, include_dashboard=False, logging_level=logging.WARNING)
    try:
        yield ray
    finally:
        ray.shutdown()


def run_tasks(function: Callable[[Job], dict[str, Any]], jobs: Sequence[Job],
              address: str | None = None,
              on_result: Callable[[], None] = lambda: None) -> list[dict[str, Any]]:
    """``function(job)`` for every job as Ray tasks (one CPU each); results in job order.

    Parameters
    ----------
    function : a module-level function (workers import it by name).
    jobs : picklable arguments, one task each.
    address : the cluster (see :func:`ray_session`).
    on_result : called once per finished task, in completion order (progress).

    Raises
    ------
    Whatever ``function`` raised in a worker, re-raised here (Ray's ``RayTaskError`` wraps it
    and is an instance of the original exception class).
    """
    with ray_session(address) as ray:
        task = ray.remote(num_cpus=1)(function)
        pending = {task.remote(job): k for k, job in enumerate(jobs)}
        results: list[dict[str, Any] | None] = [None] * len(jobs)
        while pending:
            done, _ = ray.wait(list(pending), num_returns=1)
            for ref in done:
                results[pending.pop(ref)] = ray.get(ref)
                on_result()
    return results  # type: ignore[return-value]  # every slot was filled
