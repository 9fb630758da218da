"""Running a benchmark on one core: the process pinned, one torch and one OpenCV thread."""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator

import cv2
import torch


@contextlib.contextmanager
def one_core() -> Iterator[str]:
    """Pin this process to its first allowed core (where the OS lets it) with one torch and one OpenCV thread;
    yields what it runs on, and restores all three after."""
    threads, cv2_threads = torch.get_num_threads(), cv2.getNumThreads()
    allowed = os.sched_getaffinity(0) if hasattr(os, "sched_getaffinity") else None
    torch.set_num_threads(1)
    cv2.setNumThreads(1)
    try:
        if allowed is None:
            yield "not pinned to a core (no sched_setaffinity here)"
        else:
            os.sched_setaffinity(0, {min(allowed)})
            yield f"pinned to core {min(allowed)}"
    finally:
        if allowed is not None:
            os.sched_setaffinity(0, allowed)
        torch.set_num_threads(threads)
        cv2.setNumThreads(cv2_threads)
