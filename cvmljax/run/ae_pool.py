"""Several objects' autoencoders trained side by side, one process per CPU core.

Why: XLA's CPU backend spreads one small training step poorly over threads. On this project's
2-core machine (benchmarks/train_step.py, batch 64, quarter width, with augmentation), the demo's
32 px step runs at 694 img/s on two threads and at 2 x 440 img/s as two one-thread processes
(+27 %); the lmo preset's 64 px step with the real-image augmentation at 129 img/s against
2 x 107 (+67 %). Three one-thread processes on two cores lose again (3 x 220 img/s): at most one
job per core.

The layout (`plan_rounds`): jobs are taken in order, as many at a time as there are cores, each
in its own process pinned to its own cores (XLA sizes its thread pool by the CPU affinity, and a
one-core job also gets the one-thread Eigen flag). A last round of fewer jobs than cores shares
the cores evenly, and a last single job runs in this process on every core, exactly as
`ae_latents.train_ae` alone. On an accelerator, or with `parallel=False`, every job runs here, one
after another.

Reproducibility: a job is reproducible for its layout. XLA's multi-threaded CPU kernels sum in
another order than the one-thread ones, so the same job on one core and on two differs in the
last bits of float32 (7e-6 in the weights after two epochs, measured), as on another machine. The
layout depends only on the number of jobs and of cores, so the same command on the same
machine gives the same weights.

A worker is `python -m cvmljax.run.ae_pool` (no pickle, and no re-import of the caller's main
module): its job comes as arguments (the config as JSON), its result goes back as a JSON file,
a failure as that file's one-line error. run.json is written only here, before any worker
starts (`ae_latents.register_ae`): workers never race on it; each writes only its object's run
directory.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path

from cvmljax.core import atomic
from cvmljax.core.workers import end_with_parent
from cvmljax.run import ae_latents, run_layout
from cvmljax.training import checkpoint, train

ONE_THREAD_XLA_FLAGS = "--xla_cpu_multi_thread_eigen=false intra_op_parallelism_threads=1"
_POLL_SECONDS = 0.5
_BAR_LOCK = threading.Lock()
_RESULT_FIELDS = ("best_val_loss", "best_epoch", "epochs_completed", "steps", "stop_reason", "history")


class AEPoolError(run_layout.PipelineError):
    """An autoencoder job that failed in its worker, in one line naming the object."""


def available_cpus() -> list[int]:
    """The CPUs this process may run on (its affinity), sorted."""
    try:
        return sorted(os.sched_getaffinity(0))
    except AttributeError:  # not Linux
        return list(range(os.cpu_count() or 1))


def plan_rounds(n_jobs: int, cpus: Sequence[int]) -> list[list[tuple[int, ...]]]:
    """The CPUs of each job, round by round: [[cpus of job, ...] per round], jobs in order.

    Full rounds give each job one CPU; a last round of r < len(cpus) jobs gives each
    len(cpus) // r of them (the rest idle); a last round of one job gets all.
    """
    cpus = tuple(cpus)
    if not cpus:
        raise ValueError("plan_rounds: no CPUs")
    rounds, left = [], n_jobs
    while left > 0:
        k = min(left, len(cpus))
        share = len(cpus) // k
        rounds.append([cpus[i * share : (i + 1) * share] for i in range(k)])
        left -= k
    return rounds


def _epochs_done(run_dir, obj_id: int) -> int:
    return checkpoint.epochs_logged(run_layout.ae_dir(run_dir, obj_id))


def train_autoencoders(
    run_dir,
    jobs: Sequence[tuple[int, Path]],
    ae_cfg,
    *,
    parallel: bool | None = None,
    progress: bool = False,
    on_done: Callable[[int, train.TrainResult, float], None] | None = None,
    cpus: Sequence[int] | None = None,
) -> dict[int, train.TrainResult]:
    """Train (or resume, or find finished) the autoencoder of each (obj_id, shard_dir) in RUN_DIR.

    parallel: None (default) runs side by side on a CPU backend with two or more CPUs, else one
    after another; True / False force it. cpus: the CPUs to use (default: this process's
    affinity). on_done(obj_id, TrainResult, seconds) is called as each job ends. Returns
    {obj_id: TrainResult}. A failed job raises AEPoolError naming the object; the other jobs of
    its round are stopped (their runs resume from their last checkpoint).
    """
    import jax
    from tqdm import tqdm

    jobs = [(int(o), Path(d)) for o, d in jobs]
    for obj_id, shard_dir in jobs:  # in this process only: run.json is never written by two
        ae_latents.register_ae(run_dir, obj_id, shard_dir, ae_cfg)
    cpus = available_cpus() if cpus is None else list(cpus)
    if parallel is None:
        parallel = jax.default_backend() == "cpu" and len(cpus) > 1 and len(jobs) > 1
    rounds = plan_rounds(len(jobs), cpus) if parallel else [[tuple(cpus)] for _ in jobs]
    bar = tqdm(
        total=len(jobs) * ae_cfg.train.max_epochs,
        initial=sum(min(_epochs_done(run_dir, o), ae_cfg.train.max_epochs) for o, _ in jobs),
        desc="autoencoders",
        unit="epoch",
        disable=not progress,
    )
    results: dict[int, train.TrainResult] = {}
    todo = list(jobs)
    try:
        for layout in rounds:
            batch, todo = todo[: len(layout)], todo[len(layout) :]
            if len(batch) > 1:
                results.update(_run_round(run_dir, batch, layout, ae_cfg, bar, on_done))
                continue
            (obj_id, shard_dir), start = batch[0], time.perf_counter()
            with _follow(bar, run_dir, obj_id):
                results[obj_id] = ae_latents.train_ae(run_dir, obj_id, shard_dir, ae_cfg, register=False)
            if on_done is not None:
                with bar.external_write_mode():  # its lines above the bar, not through it
                    on_done(obj_id, results[obj_id], time.perf_counter() - start)
    finally:
        bar.close()
    return results


@contextlib.contextmanager
def _follow(bar, run_dir, obj_id: int):
    """Moves the bar with the epochs the object's run logs while it trains (here or in a worker)."""
    stop, seen = threading.Event(), [_epochs_done(run_dir, obj_id)]

    def update():
        now = _epochs_done(run_dir, obj_id)
        with _BAR_LOCK:  # one follower per job of a round, one bar
            bar.update(max(0, now - seen[0]))
        seen[0] = max(seen[0], now)

    def poll():
        while not stop.wait(_POLL_SECONDS):
            update()
        update()  # the epochs logged since the last look

    follower = threading.Thread(target=poll, daemon=True)
    follower.start()
    try:
        yield
    finally:
        stop.set()
        follower.join()


def _jax_options() -> dict:
    """The caller's jax settings that a worker shares: the persistent compilation cache."""
    import jax

    return {
        name: getattr(jax.config, name)
        for name in ("jax_compilation_cache_dir", "jax_persistent_cache_min_compile_time_secs")
        if getattr(jax.config, name) is not None
    }


def _worker_env(cpus: tuple[int, ...]) -> dict:
    env = dict(os.environ)
    if len(cpus) == 1:  # XLA reads its flags when its backend starts, in the worker
        env["XLA_FLAGS"] = " ".join(f for f in (env.get("XLA_FLAGS"), ONE_THREAD_XLA_FLAGS) if f)
    return env


def _run_round(run_dir, batch, layout, ae_cfg, bar, on_done) -> dict[int, train.TrainResult]:
    """The jobs of one round, each in a worker process on its CPUs; their results."""
    procs, started, results = {}, {}, {}
    with tempfile.TemporaryDirectory(prefix="cvmljax-ae-pool-") as tmp, contextlib.ExitStack() as following:
        result_path = {obj_id: Path(tmp) / f"obj_{obj_id:06d}.json" for obj_id, _ in batch}
        try:
            for (obj_id, shard_dir), cpus in zip(batch, layout):
                job = {
                    "run_dir": str(run_dir),
                    "obj_id": obj_id,
                    "shard_dir": str(shard_dir),
                    "config": checkpoint.config_to_dict(ae_cfg),
                    "cpus": list(cpus),
                    "jax_options": _jax_options(),
                    "parent_pid": os.getpid(),
                }
                following.enter_context(_follow(bar, run_dir, obj_id))
                args = [sys.executable, "-m", "cvmljax.run.ae_pool", json.dumps(job), str(result_path[obj_id])]
                procs[obj_id] = subprocess.Popen(args, env=_worker_env(tuple(cpus)))
                started[obj_id] = time.perf_counter()
            while len(results) < len(procs):
                time.sleep(_POLL_SECONDS)
                for obj_id, proc in procs.items():
                    if obj_id in results or proc.poll() is None:
                        continue
                    results[obj_id] = _result(run_dir, obj_id, result_path[obj_id], proc.returncode)
                    if on_done is not None:
                        with bar.external_write_mode():
                            on_done(obj_id, results[obj_id], time.perf_counter() - started[obj_id])
        finally:
            for proc in procs.values():
                if proc.poll() is None:
                    proc.terminate()
                proc.wait()
    return results


def _result(run_dir, obj_id: int, path: Path, returncode: int) -> train.TrainResult:
    """The TrainResult a worker wrote, or AEPoolError with its error."""
    where = f"obj {obj_id} autoencoder ({run_layout.ae_dir(run_dir, obj_id)})"
    try:
        record = json.loads(path.read_text())
    except (OSError, ValueError):
        raise AEPoolError(f"{where}: its worker ended with exit code {returncode} and no result") from None
    if "error" in record:
        raise AEPoolError(f"{where}: {record['error']}")
    return train.TrainResult(run_dir=run_layout.ae_dir(run_dir, obj_id), **{k: record[k] for k in _RESULT_FIELDS})


def _work(job: dict, result_path: str) -> int:
    """One job, in the worker process: pinned to its CPUs, the object's AE trained (or resumed)."""
    end_with_parent(job["parent_pid"])
    if hasattr(os, "sched_setaffinity"):  # XLA sizes its thread pool by this
        os.sched_setaffinity(0, job["cpus"])
    import jax

    for name, value in job["jax_options"].items():
        jax.config.update(name, value)
    try:
        cfg = checkpoint.config_from_dict(job["config"])
        result = ae_latents.train_ae(job["run_dir"], job["obj_id"], job["shard_dir"], cfg, register=False)
    except Exception as err:  # the parent raises it, in one line naming the object
        atomic.write_json(result_path, {"error": f"{type(err).__name__}: {err}"})
        return 1
    atomic.write_json(result_path, {k: getattr(result, k) for k in _RESULT_FIELDS})
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m cvmljax.run.ae_pool", description="One worker of train_autoencoders."
    )
    parser.add_argument("job", help="the job as JSON (written by train_autoencoders)")
    parser.add_argument("result", help="where the result (or the error) goes, as JSON")
    args = parser.parse_args(argv)
    return _work(json.loads(args.job), args.result)


if __name__ == "__main__":
    sys.exit(main())
