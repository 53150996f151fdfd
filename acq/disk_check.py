"""Check before a recording that the target disk is fast enough and has room.

Examples
--------
>>> check_disk("/data/sessions", required_mb_per_s=300.0, free_needed_gb=50.0)  # doctest: +SKIP
"""

from __future__ import annotations

import logging
import os
import shutil
import time
import uuid
from pathlib import Path

import numpy as np

from lab.errors import HardwareError

__all__ = ["DiskCheck", "check_disk", "free_gb", "measure_write_rate"]

log = logging.getLogger(__name__)

_MB = 1_000_000  # MB/s and GB are decimal, as disk vendors quote them
_BLOCK_MB = 4


def free_gb(directory: str | os.PathLike[str]) -> float:
    """Free space available to this user in ``directory``, GB (10**9 bytes)."""
    return shutil.disk_usage(directory).free / 1e9


def measure_write_rate(directory: str | os.PathLike[str], megabytes: int = 64) -> float:
    """Write a temporary file of random bytes with ``fsync`` and return the rate, MB/s.

    Parameters
    ----------
    directory
        Where recordings will go; the test file is created there and removed.
    megabytes
        Size of the test file, MB (10**6 bytes), written in 4 MB blocks.

    Returns
    -------
    float
        Sustained write rate including the final ``fsync``, MB/s.

    Raises
    ------
    HardwareError
        If the directory does not exist or cannot be written.
    """
    directory = Path(directory)
    if megabytes < 1:
        raise ValueError(f"megabytes must be >= 1, got {megabytes}")
    if not directory.is_dir():
        raise HardwareError(f"recording directory '{directory}' does not exist")
    block = np.random.default_rng().integers(0, 256, _BLOCK_MB * _MB, dtype=np.uint8).tobytes()
    path = directory / f".kinelab-disk-check-{uuid.uuid4().hex[:12]}"
    remaining = megabytes * _MB
    try:
        start = time.perf_counter()
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
        try:
            while remaining > 0:
                n = os.write(fd, block[:min(remaining, len(block))])
                remaining -= n
            os.fsync(fd)
        finally:
            os.close(fd)
        elapsed = time.perf_counter() - start
    except OSError as exc:
        raise HardwareError(f"cannot write the disk test file in '{directory}': {exc}") from exc
    finally:
        path.unlink(missing_ok=True)
    rate = megabytes / max(elapsed, 1e-9)
    log.info("disk write rate in %s: %.1f MB/s (%d MB with fsync in %.3f s)",
             directory, rate, megabytes, elapsed)
    return rate


class DiskCheck:
    """Result of :func:`check_disk`: measured write rate (MB/s) and free space (GB)."""

    def __init__(self, mb_per_s: float, free_gb: float) -> None:
        self.mb_per_s = mb_per_s
        self.free_gb = free_gb

    def __repr__(self) -> str:
        return f"DiskCheck(mb_per_s={self.mb_per_s:.1f}, free_gb={self.free_gb:.1f})"


def check_disk(directory: str | os.PathLike[str], required_mb_per_s: float,
               free_needed_gb: float, *, megabytes: int = 64) -> DiskCheck:
    """Refuse a recording directory that is too slow or too full.

    Parameters
    ----------
    directory
        Where the session file will be written.
    required_mb_per_s
        Write rate the recording needs (e.g. cameras x height x width x fps / 1e6), MB/s.
    free_needed_gb
        Free space the recording needs, GB.
    megabytes
        Size of the write test, MB (see :func:`measure_write_rate`).

    Returns
    -------
    DiskCheck
        The measured rate and free space when both suffice.

    Raises
    ------
    HardwareError
        If the directory is missing or unwritable, has less than ``free_needed_gb``
        free, or writes slower than ``required_mb_per_s``; the message gives the
        measured and needed numbers and the free space.
    """
    directory = Path(directory)
    if not directory.is_dir():
        raise HardwareError(f"recording directory '{directory}' does not exist")
    free = free_gb(directory)
    if free < free_needed_gb:
        raise HardwareError(f"disk of '{directory}' has {free:.1f} GB free but the recording "
                            f"needs {free_needed_gb:.1f} GB; free space or choose another disk")
    rate = measure_write_rate(directory, megabytes)
    if rate < required_mb_per_s:
        raise HardwareError(f"disk of '{directory}' writes {rate:.1f} MB/s (measured with "
                            f"fsync, {megabytes} MB) but the recording needs "
                            f"{required_mb_per_s:.1f} MB/s; {free:.1f} GB free. Use a faster "
                            "disk or fewer/smaller/slower cameras")
    return DiskCheck(rate, free)
