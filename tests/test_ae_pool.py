"""Autoencoders trained side by side (cvmljax.run.ae_pool): the layout, real worker processes,
their results and errors, run.json written once."""

from __future__ import annotations

import json

import jax
import numpy as np
import pytest
from pose_run_fixture import ae_config

from cvmljax.core import config as ae_config_lib
from cvmljax.run import ae_pool, run_layout
from cvmljax.training import train


def test_rounds_give_each_job_its_own_cpus():
    assert ae_pool.plan_rounds(3, [0, 1]) == [[(0,), (1,)], [(0, 1)]]
    assert ae_pool.plan_rounds(4, [0, 1]) == [[(0,), (1,)], [(0,), (1,)]]
    assert ae_pool.plan_rounds(1, [0, 1]) == [[(0, 1)]]
    assert ae_pool.plan_rounds(3, range(8)) == [[(0, 1), (2, 3), (4, 5)]]
    assert ae_pool.plan_rounds(2, [5]) == [[(5,)], [(5,)]]
    assert ae_pool.plan_rounds(0, [0, 1]) == []
    with pytest.raises(ValueError, match="no CPUs"):
        ae_pool.plan_rounds(2, [])
    for n in range(1, 9):
        rounds = ae_pool.plan_rounds(n, range(3))
        assert sum(len(r) for r in rounds) == n
        for r in rounds:  # no CPU shared within a round
            used = [c for cpus in r for c in cpus]
            assert len(used) == len(set(used))


def _weights(run_dir, obj_id):
    from flax import nnx

    model, _ = train.load_autoencoder(run_layout.ae_dir(run_dir, obj_id))
    return [np.asarray(x) for x in jax.tree.leaves(nnx.state(model))]


def _two_cpus():
    cpus = ae_pool.available_cpus()
    return cpus[:2] if len(cpus) >= 2 else cpus * 2  # one CPU: both workers on it, same code path


def test_side_by_side_workers_train_resume_and_agree(train_shard, tmp_path):
    cfg = ae_config()
    run = tmp_path / "run"
    done = []
    # Two objects on the same crops, one per worker process and CPU.
    results = ae_pool.train_autoencoders(
        run,
        [(2, train_shard), (7, train_shard)],
        cfg,
        parallel=True,
        cpus=_two_cpus(),
        on_done=lambda o, r, s: done.append((o, r.stop_reason, r.epochs_completed)),
    )
    assert sorted(done) == [(2, "max_epochs", 1), (7, "max_epochs", 1)]
    assert set(results) == {2, 7}
    assert results[2].run_dir == run_layout.ae_dir(run, 2) and len(results[2].history) == 1
    info = json.loads((run / run_layout.RUN_JSON).read_text())
    assert info["objects"] == [2, 7] and set(info["ae"]) == {"2", "7"}
    # Same crops, config and layout (one thread each): the same weights, bit for bit.
    for a, b in zip(_weights(run, 2), _weights(run, 7)):
        np.testing.assert_array_equal(a, b)
    # Finished runs are found, not retrained.
    lines = (run_layout.ae_dir(run, 2) / "metrics.jsonl").read_text()
    again = ae_pool.train_autoencoders(run, [(2, train_shard), (7, train_shard)], cfg, parallel=True, cpus=_two_cpus())
    assert {o: r.stop_reason for o, r in again.items()} == {2: "max_epochs", 7: "max_epochs"}
    assert (run_layout.ae_dir(run, 2) / "metrics.jsonl").read_text() == lines


def test_a_failing_worker_is_one_line_naming_the_object(train_shard, tmp_path):
    wrong = ae_config_lib.with_overrides(ae_config(), "model.image_size=64")
    from tqdm import tqdm

    # Past the parent's own check (register_ae), so that the worker meets the bad config.
    with pytest.raises(ae_pool.AEPoolError, match=r"obj 3 autoencoder .*PipelineError: .*crops are 32 px") as err:
        ae_pool._run_round(tmp_path, [(3, train_shard)], [tuple(_two_cpus()[:1])], wrong, tqdm(disable=True), None)
    assert "\n" not in str(err.value)
    with pytest.raises(run_layout.PipelineError, match="crops are 32 px"):  # the parent refuses it first
        ae_pool.train_autoencoders(tmp_path, [(3, train_shard)], wrong)


def test_one_after_another_here_with_a_progress_bar(train_shard, tmp_path, capsys):
    done = []
    results = ae_pool.train_autoencoders(
        tmp_path, [(5, train_shard)], ae_config(), parallel=False, progress=True, on_done=lambda o, r, s: done.append(o)
    )
    assert done == [5] and results[5].stop_reason == "max_epochs"
    err = capsys.readouterr().err
    assert "autoencoders: 100%" in err and "1/1" in err
