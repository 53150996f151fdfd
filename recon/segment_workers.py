"""Independent jobs (segments of a recording, skeletons of an ensemble) side by side in processes.

The segments of a reconstruction are independent (each learns its own noise), and so are the
skeletons of an ensemble; only the smoother inside one of them is sequential. :func:`ordered_map`
runs such jobs in ``workers`` worker processes and yields their results in submission order.
At most ``workers`` jobs are in flight (submitted, their results not yet consumed), so memory
stays bounded by about ``workers`` jobs' working sets, however long the recording.

The workers are spawned, not forked (a fork of a process with torch's and numba's thread
pools running is unsafe); each starts with torch and BLAS single-threaded and ``cores //
workers`` numba threads, so the workers together use the machine's cores once; their log
records are handed to this process's handlers. Starting a worker costs a few seconds
(imports and loading the cached compiled kernels), so this pays for recordings of several
segments, not for one.
"""

from __future__ import annotations

import logging
import multiprocessing
import os
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import Future, ProcessPoolExecutor
from logging.handlers import QueueHandler, QueueListener
from typing import TypeVar

log = logging.getLogger(__name__)

Job = TypeVar("Job")
Result = TypeVar("Result")


def available_cores() -> int:
    """Cores this process may run on (its CPU affinity where the platform reports it)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:          # not on Linux
        return os.cpu_count() or 1


def _initialise_worker(numba_threads: int, log_queue, log_level: int) -> None:
    """Thread limits and log forwarding of one worker process (run once when it starts)."""
    import torch

    root = logging.getLogger()
    root.handlers[:] = [QueueHandler(log_queue)]      # the parent's handlers print them
    root.setLevel(log_level)

    torch.set_num_threads(1)
    try:
        from threadpoolctl import threadpool_limits

        threadpool_limits(limits=1, user_api="blas")
    except ImportError:             # threadpoolctl is a dependency; be safe anyway
        pass
    from recon.compiled_measurement import limit_kernel_threads

    limit_kernel_threads(numba_threads)


def ordered_map(function: Callable[[Job], Result], jobs: Iterable[Job], workers: int
                ) -> Iterator[tuple[Job, Future]]:
    """Run ``function(job)`` for every job, ``workers`` at a time, in worker processes.

    Parameters
    ----------
    function
        A module-level function (it is pickled by reference); its argument and result are
        pickled between the processes (trusted: our own child processes).
    jobs
        Consumed lazily, one job ahead per free worker.
    workers
        Number of worker processes (>= 2; for one, call ``function`` directly).

    Yields
    ------
    (job, future)
        In the order of ``jobs``, each once its future is done; ``future.result()`` returns
        the result or raises the job's exception, so the caller decides what a failed job
        means. Closing the iterator early cancels the jobs not started and waits for the
        running ones.
    """
    if workers < 2:
        raise ValueError(f"ordered_map needs at least 2 workers; got {workers}")
    threads = max(1, available_cores() // workers)
    log.info("running jobs in %d worker processes, %d compiled-kernel thread(s) each", workers, threads)
    context = multiprocessing.get_context("spawn")
    root = logging.getLogger()
    log_queue = context.Queue()
    listener = QueueListener(log_queue, *root.handlers, respect_handler_level=True)
    listener.start()
    pool = ProcessPoolExecutor(max_workers=workers, mp_context=context, initializer=_initialise_worker,
                               initargs=(threads, log_queue, root.getEffectiveLevel()))
    pending: deque[tuple[Job, Future]] = deque()
    source = iter(jobs)
    try:
        for job in source:
            pending.append((job, pool.submit(function, job)))
            if len(pending) >= workers:
                break
        while pending:
            job, future = pending.popleft()
            future.exception()                  # wait for it (without raising here)
            for following in source:            # keep every worker busy: one more job in
                pending.append((following, pool.submit(function, following)))
                break
            yield job, future
    finally:
        pool.shutdown(wait=True, cancel_futures=True)
        listener.stop()
        log_queue.close()
