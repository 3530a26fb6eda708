"""Pool workers end with the process that started them (cvmljax.core.workers), as prep's and
synth's pools use them: a parent killed with SIGKILL leaves no worker behind."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import psutil
import pytest

PARENT = r"""
import multiprocessing, os, signal, sys, time
sys.path.insert(0, sys.argv[1])
from cvmljax.core.workers import end_with_parent

if __name__ == "__main__":
    pool = multiprocessing.get_context("spawn").Pool(2, initializer=end_with_parent if sys.argv[2] == "1" else None)
    pool.map(int, [0, 0])  # both workers are up and past their initializer
    print(" ".join(str(p.pid) for p in multiprocessing.active_children()), flush=True)
    pool.map_async(time.sleep, [600, 600])
    time.sleep(1)
    os.kill(os.getpid(), signal.SIGKILL)
"""


def _orphans_after_killing_the_parent(tmp_path, with_guard: bool, wait: float) -> list[psutil.Process]:
    script = tmp_path / "parent.py"
    script.write_text(PARENT)
    repo = str(Path(__file__).resolve().parents[1])
    # Files, not pipes: orphaned workers would hold a pipe open and keep run() waiting.
    with open(tmp_path / "pids", "w") as out, open(tmp_path / "err", "w") as err:
        proc = subprocess.run(
            [sys.executable, str(script), repo, "1" if with_guard else "0"], stdout=out, stderr=err, timeout=120
        )
    assert proc.returncode == -9, (tmp_path / "err").read_text()
    pids = [int(p) for p in (tmp_path / "pids").read_text().split()]
    assert len(pids) == 2
    deadline = time.monotonic() + wait
    while True:
        alive = [p for p in pids if _running(p)]
        if not alive or time.monotonic() > deadline:
            return [psutil.Process(p) for p in alive if _running(p)]
        time.sleep(0.1)


def _running(pid: int) -> bool:
    """Alive and not a zombie (a container's init may be slow to reap reparented processes)."""
    try:
        return psutil.Process(pid).status() != psutil.STATUS_ZOMBIE
    except psutil.NoSuchProcess:
        return False


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG is Linux's")
def test_workers_end_when_their_parent_is_killed(tmp_path):
    assert _orphans_after_killing_the_parent(tmp_path, with_guard=True, wait=30.0) == []


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG is Linux's")
def test_without_the_guard_workers_outlive_their_parent(tmp_path):
    # What the guard is for (and that the test above can fail): plain pool workers stay.
    alive = _orphans_after_killing_the_parent(tmp_path, with_guard=False, wait=2.0)
    try:
        assert alive, "the plain workers ended with their parent: the guard's test would prove nothing"
    finally:
        for worker in alive:
            try:
                worker.kill()
            except psutil.NoSuchProcess:
                pass
