"""Independent jobs (segments of a recording, skeletons of an ensemble) side by side in processes.

The segments of a reconstruction are independent (each learns its own noise), and so are the
skeletons of an ensemble; only the smoother inside one of them is sequential. :func:`ordered_map`
runs such jobs in ``workers`` worker processes and yields their results in submission order.
A new job starts whenever a worker is free, and at most ``2 * workers`` jobs are held at a
time (running, or finished and waiting for an earlier one), so memory stays bounded by a few
jobs' working sets per worker, however long the recording.

The workers are spawned, not forked (a fork of a process with torch's and numba's thread
pools running is unsafe): a script that uses them needs the usual ``if __name__ ==
"__main__":`` guard. Each starts with torch and BLAS single-threaded and ``cores // workers``
numba threads, so the workers together use the machine's cores once; it ignores SIGINT (the
parent handles Ctrl-C and ends them), and its log records go back to this process, where the
logger of the same name decides whether to show them (so the CLI's ``-q``/``-v`` apply).
Starting a worker costs a few seconds (imports and loading the cached compiled kernels), so
this pays for recordings of several segments, not for one.
"""

from __future__ import annotations

import logging
import multiprocessing
import os
import signal
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from logging.handlers import QueueHandler, QueueListener
from typing import TypeVar

from lab.errors import LabError

log = logging.getLogger(__name__)

Job = TypeVar("Job")
Result = TypeVar("Result")


def available_cores() -> int:
    """The number of cores this process may run on (its CPU affinity where the platform
    reports it; CPU quotas of a container are not seen)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:          # not on Linux
        return os.cpu_count() or 1


def _lowest_enabled_level() -> int:
    """The lowest level any logger of this process lets through (the workers send from there)."""
    levels = [logging.getLogger().getEffectiveLevel()]
    levels += [logger.level for logger in logging.Logger.manager.loggerDict.values()
               if isinstance(logger, logging.Logger) and logger.level != logging.NOTSET]
    return max(1, min(levels))


class _ToOwnLogger(logging.Handler):
    """Hands a worker's record to this process's logger of the same name (its level and its
    handlers, through propagation, decide)."""

    def emit(self, record: logging.LogRecord) -> None:
        logger = logging.getLogger(record.name)
        if logger.isEnabledFor(record.levelno):
            logger.handle(record)


def _initialise_worker(numba_threads: int, log_queue, log_level: int) -> None:
    """Signals, log forwarding and thread limits of one worker process (run once at its start)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    root = logging.getLogger()
    root.handlers[:] = [QueueHandler(log_queue)]
    root.setLevel(log_level)
    from recon.compiled_measurement import limit_kernel_threads
    from recon.threads import limit_process_to_one_thread

    limit_process_to_one_thread()
    limit_kernel_threads(numba_threads)


def _end_workers(pool: ProcessPoolExecutor) -> None:
    """Stop the pool now: cancel what has not started and end the running workers."""
    terminate = getattr(pool, "terminate_workers", None)          # Python >= 3.14
    if terminate is not None:
        terminate()
        return
    # before shutdown(), which forgets them: the pool's own worker processes (our children)
    processes = list((getattr(pool, "_processes", None) or {}).values())
    pool.shutdown(wait=False, cancel_futures=True)
    for process in processes:
        if process.is_alive():
            process.terminate()
    for process in processes:
        process.join(timeout=10)


def ordered_map(function: Callable[[Job], Result], jobs: Iterable[Job], workers: int
                ) -> Iterator[tuple[Job, Future]]:
    """Run ``function(job)`` for every job in ``workers`` worker processes.

    Parameters
    ----------
    function
        A module-level function (pickled by reference); its argument and result are pickled
        between the processes (trusted: our own child processes).
    jobs
        Consumed lazily, as workers become free.
    workers
        Number of worker processes (>= 2; for one, call ``function`` directly).

    Yields
    ------
    (job, future)
        In the order of ``jobs``, each once its future is done; ``future.result()`` returns
        the result or raises the job's exception, so the caller decides what a failed job
        means.

    Raises
    ------
    LabError
        If a worker process died (killed for memory, or crashed).

    Notes
    -----
    When the caller stops early (closes the iterator, or raises while consuming it, Ctrl-C
    included), the jobs not started are cancelled and the running workers are ended; after
    the last job, the workers exit normally.
    """
    if workers < 2:
        raise ValueError(f"ordered_map needs at least 2 workers; got {workers}")
    cores = available_cores()
    if workers > cores:
        log.warning("%d worker processes on %d cores: they will share the cores (and each holds its own "
                    "memory)", workers, cores)
    threads = max(1, cores // workers)
    log.info("running jobs in %d worker processes, %d compiled-kernel thread(s) each", workers, threads)
    context = multiprocessing.get_context("spawn")
    log_queue = context.Queue()
    listener = QueueListener(log_queue, _ToOwnLogger())
    listener.start()
    pool = ProcessPoolExecutor(max_workers=workers, mp_context=context, initializer=_initialise_worker,
                               initargs=(threads, log_queue, _lowest_enabled_level()))
    held: deque[tuple[Job, Future]] = deque()
    source = iter(jobs)
    exhausted = False
    finished = False
    try:
        while True:
            # start jobs while a worker is free and the held results stay bounded
            while not exhausted and len(held) < 2 * workers and sum(not f.done() for _, f in held) < workers:
                job = next(source, _END)
                if job is _END:
                    exhausted = True
                    break
                held.append((job, pool.submit(function, job)))
            if not held:
                break
            job, future = held[0]
            if not future.done():
                wait([f for _, f in held if not f.done()], return_when=FIRST_COMPLETED)
                continue
            held.popleft()
            if isinstance(future.exception(), BrokenProcessPool):
                raise LabError(_WORKER_DIED)
            yield job, future
        finished = True
    except BrokenProcessPool:
        raise LabError(_WORKER_DIED) from None
    finally:
        try:
            if finished:
                pool.shutdown(wait=True)
            else:
                _end_workers(pool)
        finally:
            listener.stop()
            log_queue.close()


_END = object()
_WORKER_DIED = ("a reconstruction worker process died (killed for lack of memory?); run with fewer --workers "
                "or a smaller --segment-frames")
