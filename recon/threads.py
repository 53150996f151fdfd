"""Thread limits for the many small tensor operations of sequential algorithms.

torch's intra-op threads and OpenBLAS's threads only pay off on large tensors; on the
50x50 to 100x100 matrices of a Kalman filter step they spin and wait, and on a busy
2-core machine that made the filter more than ten times slower (measured: 2.9 s with one
thread against 42 s with two for the same EM run). :func:`single_threaded` limits both for
the duration of a block and restores the previous settings; :func:`limit_process_to_one_thread`
sets both for good (a worker process that only runs such algorithms).
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import torch
from threadpoolctl import threadpool_limits


@contextmanager
def single_threaded() -> Iterator[None]:
    """Run the block with one torch intra-op thread and one BLAS thread."""
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        with threadpool_limits(limits=1, user_api="blas"):
            yield
    finally:
        torch.set_num_threads(previous)


def limit_process_to_one_thread() -> None:
    """One torch intra-op thread and one BLAS thread from now on, for the whole process."""
    torch.set_num_threads(1)
    threadpool_limits(limits=1, user_api="blas")
