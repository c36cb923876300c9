"""The forked background worker that runs the training's evaluations."""

from __future__ import annotations

import os
import time
from typing import Any

import pytest

from training.background import BackgroundWorker, background_available

pytestmark = pytest.mark.skipif(not background_available(), reason="needs fork (Linux)")

STATE = {"offset": 100}  # built before the fork: the worker sees it without pickling


def _add_offset(job: Any) -> Any:
    if job == "fail":
        raise ValueError("job refused")
    if job == "die":
        os._exit(3)
    if job == "slow":
        time.sleep(0.5)
        return "slow done"
    return job + STATE["offset"]


def test_results_come_back_in_order_from_the_inherited_state() -> None:
    worker = BackgroundWorker(_add_offset, "test worker")
    try:
        STATE["offset"] = -1  # after the fork: the worker keeps its own copy
        for job in range(5):
            worker.submit(job)
        assert worker.pending == 5
        assert worker.wait() == [100, 101, 102, 103, 104]
        assert worker.pending == 0 and worker.ready() == []
    finally:
        STATE["offset"] = 100
        worker.close()


def test_ready_does_not_wait() -> None:
    worker = BackgroundWorker(_add_offset, "test worker")
    try:
        worker.submit("slow")
        start = time.perf_counter()
        assert worker.ready() == []
        assert time.perf_counter() - start < 0.25
        assert worker.wait() == ["slow done"]
    finally:
        worker.close()


def test_a_failed_job_raises_with_the_workers_traceback_and_the_worker_goes_on() -> None:
    worker = BackgroundWorker(_add_offset, "test worker")
    try:
        worker.submit("fail")
        worker.submit(1)
        with pytest.raises(RuntimeError, match=r"(?s)test worker process failed.*ValueError: "
                                               r"job refused"):
            worker.wait()
        assert worker.wait() == [101]
    finally:
        worker.close()


def test_a_dead_worker_is_an_error_naming_it() -> None:
    worker = BackgroundWorker(_add_offset, "test worker")
    worker.submit("die")
    with pytest.raises(RuntimeError, match=r"test worker process exited unexpectedly \(exit "
                                           r"code 3\)"):
        worker.wait()
    worker.close()  # a dead worker closes quietly


def test_close_stops_the_process() -> None:
    worker = BackgroundWorker(_add_offset, "test worker")
    process = worker._process
    worker.close()
    assert not process.is_alive() and process.exitcode == 0


def _available_in_a_pool_worker(_: Any) -> bool:
    return background_available()


def test_not_available_in_a_daemonic_pool_worker() -> None:
    import multiprocessing

    with multiprocessing.get_context("fork").Pool(1) as pool:
        assert pool.map(_available_in_a_pool_worker, [0]) == [False]


def test_the_worker_exits_when_its_caller_dies(tmp_path: Any) -> None:
    """A caller killed without closing the worker (SIGKILL, out of memory) leaves no orphan:
    the worker sees its pipe close."""
    import subprocess
    import sys

    script = ("import os, sys; from training.background import BackgroundWorker; "
              "worker = BackgroundWorker(abs, 'orphan test'); "
              "print(worker._process.pid, flush=True); os._exit(0)")
    out = tmp_path / "pid.txt"  # a file, not a pipe: a surviving worker would hold a pipe open
    with out.open("w") as stdout:
        subprocess.run([sys.executable, "-c", script], stdout=stdout, timeout=60, check=True)
    pid = int(out.read_text().split()[0])
    deadline = time.monotonic() + 10
    while time.monotonic() < deadline:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return
        time.sleep(0.05)
    os.kill(pid, 9)
    pytest.fail(f"the worker {pid} outlived its caller")
