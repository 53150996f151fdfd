"""Jobs in worker processes (recon.segment_workers): order, failures, early stop, crashes, logs.

The jobs are standard-library functions, so that the spawned workers can unpickle them.
"""

from __future__ import annotations

import logging
import math
import multiprocessing
import os
import time

import pytest

from lab.errors import LabError
from recon.segment_workers import ordered_map


def test_results_come_in_submission_order_while_a_slow_job_runs() -> None:
    # the later jobs finish first, beside the slow one; they still come after it
    out = [(job, future.result()) for job, future in ordered_map(time.sleep, [2.0, 0.1, 0.2, 0.1, 0.0], 2)]
    assert [job for job, _ in out] == [2.0, 0.1, 0.2, 0.1, 0.0] and all(r is None for _, r in out)
    values = [(job, future.result()) for job, future in ordered_map(math.factorial, [5, 0, 3], 2)]
    assert values == [(5, 120), (0, 1), (3, 6)]


def test_a_job_that_raises_keeps_its_exception_and_the_others_their_results() -> None:
    futures = list(ordered_map(math.factorial, [3, -1, 4], 2))
    assert futures[0][1].result() == 6 and futures[2][1].result() == 24
    with pytest.raises(ValueError):
        futures[1][1].result()


def test_stopping_early_ends_the_running_workers() -> None:
    stream = ordered_map(time.sleep, [0.0, 60.0, 60.0, 60.0], 2)
    job, future = next(stream)
    assert job == 0.0 and future.result() is None
    started = time.perf_counter()
    stream.close()                         # the 60 s jobs are ended, not waited for
    assert time.perf_counter() - started < 30.0
    assert not multiprocessing.active_children()


def test_a_worker_that_dies_is_a_clear_error() -> None:
    with pytest.raises(LabError, match="worker process died"):
        list(ordered_map(os._exit, [3, 3], 2))


def test_worker_log_records_reach_this_process_at_its_levels(caplog: pytest.LogCaptureFixture) -> None:
    logger = logging.getLogger("recon.test_segment_workers")
    caplog.set_level(logging.INFO, logger="recon")
    list(ordered_map(logger.info, ["shown at info"], 2))
    assert any(r.name == logger.name and r.getMessage() == "shown at info" for r in caplog.records)
    caplog.clear()
    caplog.set_level(logging.ERROR, logger="recon")
    list(ordered_map(logger.warning, ["hidden below error"], 2))
    assert not any(r.getMessage() == "hidden below error" for r in caplog.records)


def test_fewer_than_two_workers_is_refused() -> None:
    with pytest.raises(ValueError, match="2 workers"):
        next(ordered_map(math.factorial, [1], 1))
