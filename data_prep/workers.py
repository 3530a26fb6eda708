"""Worker processes that end with the process that started them.

A pool's workers outlive a parent killed by a signal (SIGTERM, SIGKILL, a closed terminal):
orphaned, they went on rendering and writing shard files into a folder whose job had been
abandoned, and used the cores. Each pool's initializer calls `end_with_parent()` first.
"""

from __future__ import annotations

import ctypes
import multiprocessing
import os
import signal
import sys

_PR_SET_PDEATHSIG = 1  # linux/prctl.h


def end_with_parent() -> None:
    """Ask the kernel to send this process SIGTERM when its parent dies (Linux; elsewhere a
    no-op), and exit at once if the parent is already gone."""
    started_by = multiprocessing.parent_process()
    if sys.platform.startswith("linux"):
        try:
            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(_PR_SET_PDEATHSIG, signal.SIGTERM, 0, 0, 0)
        except (OSError, AttributeError):
            pass  # no prctl: the worker ends with its pool as before
    if started_by is not None and os.getppid() != started_by.pid:  # it died before prctl took effect
        os._exit(1)
