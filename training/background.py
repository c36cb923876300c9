"""Run jobs in one forked worker process while the caller goes on: the training's evaluations.

:class:`BackgroundWorker` forks one process that inherits the caller's objects (the eval env,
the model, the policy wrapper: nothing is pickled but each job's arguments and result), runs
the jobs it is sent one at a time, in order, and sends each result back. The caller collects
the results when it likes (:meth:`BackgroundWorker.ready`, :meth:`BackgroundWorker.wait`), so
an evaluation runs on a second CPU core while PPO goes on with the next rollout.

Fork is the start method because the worker must inherit what the caller built; it exists on
Linux, and :func:`background_available` says whether it can be used. The worker sets torch (if
the caller imported it) to one thread before it runs anything, as PyTorch's own forked
DataLoader workers do.
"""

from __future__ import annotations

import multiprocessing
import os
import signal
import sys
import traceback
from collections.abc import Callable
from multiprocessing.connection import Connection
from typing import Any


def background_available() -> bool:
    """Whether :class:`BackgroundWorker` can run here: fork, on Linux, and not inside a daemonic
    process (a ``multiprocessing.Pool`` worker), which may not have children."""
    return (sys.platform.startswith("linux") and "fork" in multiprocessing.get_all_start_methods()
            and not multiprocessing.current_process().daemon)


def background_pays() -> bool:
    """Whether a background worker can run here and has a CPU core of its own (this process
    may use more than one)."""
    return background_available() and len(os.sched_getaffinity(0)) > 1


class BackgroundWorker:
    """One forked process that runs ``run(job)`` for every job submitted, in order.

    Parameters
    ----------
    run : the function the worker calls; it (and everything it reaches) is inherited by the
        fork, as it is at construction.
    name : the process name (errors name it).

    Raises
    ------
    RuntimeError
        From :meth:`ready` or :meth:`wait`, if a job raised (with the worker's traceback) or the
        worker died.
    """

    def __init__(self, run: Callable[[Any], Any], name: str) -> None:
        if not background_available():
            raise RuntimeError("background workers need the fork start method (Linux) and a "
                               "process that may have children (not a daemonic one)")
        self.name = name
        context = multiprocessing.get_context("fork")
        self._conn, child = context.Pipe()
        self._process = context.Process(target=_serve, args=(child, self._conn, run),
                                        name=name, daemon=True)
        self._process.start()
        child.close()
        self.pending = 0

    def submit(self, job: Any) -> None:
        """Queue ``job`` (pickled) for the worker."""
        try:
            self._conn.send(job)
        except OSError as exc:
            raise self._died() from exc
        self.pending += 1

    def ready(self) -> list[Any]:
        """The results that have arrived, in submission order, without waiting."""
        results = []
        while self.pending and self._conn.poll():
            results.append(self._receive())
        return results

    def wait(self) -> list[Any]:
        """Every outstanding result, in submission order, waiting for them."""
        return [self._receive() for _ in range(self.pending)]

    def close(self, wait: bool = True) -> None:
        """Stop the worker: after its current job (``wait``, at most 30 s) or at once."""
        if self._process.is_alive():
            if wait:
                try:
                    self._conn.send(None)
                except OSError:
                    pass
                self._process.join(timeout=30)
            if self._process.is_alive():
                self._process.terminate()
                self._process.join()
        self._conn.close()

    def _receive(self) -> Any:
        try:
            ok, value = self._conn.recv()
        except (EOFError, OSError) as exc:
            raise self._died() from exc
        self.pending -= 1
        if not ok:
            raise RuntimeError(f"a job of the {self.name} process failed:\n{value}")
        return value


    def _died(self) -> RuntimeError:
        self._process.join(timeout=5)  # for its exit code
        return RuntimeError(f"the {self.name} process exited unexpectedly (exit code "
                            f"{self._process.exitcode})")


def _serve(conn: Connection, callers_end: Connection, run: Callable[[Any], Any]) -> None:
    """The worker's loop: run each job until None or the caller's end of the pipe closes
    (the caller exited or closed the worker)."""
    callers_end.close()  # the fork's copy: the pipe must close when the caller's does
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the caller's to handle
    torch = sys.modules.get("torch")
    if torch is not None:
        torch.set_num_threads(1)
    while True:
        try:
            job = conn.recv()
        except EOFError:
            return
        if job is None:
            return
        try:
            conn.send((True, run(job)))
        except Exception:  # sent back whole: the caller raises it with this traceback
            conn.send((False, traceback.format_exc()))
