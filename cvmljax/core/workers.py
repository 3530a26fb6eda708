"""Worker processes that end with the process that started them.

A pool's workers outlive a parent killed by a signal (SIGTERM, SIGKILL, a closed terminal):
orphaned, they went on rendering and writing shard files into a folder whose job had been
abandoned, and used the cores. Each pool's initializer calls `end_with_parent()` first, as does
each autoencoder worker of cvmljax.run.ae_pool.
"""

from __future__ import annotations

import ctypes
import multiprocessing
import os
import signal
import sys

_PR_SET_PDEATHSIG = 1  # linux/prctl.h


def end_with_parent(parent_pid: int | None = None) -> None:
    """Ask the kernel to send this process SIGTERM when its parent dies (Linux; elsewhere a
    no-op), and exit at once if the parent is already gone. parent_pid: the parent of a process
    started by subprocess (default: the multiprocessing parent, if any)."""
    if parent_pid is None:
        started_by = multiprocessing.parent_process()
        parent_pid = None if started_by is None else started_by.pid
    if sys.platform.startswith("linux"):
        try:
            libc = ctypes.CDLL(None, use_errno=True)
            libc.prctl(_PR_SET_PDEATHSIG, signal.SIGTERM, 0, 0, 0)
        except (OSError, AttributeError):
            pass  # no prctl: the worker ends with its pool as before
    if parent_pid is not None and os.getppid() != parent_pid:  # it died before prctl took effect
        os._exit(1)
