"""Autoencoder training: the step learns, the plateau controller is PyTorch's, resume is exact,
the NaN guard stops with the step number, 4 fake devices equal 1, and `cvml train-ae` works."""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
import types
from pathlib import Path

import jax
import numpy as np
import pytest

from cvmljax.core import atomic, config
from cvmljax.data import batches, sharding, shards
from cvmljax.nn import losses
from cvmljax.training import schedules, train
from cvmljax.training.checkpoint import RunDir, RunDirError
from cvmljax.training.plateau import PlateauConfig, PlateauState, at_floor, plateau_step
from cvmljax.training.train import load_autoencoder

REPO = Path(__file__).resolve().parents[1]
# The same tiny net everywhere, so the persistent compilation cache below serves most tests.
N_TRAIN, N_VAL, BATCH = 32, 8, 8


@pytest.fixture(scope="module", autouse=True)
def compilation_cache(tmp_path_factory):
    """Compiling the tiny step takes most of this file's time: share it between tests and
    with the subprocesses (the CLI and fake-device tests) through jax's persistent cache."""
    cache = str(tmp_path_factory.mktemp("jax_cache"))
    before = {
        k: getattr(jax.config, k) for k in ("jax_compilation_cache_dir", "jax_persistent_cache_min_compile_time_secs")
    }
    jax.config.update("jax_compilation_cache_dir", cache)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0)
    yield cache
    for k, v in before.items():
        jax.config.update(k, v)


def tiny_cfg(**train_changes) -> config.AEConfig:
    cfg = config.tiny()
    changes = {"batch_size": BATCH, "max_epochs": 2, "checkpoint_every_steps": 3, **train_changes}
    return dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, **changes))


def blob_images(n: int, size: int = 32, seed: int = 0):
    """(crops, targets) uint8: a coloured disc on black (target) and the same with noise and
    a grey background (crop) -- something a tiny AE can start to learn in a few steps."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[:size, :size]
    targets = np.zeros((n, size, size, 3), np.uint8)
    for i in range(n):
        cy, cx = rng.uniform(0.3, 0.7, 2) * size
        r = rng.uniform(0.15, 0.3) * size
        disc = (yy - cy) ** 2 + (xx - cx) ** 2 < r * r
        targets[i][disc] = rng.integers(80, 256, 3)
    noise = rng.normal(0, 20, targets.shape)
    crops = np.clip(targets + 60 * (targets == 0) + noise, 0, 255).astype(np.uint8)
    return crops, targets


def blob_data():
    crops, targets = blob_images(N_TRAIN + N_VAL)
    data = types.SimpleNamespace(crops=crops, targets=targets)
    return (batches.Subset(data, np.arange(N_TRAIN)), batches.Subset(data, np.arange(N_TRAIN, N_TRAIN + N_VAL)))


# ---------------------------------------------------------------- plateau controller


def run_plateau(values, lr=1.0, **kw):
    cfg = PlateauConfig(**{"factor": 0.5, "patience": 2, "threshold": 0.1, "min_lr": 0.2, **kw})
    state, lrs = PlateauState(lr=lr), []
    for v in values:
        state = plateau_step(state, v, cfg)
        lrs.append(state.lr)
    return state, lrs, cfg


def test_plateau_reproduces_pytorch_hand_worked():
    # PyTorch ReduceLROnPlateau(mode=min, factor=.5, patience=2, threshold=.1 rel, min_lr=.2),
    # worked by hand from torch/optim/lr_scheduler.py:
    #  v=10  better than inf            best 10, bad 0                       lr 1
    #  v=9.5 not < 10*0.9=9 (rel thr.)  bad 1                                lr 1
    #  v=9.2                            bad 2 (= patience, no reduction yet) lr 1
    #  v=9.1                            bad 3 > 2 -> lr 0.5, bad 0           lr .5
    #  v=8.9 < 9: better                best 8.9, bad 0                      lr .5
    #  v=9, 9, 9                        bad 1, 2, 3 -> lr .25, bad 0         lr .25
    #  v=9, 9, 9                        bad 1, 2, 3 -> max(.125, .2) = .2    lr .2 (floor clamps)
    #  v=9, 9, 9                        bad 3 -> .2 - max(.1, .2) = 0 <= eps: unchanged
    values = [10, 9.5, 9.2, 9.1, 8.9, 9, 9, 9, 9, 9, 9, 9, 9, 9]
    state, lrs, cfg = run_plateau(values)
    assert lrs == [1, 1, 1, 0.5, 0.5, 0.5, 0.5, 0.25, 0.25, 0.25, 0.2, 0.2, 0.2, 0.2]
    assert state.best == 8.9 and state.num_bad_epochs == 0 and state.last_epoch == len(values)
    assert at_floor(state, cfg)
    assert not at_floor(PlateauState(lr=0.25), cfg)


def test_plateau_cooldown_and_strictness():
    # cooldown=1: the epoch after a reduction counts no bad epoch, so the next reduction comes
    # one epoch later than without cooldown; an equal value is never "better".
    _, lrs, _ = run_plateau([5, 5, 5, 5, 5, 5, 5, 5, 5], cooldown=1, min_lr=0.0)
    assert lrs == [1, 1, 1, 0.5, 0.5, 0.5, 0.5, 0.25, 0.25]
    _, lrs, _ = run_plateau([5, 5, 5, 5, 5, 5, 5], min_lr=0.0)
    assert lrs == [1, 1, 1, 0.5, 0.5, 0.5, 0.25]


def test_early_stop_needs_the_floor_and_patience():
    cfg = PlateauConfig(factor=0.5, patience=30, threshold=1e-4, min_lr=1e-6)
    floor, above = PlateauState(lr=1e-6), PlateauState(lr=2e-6)
    assert schedules.should_stop_early(floor, cfg, epochs_since_best=30, patience=30)
    assert not schedules.should_stop_early(floor, cfg, epochs_since_best=29, patience=30)
    assert not schedules.should_stop_early(above, cfg, epochs_since_best=100, patience=30)


def test_plateau_paper_numbers_reach_the_floor():
    # factor .5 from 1e-4 hits 1e-6 after 7 reductions (1e-4 / 2^7 = 7.8e-7 is clamped to 1e-6),
    # each after patience + 1 = 31 flat epochs.
    cfg = PlateauConfig(factor=0.5, patience=30, threshold=1e-4, min_lr=1e-6)
    state = PlateauState(lr=1e-4)
    state = plateau_step(state, 1.0, cfg)
    for _ in range(31 * 7):
        state = plateau_step(state, 1.0, cfg)
    assert state.lr == 1e-6 and at_floor(state, cfg)
    # One flat epoch fewer leaves it at 1e-4 / 2^6.
    state = PlateauState(lr=1e-4)
    for _ in range(1 + 31 * 7 - 1):
        state = plateau_step(state, 1.0, cfg)
    assert state.lr == pytest.approx(1e-4 / 64) and not at_floor(state, cfg)


def test_cosine_schedule_is_pytorchs_cosine_annealing_per_epoch():
    t = config.TrainConfig(learning_rate=1e-3, lr_floor=1e-6, max_epochs=12, lr_schedule="cosine")
    lrs = [schedules.cosine_lr(t, e) for e in range(13)]
    assert lrs[0] == pytest.approx(1e-3) and lrs[12] == pytest.approx(1e-6)
    assert lrs[6] == pytest.approx((1e-3 + 1e-6) / 2)
    assert all(a > b for a, b in zip(lrs, lrs[1:]))
    # torch.optim.lr_scheduler.CosineAnnealingLR's closed form, eta_min + (base - eta_min) (1 + cos(pi e / T)) / 2
    assert lrs[3] == pytest.approx(1e-6 + (1e-3 - 1e-6) * (1 + np.cos(np.pi * 3 / 12)) / 2)
    # The plateau schedule's lr is the controller's, whatever the epoch.
    plateau = dataclasses.replace(t, lr_schedule="plateau")
    assert schedules.epoch_lr(plateau, 7, PlateauState(lr=2.5e-4)) == 2.5e-4
    assert schedules.epoch_lr(t, 7, PlateauState(lr=2.5e-4)) == pytest.approx(lrs[7])
    with pytest.raises(config.ConfigError, match="train.lr_schedule"):
        config.TrainConfig(lr_schedule="step")


def test_constant_cosine_holds_the_lr_then_anneals_the_last_epochs():
    t = config.TrainConfig(
        learning_rate=1e-3, lr_floor=1e-6, max_epochs=60, lr_schedule="constant_cosine", decay_fraction=0.2
    )
    lrs = [schedules.constant_cosine_lr(t, e) for e in range(61)]
    assert lrs[:49] == [1e-3] * 49  # epochs 0..48 constant; 12 = 0.2 x 60 epochs anneal
    twelve = dataclasses.replace(t, max_epochs=12, lr_schedule="cosine")
    assert lrs[48:] == pytest.approx([schedules.cosine_lr(twelve, e) for e in range(13)])
    assert lrs[60] == pytest.approx(1e-6)
    assert schedules.epoch_lr(t, 50, PlateauState(lr=2.5e-4)) == pytest.approx(lrs[50])
    # decay_fraction 1 is the cosine schedule; a tiny one still anneals the last epoch.
    whole = dataclasses.replace(t, decay_fraction=1.0)
    assert [schedules.constant_cosine_lr(whole, e) for e in range(61)] == pytest.approx(
        [schedules.cosine_lr(t, e) for e in range(61)]
    )
    last = dataclasses.replace(t, decay_fraction=0.001)
    assert schedules.constant_cosine_lr(last, 58) == 1e-3 and schedules.constant_cosine_lr(last, 59) == 1e-3
    assert schedules.constant_cosine_lr(last, 60) == pytest.approx(1e-6)
    for bad in (0.0, 1.5):
        with pytest.raises(config.ConfigError, match="train.decay_fraction"):
            config.TrainConfig(decay_fraction=bad)


@pytest.mark.parametrize("schedule", ["cosine", "constant_cosine"])
def test_a_fixed_schedule_trains_every_epoch_at_its_lr(tmp_path, schedule):
    # Patience 0: the plateau controller would cut the lr after any epoch without a new best, and
    # stop at its floor; under a fixed schedule every epoch trains at the scheduled lr.
    cfg = tiny_cfg(max_epochs=3, lr_schedule=schedule, plateau_patience=0, early_stop_patience=0, decay_fraction=0.5)
    tr, va = blob_data()
    result = train.train_autoencoder(cfg, tr, va, tmp_path / "run")
    assert result.stop_reason == "max_epochs" and result.epochs_completed == 3
    lines = _metrics(tmp_path / "run")
    expected = [schedules.epoch_lr(cfg.train, e, PlateauState(lr=-1.0)) for e in range(4)]
    assert len(set(expected[:3])) == (3 if schedule == "cosine" else 2)  # constant_cosine: epochs 0 and 1 at the top lr
    assert [ln["lr"] for ln in lines] == pytest.approx(expected[:3])
    assert [ln["next_lr"] for ln in lines] == pytest.approx(expected[1:])


def test_a_cosine_run_resumes_only_with_its_own_max_epochs(tmp_path):
    # The plateau schedule ignores max_epochs until the end, so a resume may raise it; the cosine
    # schedule's every lr depends on it.
    for schedule, refused in (("plateau", False), ("cosine", True), ("constant_cosine", True)):
        cfg = tiny_cfg(lr_schedule=schedule)
        RunDir.open(tmp_path / schedule, cfg, resume=False).close()
        longer = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, max_epochs=5))
        if refused:
            with pytest.raises(RunDirError, match="train.max_epochs"):
                RunDir.open(tmp_path / schedule, longer, resume=True)
        else:
            RunDir.open(tmp_path / schedule, longer, resume=True).close()


# ---------------------------------------------------------------- batches, steps


def test_epoch_batches_reproducible_sorted_and_dropping_the_rest():
    a = batches.epoch_batches(37, 8, seed=3, epoch=2)
    assert a.shape == (4, 8) and np.array_equal(a, batches.epoch_batches(37, 8, seed=3, epoch=2))
    assert not np.array_equal(a, batches.epoch_batches(37, 8, seed=3, epoch=3))
    assert np.all(np.diff(a, axis=1) > 0) and len(np.unique(a)) == 32


def test_init_state_equals_building_the_model_eagerly():
    """The jitted init (one compile, reused in the process) gives the eager build's weights."""
    from flax import nnx

    from cvmljax.nn import models

    for arch in ("base", "aae"):
        cfg = dataclasses.replace(config.tiny(arch), train=dataclasses.replace(config.tiny().train, seed=3))
        graphdef, state = train.init_state(cfg)
        model = models.build_autoencoder(cfg.model, nnx.Rngs(params=jax.random.fold_in(jax.random.key(3), 0)))
        eager_graphdef, params, batch_stats = nnx.split(model, nnx.Param, nnx.BatchStat)
        assert graphdef == eager_graphdef
        for got, want in ((state.params, params), (state.batch_stats, batch_stats)):
            assert jax.tree.structure(got) == jax.tree.structure(want)
            assert all(np.array_equal(a, b) for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(want)))
        other = train.init_state(dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, seed=4)))[1]
        assert any(
            not np.array_equal(a, b) for a, b in zip(jax.tree.leaves(other.params), jax.tree.leaves(state.params))
        )


def test_a_few_steps_reduce_the_loss():
    cfg = tiny_cfg(learning_rate=3e-3)
    mesh = sharding.make_mesh()
    graphdef, state = train.init_state(cfg, mesh)
    step = train.make_train_step(graphdef, cfg, mesh)
    crops, targets = blob_images(BATCH)
    batch = {"crops": crops, "targets": targets}
    key = jax.random.key(0)
    first = None
    for _ in range(12):
        state, metrics = step(state, batch, key)
        first = float(metrics["loss"]) if first is None else first
    last = float(metrics["loss"])
    assert int(state.step) == 12 and np.isfinite(last)
    assert last < 0.8 * first, (first, last)
    assert set(metrics) == {"loss", "recon", "kl"}


def test_eval_step_masks_the_padding():
    cfg = tiny_cfg()
    mesh = sharding.make_mesh()
    graphdef, state = train.init_state(cfg, mesh)
    ev = train.make_eval_step(graphdef, mesh)
    crops, targets = blob_images(BATCH)
    batch = {"crops": crops, "targets": targets}
    full = float(ev(state, batch, np.ones(BATCH, np.float32)))
    half_mask = (np.arange(BATCH) < 3).astype(np.float32)
    part = float(ev(state, batch, half_mask))
    # Per-crop errors from an unmasked run of the first three crops alone (eval BatchNorm uses
    # running statistics, so crops do not interact).
    padded = {k: np.concatenate([v[:3], v[:1].repeat(BATCH - 3, 0)]) for k, v in batch.items()}
    first3 = float(ev(state, padded, half_mask))
    assert part == pytest.approx(first3, rel=1e-6) and 0 < part < full


def test_check_data_refuses_missing_targets_and_wrong_size():
    cfg = tiny_cfg()
    crops, _ = blob_images(16)
    with pytest.raises(batches.TrainDataError, match="no reconstruction targets"):
        batches.check_data(types.SimpleNamespace(crops=crops, targets=None), "train data", 32)
    with pytest.raises(batches.TrainDataError, match="model.image_size=64"):
        batches.check_data(types.SimpleNamespace(crops=crops, targets=crops), "train data", 64)
    few = batches.Subset(types.SimpleNamespace(crops=crops, targets=crops), np.arange(4))
    with pytest.raises(batches.TrainDataError, match="fewer than train.batch_size"):
        train.train_autoencoder(cfg, few, few, "/nonexistent/never-written")


# ---------------------------------------------------------------- loop, checkpoints, resume


def _state_leaves(run_dir, which):
    model, _ = load_autoencoder(run_dir, which)
    from flax import nnx

    return [np.asarray(x) for x in jax.tree.leaves(nnx.state(model, (nnx.Param, nnx.BatchStat)))]


def _metrics(run_dir):
    lines = [json.loads(x) for x in (Path(run_dir) / "metrics.jsonl").read_text().splitlines()]
    return [{k: v for k, v in line.items() if k not in ("time", "epoch_seconds")} for line in lines]


def test_resume_after_a_mid_epoch_stop_equals_an_uninterrupted_run(tmp_path):
    cfg = tiny_cfg()  # 4 steps per epoch, 2 epochs, latest checkpoint every 3 steps
    tr, va = blob_data()
    full = train.train_autoencoder(cfg, tr, va, tmp_path / "full")
    assert full.stop_reason == "max_epochs" and full.steps == 8 and full.epochs_completed == 2

    killed = train.train_autoencoder(cfg, tr, va, tmp_path / "killed", max_steps=6)
    assert killed.steps == 6
    run = RunDir(tmp_path / "killed")
    assert run.latest_step() == 6  # mid-epoch 1 (steps 4..7)
    run.close()
    # A kill -9 between the epoch's metrics line and its checkpoint leaves a line that the
    # resume replays; a torn last line is dropped too.
    with open(tmp_path / "killed" / "metrics.jsonl", "a") as f:
        f.write(json.dumps({"epoch": 1, "val_loss": -1.0}) + "\n" + '{"epoch": 2, "val')
    with pytest.raises(RunDirError, match="--resume"):
        train.train_autoencoder(cfg, tr, va, tmp_path / "killed")
    resumed = train.train_autoencoder(cfg, tr, va, tmp_path / "killed", resume=True)
    assert resumed.stop_reason == "max_epochs" and resumed.steps == 8

    for which in ("latest", "best"):
        a, b = _state_leaves(tmp_path / "full", which), _state_leaves(tmp_path / "killed", which)
        assert len(a) == len(b) > 0
        for x, y in zip(a, b):
            np.testing.assert_array_equal(x, y)  # bitwise: same steps, keys and batches
    assert _metrics(tmp_path / "full") == _metrics(tmp_path / "killed")
    # Resuming a finished run is a no-op that reports the same result.
    again = train.train_autoencoder(cfg, tr, va, tmp_path / "killed", resume=True)
    assert again.steps == 8 and again.best_val_loss == full.best_val_loss
    # A resume with other settings is refused.
    other = dataclasses.replace(cfg, train=dataclasses.replace(cfg.train, kl_weight=0.5))
    with pytest.raises(RunDirError, match="train.kl_weight"):
        train.train_autoencoder(other, tr, va, tmp_path / "killed", resume=True)


KILL_SCRIPT = r"""
import os, signal, sys
import jax
jax.config.update("jax_compilation_cache_dir", sys.argv[1])
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0)
sys.path.insert(0, sys.argv[2])
from tests.test_train import blob_data, tiny_cfg
from cvmljax.training import checkpoint, train
save = checkpoint.RunDir.save_latest

def save_then_die(self, step, state, host):
    save(self, step, state, host)
    if step == int(sys.argv[4]):
        os.kill(os.getpid(), signal.SIGKILL)

checkpoint.RunDir.save_latest = save_then_die
train.train_autoencoder(tiny_cfg(), *blob_data(), sys.argv[3])
"""


def test_resume_after_kill_9_mid_epoch_equals_an_uninterrupted_run(tmp_path, compilation_cache):
    cfg = tiny_cfg()
    tr, va = blob_data()
    train.train_autoencoder(cfg, tr, va, tmp_path / "full")
    run_dir = tmp_path / "killed"
    proc = subprocess.run(
        [sys.executable, "-c", KILL_SCRIPT, compilation_cache, str(REPO), str(run_dir), "3"],
        env={**os.environ, "JAX_PLATFORMS": "cpu"},
        capture_output=True,
        text=True,
        timeout=900,
        cwd=REPO,
    )
    assert proc.returncode == -9, proc.stderr[-3000:]
    # A save killed half-way leaves orbax's temporary directory; the resume must ignore it.
    torn = run_dir / "checkpoints" / "latest" / "4.orbax-checkpoint-tmp"
    torn.mkdir()
    (torn / "junk").write_text("half a checkpoint")
    resumed = train.train_autoencoder(cfg, tr, va, run_dir, resume=True)
    assert resumed.steps == 8
    for which in ("latest", "best"):
        for x, y in zip(_state_leaves(tmp_path / "full", which), _state_leaves(run_dir, which)):
            np.testing.assert_array_equal(x, y)
    assert _metrics(tmp_path / "full") == _metrics(run_dir)


def test_nan_guard_names_the_step_and_keeps_the_last_good_checkpoint(tmp_path, monkeypatch):
    cfg = tiny_cfg(checkpoint_every_steps=1, augment=False)
    crops, targets = blob_images(N_TRAIN + N_VAL)
    poisoned = 5  # a training crop whose target is marked all-white
    targets[poisoned] = 255
    data = types.SimpleNamespace(crops=crops, targets=targets)
    tr = batches.Subset(data, np.arange(N_TRAIN))
    va = batches.Subset(data, np.arange(N_TRAIN, N_TRAIN + N_VAL))
    real = losses.elbo_loss

    def elbo_nan_on_white_target(recon, target, mu, logvar, kl_weight):
        loss, parts = real(recon, target, mu, logvar, kl_weight)
        white = jax.numpy.any(jax.numpy.all(target == 1.0, axis=(1, 2, 3)))
        return jax.numpy.where(white, jax.numpy.nan, loss), parts

    monkeypatch.setattr(losses, "elbo_loss", elbo_nan_on_white_target)
    order = np.concatenate([batches.epoch_batches(N_TRAIN, BATCH, cfg.train.seed, e) for e in range(2)])
    bad_step = int(np.nonzero((order == poisoned).any(axis=1))[0][0])
    assert bad_step > 0  # seed 0 puts it in step 2: there is a good checkpoint before it
    with pytest.raises(train.TrainingDivergedError, match=rf"training step {bad_step} \(epoch 0\)"):
        train.train_autoencoder(cfg, tr, va, tmp_path / "run")
    run = RunDir(tmp_path / "run")
    # Checkpoints go every step, so the last good one is the state just before the bad step.
    assert run.latest_step() == bad_step
    run.close()
    leaves = _state_leaves(tmp_path / "run", "latest")
    assert all(np.all(np.isfinite(x)) for x in leaves)


def test_aae_needs_kl_weight_zero():
    cfg = dataclasses.replace(tiny_cfg(), model=dataclasses.replace(config.tiny().model, arch="aae"))
    with pytest.raises(ValueError, match="kl_weight=0"):
        train.check_config(cfg)


# ---------------------------------------------------------------- scale-out

SHARDED_SCRIPT = r"""
import json, sys
import jax, numpy as np
jax.config.update("jax_compilation_cache_dir", sys.argv[1])
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0)
sys.path.insert(0, sys.argv[2])
from jax.sharding import Mesh
from tests.test_train import blob_images, tiny_cfg
from cvmljax.training import train
assert jax.device_count() == 4, jax.devices()
cfg = tiny_cfg()
out = {}
for name, devices in (("one", jax.devices()[:1]), ("four", jax.devices())):
    mesh = Mesh(np.asarray(devices), ("data",))
    graphdef, state = train.init_state(cfg, mesh)
    step = train.make_train_step(graphdef, cfg, mesh)
    losses = []
    for i in range(3):
        crops, targets = blob_images(8, seed=i)
        state, metrics = step(state, {"crops": crops, "targets": targets}, jax.random.key(1))
        losses.append(float(metrics["loss"]))
    leaves = [np.asarray(x, np.float64) for x in jax.tree.leaves((state.params, state.batch_stats))]
    out[name] = {"losses": losses, "leaves": [x.ravel().tolist() for x in leaves],
                 "devices": len(state.params["fc_mu"]["kernel"][...].sharding.device_set)}
print(json.dumps(out))
"""


def test_four_fake_devices_match_one_device(tmp_path, compilation_cache):
    env = {**os.environ, "XLA_FLAGS": "--xla_force_host_platform_device_count=4", "JAX_PLATFORMS": "cpu"}
    proc = subprocess.run(
        [sys.executable, "-c", SHARDED_SCRIPT, compilation_cache, str(REPO)],
        env=env,
        capture_output=True,
        text=True,
        timeout=900,
        cwd=REPO,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    out = json.loads(proc.stdout.strip().splitlines()[-1])
    np.testing.assert_allclose(out["four"]["losses"], out["one"]["losses"], rtol=1e-5)
    # Norm-wise, not per element: the two meshes sum the batch in different orders, and AdamW
    # turns an element's near-zero gradient (rounding noise, e.g. a bias feeding a BatchNorm)
    # into an lr-sized step of either sign, so single elements can differ by 1e-4 relative
    # while every leaf agrees; a sharding mistake gives O(1) differences.
    four = [np.asarray(a) for a in out["four"]["leaves"]]
    one = [np.asarray(b) for b in out["one"]["leaves"]]
    for a, b in zip(four, one):
        assert np.linalg.norm(a - b) <= 1e-4 * np.linalg.norm(b)
    everything = np.linalg.norm(np.concatenate(one))
    assert np.linalg.norm(np.concatenate(four) - np.concatenate(one)) <= 1e-5 * everything
    assert out["four"]["devices"] == 4 and out["one"]["devices"] == 1


# ---------------------------------------------------------------- CLI on a tiny ShardSet


def write_shard_folder(folder: Path, obj_id: int, n: int, seed: int) -> None:
    folder.mkdir(parents=True)
    crops, targets = blob_images(n, seed=seed)
    meta = {name: np.zeros((n, *shape), dtype) for name, (shape, dtype) in shards.META_FIELDS.items()}
    meta["obj_id"][:] = obj_id
    meta["im_id"][:] = np.arange(n)
    shards.write_shard(folder, 0, crops, targets, meta, {"skips": {}})
    atomic.write_json(
        folder / shards.MANIFEST,
        tmp_name=shards.tmp_name(folder / shards.MANIFEST),
        obj={
            "format_version": shards.FORMAT_VERSION,
            "image_size": 32,
            "has_targets": True,
            "obj_id": obj_id,
            "shards": [{"index": 0, "count": n}],
        },
    )


def cvml(*args, cache):
    env = {
        **os.environ,
        "JAX_PLATFORMS": "cpu",
        "JAX_COMPILATION_CACHE_DIR": cache,
        "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0",
    }
    return subprocess.run(
        [sys.executable, "-m", "cvmljax.cli", "train-ae", *args],
        env=env,
        capture_output=True,
        text=True,
        timeout=900,
        cwd=REPO,
    )


def test_cli_trains_two_objects_and_writes_the_run(tmp_path, compilation_cache):
    a, b = tmp_path / "obj_1", tmp_path / "obj_2"
    write_shard_folder(a, 1, 24, seed=1)
    write_shard_folder(b, 2, 20, seed=2)
    out = tmp_path / "run"
    proc = cvml(
        str(a),
        str(b),
        "--out",
        str(out),
        "--preset",
        "tiny",
        "--set",
        "train.max_epochs=2",
        "--set",
        "train.batch_size=8",  # 5 and 6 steps per epoch: each epoch a new best (below)
        "--no-progress",
        cache=compilation_cache,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "object(s) [1, 2]" in proc.stdout
    lines = [json.loads(x) for x in (out / "metrics.jsonl").read_text().splitlines()]
    assert [x["epoch"] for x in lines] == [0, 1]
    assert all(np.isfinite(x["val_loss"]) and x["lr"] == 1e-4 for x in lines)
    assert (out / "curves.png").stat().st_size > 0
    assert (out / "recon" / "epoch_0001.png").is_file() and (out / "recon" / "epoch_0002.png").is_file()
    saved = json.loads((out / "config.json").read_text())
    assert saved["model"]["image_size"] == 32 and saved["train"]["max_epochs"] == 2
    assert list((out / "checkpoints" / "best").iterdir())
    # every epoch set a new best: saved under best only, which is then also the resume point
    run = RunDir(out)
    assert run.resume_step() == run.best_step() is not None
    run.close()
    model, cfg = load_autoencoder(out)
    mu, _ = model.encode(blob_images(2)[0].astype(np.float32) / 255, train=False)
    assert mu.shape == (2, cfg.model.latent_dim) and np.all(np.isfinite(mu))

    again = cvml(str(a), "--out", str(out), "--preset", "tiny", cache=compilation_cache)
    assert again.returncode == 2 and "already holds a training run" in again.stderr
    assert again.stderr.count("\n") == 1
    not_a_run = tmp_path / "notes"
    not_a_run.mkdir()
    (not_a_run / "keep.txt").write_text("x")
    refused = cvml(str(a), "--out", str(not_a_run), "--overwrite", cache=compilation_cache)
    assert refused.returncode == 2 and (not_a_run / "keep.txt").is_file()


# ---------------------------------------------------------------- checkpoint cadence


class _RecordingRun:
    """Stands in for checkpoint.RunDir: records what would be saved, and reads the state."""

    def __init__(self):
        self.saved = []

    def save_best(self, step, state, host):
        self.saved.append(("best", step, host["epoch"], float(np.asarray(state["w"]).sum())))

    def save_latest(self, step, state, host):
        self.saved.append(("latest", step, host["epoch"], float(np.asarray(state["w"]).sum())))


def test_checkpoint_cadence_holds_a_best_epoch_until_the_next_save():
    now = [0.0]
    run = _RecordingRun()
    cadence = train.CheckpointCadence(run, every_seconds=10.0, clock=lambda: now[0])

    def epoch_end(t, step, epoch, improved, force=False):
        now[0] = t
        state = {"w": jax.numpy.full((3,), float(step))}
        cadence.epoch_end(step, state, {"epoch": epoch}, improved=improved, force=force)
        state["w"].delete()  # as the donation to the next step does: the held best must be a copy

    epoch_end(1.0, 4, 1, improved=True)  # not due: held
    epoch_end(2.0, 8, 2, improved=False)  # not due, nothing new
    assert run.saved == []
    now[0] = 3.0
    cadence.latest(10, {"w": jax.numpy.full((3,), 10.0)}, {"epoch": 2})  # a mid-epoch save: the best first
    assert run.saved == [("best", 4, 1, 12.0), ("latest", 10, 2, 30.0)]
    epoch_end(4.0, 12, 3, improved=True)
    epoch_end(5.0, 16, 4, improved=True)  # supersedes step 12's best
    epoch_end(12.0, 20, 5, improved=False)  # 9 s since the save at t=3: not due yet
    assert len(run.saved) == 2
    epoch_end(13.0, 24, 6, improved=False)  # due: the held best, then this epoch
    assert run.saved[2:] == [("best", 16, 4, 48.0), ("latest", 24, 6, 72.0)]
    epoch_end(14.0, 28, 7, improved=True, force=True)  # the last epoch: always saved, best only
    assert run.saved[4:] == [("best", 28, 7, 84.0)]
    epoch_end(15.0, 32, 8, improved=True)
    cadence.flush_best()  # what an exception does
    cadence.flush_best()
    assert run.saved[5:] == [("best", 32, 8, 96.0)]


def test_sparse_checkpoints_end_with_the_weights_of_per_epoch_ones(tmp_path, monkeypatch):
    tr, va = blob_data()
    every = tiny_cfg(max_epochs=3, checkpoint_every_steps=0, checkpoint_every_seconds=0)
    sparse = tiny_cfg(max_epochs=3, checkpoint_every_steps=0, checkpoint_every_seconds=1e9)
    a = train.train_autoencoder(every, tr, va, tmp_path / "every")
    b = train.train_autoencoder(sparse, tr, va, tmp_path / "sparse")
    assert (a.best_epoch, a.best_val_loss, a.steps) == (b.best_epoch, b.best_val_loss, b.steps)
    for which in ("latest", "best"):
        for x, y in zip(_state_leaves(tmp_path / "every", which), _state_leaves(tmp_path / "sparse", which)):
            np.testing.assert_array_equal(x, y)
    # Only the last epoch reached the disk in between (a best epoch before it as well).
    saved = sorted(p.name for p in (tmp_path / "sparse" / "checkpoints").glob("*/*") if p.name.isdigit())
    assert len(saved) <= 2 and str(b.steps) in saved, saved

    # An exception writes the best epoch it holds: a divergence in epoch 1 keeps epoch 0's weights.
    real = train._check_finite

    def diverge_in_epoch_1(step, epoch, metrics, last_good):
        if epoch == 1:
            raise train.TrainingDivergedError("diverged (test)")
        return real(step, epoch, metrics, last_good)

    monkeypatch.setattr(train, "_check_finite", diverge_in_epoch_1)
    with pytest.raises(train.TrainingDivergedError):
        train.train_autoencoder(sparse, tr, va, tmp_path / "diverged")
    run = RunDir(tmp_path / "diverged")
    assert run.best_step() == 4 and run.latest_step() is None  # 4 steps per epoch
    run.close()
    leaves = _state_leaves(tmp_path / "diverged", "best")
    assert all(np.all(np.isfinite(x)) for x in leaves)
