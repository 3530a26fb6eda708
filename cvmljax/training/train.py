"""Autoencoder training: one jitted, donated, data-parallel step and the epoch loop.

  TrainState                      params, BatchNorm statistics, AdamW state, step (one pytree)
  init_state(cfg)                 -> (graphdef, state) from cfg.train.seed
  make_train_step(...)            train_step(state, batch, key) -> (state, metrics), jitted once
  make_eval_step(...)             eval_step(state, batch, mask) -> summed squared error from mu
  train_autoencoder(cfg, ...)     the loop: plateau lr, early stop, checkpoints, metrics, plots
  CheckpointCadence               when the loop saves (at most every train.checkpoint_every_seconds)
  load_autoencoder(run_dir)       the trained model of a run directory (cvmljax.training.checkpoint)

Batches come from cvmljax.data.batches, the mesh from cvmljax.data.sharding. Schedule: PyTorch's
ReduceLROnPlateau on the per-epoch validation loss (cvmljax.training.plateau), then early stopping once
the lr is at its floor and train.early_stop_patience epochs pass without a new best, at most
train.max_epochs epochs (train.lr_schedule="cosine" or "constant_cosine" instead anneal the lr
per epoch to its floor at max_epochs and run them all); the best checkpoint holds the weights of
the epoch with the lowest validation loss. Reported losses are per crop: the reference's per-batch sums (docs/method.md,
Training and augmentation) summed over the epoch and divided by the number of crops seen;
ReduceLROnPlateau's relative test is scale-invariant, so this does not change the schedule.
"""

from __future__ import annotations

import copy
import dataclasses
import functools
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import nnx, struct
from jax.sharding import Mesh

from cvmljax.core.config import AEConfig, TrainConfig
from cvmljax.data import augment, augment_real, background
from cvmljax.data.batches import (
    BatchFeeder,
    TrainDataError,
    check_backgrounds,
    check_data,
    epoch_batches,
    validation_loss,
)
from cvmljax.data.sharding import DATA_AXIS, batch_sharded, make_mesh, replicated
from cvmljax.nn import losses, models
from cvmljax.training import checkpoint
from cvmljax.training.plateau import PlateauState, plateau_step
from cvmljax.training.schedules import epoch_lr, plateau_config, should_stop_early


class TrainingDivergedError(ValueError):
    """A training step produced a NaN or Inf loss; the message names the step."""


@struct.dataclass
class TrainState:
    """Everything a step updates; replicated over the mesh and donated to the step."""

    params: Any  # nnx.State of nnx.Param
    batch_stats: Any  # nnx.State of nnx.BatchStat (running mean and variance)
    opt_state: Any  # optax.inject_hyperparams(adamw) state; hyperparams["learning_rate"] is live
    step: jax.Array  # int32 scalar, number of updates applied so far


def make_optimizer(train: TrainConfig) -> optax.GradientTransformation:
    """AdamW with PyTorch's defaults (weight decay 1e-2, on every parameter as torch does);
    the lr is a hyperparameter in the state so the host-side plateau controller can change it."""
    return optax.inject_hyperparams(optax.adamw)(
        learning_rate=train.learning_rate,
        b1=train.b1,
        b2=train.b2,
        eps=train.eps,
        weight_decay=train.weight_decay,
    )


def check_config(cfg: AEConfig) -> None:
    """Rejects combinations that would train something other than what was asked for."""
    if cfg.model.arch == "aae" and cfg.train.kl_weight != 0:
        raise ValueError("model.arch=aae is a plain autoencoder (no variance): set train.kl_weight=0")
    if cfg.train.batch_size < 1:
        raise ValueError(f"train.batch_size: expected >= 1, got {cfg.train.batch_size}")
    if cfg.train.kl_weight < 0:
        raise ValueError(f"train.kl_weight: expected >= 0, got {cfg.train.kl_weight}")


@functools.partial(jax.jit, static_argnums=0)
def _initial_variables(model_cfg, init_key: jax.Array):
    """The model's initial (params, batch_stats) in one jitted call: the same values as building
    it eagerly (tests/test_train.py), where eager init compiles one kernel per weight shape
    (~10 s of a demo autoencoder's start on one core)."""
    model = models.build_autoencoder(model_cfg, nnx.Rngs(params=init_key))
    _, params, batch_stats = nnx.split(model, nnx.Param, nnx.BatchStat)
    return params, batch_stats


def init_state(cfg: AEConfig, mesh: Mesh | None = None) -> tuple[nnx.GraphDef, TrainState]:
    """The model's graphdef and the initial state from cfg.train.seed (replicated on mesh)."""
    init_key = jax.random.fold_in(jax.random.key(cfg.train.seed), 0)
    graphdef, _, _ = nnx.split(
        nnx.eval_shape(lambda: models.build_autoencoder(cfg.model, nnx.Rngs(0))), nnx.Param, nnx.BatchStat
    )
    params, batch_stats = _initial_variables(cfg.model, init_key)
    tx = make_optimizer(cfg.train)
    state = TrainState(params=params, batch_stats=batch_stats, opt_state=tx.init(params), step=jnp.zeros((), jnp.int32))
    if mesh is not None:
        state = jax.device_put(state, replicated(mesh))
    return graphdef, state


def abstract_state(cfg: AEConfig, mesh: Mesh) -> tuple[nnx.GraphDef, TrainState]:
    """Shapes-only state (jax.ShapeDtypeStruct leaves carrying the replicated sharding) for
    restoring a checkpoint without initialising anything."""
    graphdef, shapes = nnx.eval_shape(lambda: init_state(cfg))
    sharding = replicated(mesh)
    shapes = jax.tree.map(lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=sharding), shapes)
    return graphdef, shapes


def to_unit_float(images_uint8: jax.Array) -> jax.Array:
    """uint8 images -> float32 in [0, 1] (done on the device, inside the step)."""
    return images_uint8.astype(jnp.float32) / 255.0


def augment_inputs(
    train: TrainConfig,
    key: jax.Array,
    crops_BxSxSx3: jax.Array,
    masks_BxSxS=None,
    backgrounds=None,
    *,
    keep_window: bool = False,
):
    """What an autoencoder of `train` sees of a batch of float crops in [0, 1]: background
    replacement (train.background_prob > 0; masks and the photo patches needed) and then the
    augmentation preset, drawn from `key`. The one definition of the training input, shared by
    the train step and the heads' augmented latents (cvmljax.training.augmented_latents). Jittable.
    keep_window: the preset's window shift and scale left out, so the crops keep their boxes
    (the copies that the box-reading heads fit on; never in training)."""
    crops = crops_BxSxSx3
    if train.background_prob > 0:
        if masks_BxSxS is None or backgrounds is None:
            raise ValueError("augment_inputs: train.background_prob > 0 needs the masks and the background patches")
        # Its own key folded from the augmentation's, so runs without it draw exactly as before.
        bg_key = jax.random.fold_in(key, 0x6B67)
        crops = background.replace_backgrounds(bg_key, crops, masks_BxSxS, backgrounds, train.background_prob)
    if train.augment and train.augment_preset == "real":
        crops = augment_real.augment_batch(key, crops, keep_window=keep_window)
    elif train.augment:
        crops = augment.augment_batch(
            key, crops, prob=train.augment_prob, random_erasing=train.random_erasing, keep_window=keep_window
        )
    return crops


def make_train_step(graphdef: nnx.GraphDef, cfg: AEConfig, mesh: Mesh, backgrounds=None) -> Callable:
    """train_step(state, batch, key) -> (state, metrics), jitted once with the state donated.

    batch: {"crops": uint8 BxSxSx3, "targets": uint8 BxSxSx3} split along "data", plus "masks"
    uint8 BxSxS when train.background_prob > 0; backgrounds: its uint8 (P, S, S, 3) photo
    patches (replicated on the devices, a constant of the step). key: the run's
    base key; the step folds in state.step, so the randomness of step k never depends on how
    the run got there (resume-safe). Augmentation touches the inputs only, never the targets.
    metrics: {"loss", "recon", "kl"} summed over the batch (the reference's per-batch ELBO).
    """
    train, tx = cfg.train, make_optimizer(cfg.train)
    sample = cfg.train.kl_weight > 0  # alpha = 0: a plain autoencoder, z = mu
    rep, data = replicated(mesh), batch_sharded(mesh)
    if train.background_prob > 0:
        if backgrounds is None:
            raise ValueError("make_train_step: train.background_prob > 0 needs the background patches")
        backgrounds = jax.device_put(jnp.asarray(backgrounds, jnp.uint8), rep)

    def train_step(state: TrainState, batch: dict, key: jax.Array):
        key = jax.random.fold_in(key, state.step)
        augment_key, noise_key = jax.random.split(key)
        crops = augment_inputs(train, augment_key, to_unit_float(batch["crops"]), batch.get("masks"), backgrounds)
        targets = to_unit_float(batch["targets"])

        def loss_fn(params, batch_stats):
            # copy=True: fresh Variables at this trace level, so BatchNorm may update them
            model = nnx.merge(graphdef, params, batch_stats, copy=True)
            recon, mu, logvar = model(crops, train=True, noise_key=noise_key if sample else None)
            loss, parts = losses.elbo_loss(
                recon.astype(jnp.float32), targets, mu.astype(jnp.float32), logvar.astype(jnp.float32), train.kl_weight
            )
            return loss, (parts, nnx.state(model, nnx.BatchStat))

        (loss, (parts, batch_stats)), grads = jax.value_and_grad(loss_fn, has_aux=True)(state.params, state.batch_stats)
        updates, opt_state = tx.update(grads, state.opt_state, state.params)
        params = optax.apply_updates(state.params, updates)
        new_state = state.replace(params=params, batch_stats=batch_stats, opt_state=opt_state, step=state.step + 1)
        metrics = {"loss": loss, "recon": parts["recon"], "kl": parts["kl"]}
        return new_state, metrics

    return jax.jit(train_step, in_shardings=(rep, data, rep), out_shardings=(rep, rep), donate_argnums=0)


def make_eval_step(graphdef: nnx.GraphDef, mesh: Mesh) -> Callable:
    """eval_step(state, batch, mask) -> summed squared error of the masked crops, from mu.

    BatchNorm uses its running statistics (train=False) and z = mu (no sampling); mask (B,)
    float32 is 1 for real crops and 0 for the padding of the last batch.
    """

    def eval_step(state: TrainState, batch: dict, mask_B: jax.Array):
        model = nnx.merge(graphdef, state.params, state.batch_stats)
        recon, _, _ = model(to_unit_float(batch["crops"]), train=False, noise_key=None)
        keep = mask_B[:, None, None, None]
        return losses.reconstruction_sse(recon.astype(jnp.float32) * keep, to_unit_float(batch["targets"]) * keep)

    rep, data = replicated(mesh), batch_sharded(mesh)
    return jax.jit(eval_step, in_shardings=(rep, data, data), out_shardings=rep)


def make_reconstruct(graphdef: nnx.GraphDef) -> Callable:
    """reconstruct(state, crops_uint8) -> recon float32 in [0, 1] from mu (for the grids)."""

    @jax.jit
    def reconstruct(state: TrainState, crops_BxSxSx3):
        model = nnx.merge(graphdef, state.params, state.batch_stats)
        return model(to_unit_float(crops_BxSxSx3), train=False, noise_key=None)[0]

    return reconstruct


@dataclass
class TrainResult:
    """What a training run produced; the weights themselves are in run_dir/checkpoints."""

    run_dir: Path
    best_val_loss: float  # per-crop summed squared error of the best epoch
    best_epoch: int  # 0-based epoch whose weights are in the best checkpoint
    epochs_completed: int
    steps: int  # optimizer updates applied
    stop_reason: str  # "early_stop" | "max_epochs"
    history: list[dict] = field(default_factory=list)  # the metrics.jsonl lines


def set_learning_rate(state: TrainState, lr: float, mesh: Mesh) -> TrainState:
    """The state with AdamW's injected lr replaced (host side, between epochs)."""
    hyper = dict(state.opt_state.hyperparams)
    hyper["learning_rate"] = jax.device_put(jnp.asarray(lr, jnp.float32), replicated(mesh))
    return state.replace(opt_state=state.opt_state._replace(hyperparams=hyper))


def _check_finite(step: int, epoch: int, metrics: dict, last_good: str) -> dict:
    values = {k: float(v) for k, v in jax.device_get(metrics).items()}
    if not all(math.isfinite(v) for v in values.values()):
        bad = ", ".join(f"{k}={v}" for k, v in values.items())
        raise TrainingDivergedError(
            f"training step {step} (epoch {epoch}): non-finite loss ({bad}); stopped, "
            f"last good checkpoint kept: {last_good}"
        )
    return values


def _fresh_host_state(cfg: AEConfig, n_train: int, n_val: int) -> dict:
    """The host-side part of the training state (JSON; saved with every checkpoint)."""
    return {
        "epoch": 0,  # epoch in progress
        "step_in_epoch": 0,  # batches of that epoch already applied
        "epoch_sums": {"loss": 0.0, "recon": 0.0, "kl": 0.0},  # of the batches already applied
        "epoch_seconds": 0.0,  # training time spent in the epoch so far
        "plateau": dataclasses.asdict(PlateauState(lr=cfg.train.learning_rate)),
        "best_val_loss": math.inf,  # strict best, selects the best checkpoint
        "best_epoch": -1,
        "epochs_since_best": 0,
        "stop_reason": None,  # set once the run has finished
        "seed": cfg.train.seed,
        "n_train": n_train,  # a resume must see the same data
        "n_val": n_val,
    }


class CheckpointCadence:
    """When the epoch loop writes checkpoints. An epoch end is saved once
    train.checkpoint_every_seconds passed since the last save (the last epoch always is): an
    orbax save costs ~0.7 s, as much as a whole demo-size epoch's steps. A new best epoch in
    between is kept as a device copy and written before any later save, so the newest
    checkpoint on disk never hides an unwritten best; a kill loses at most that much work (the
    resume replays it bitwise) and an exception still writes the pending best."""

    def __init__(self, run: checkpoint.RunDir, every_seconds: float, clock: Callable[[], float] = time.perf_counter):
        self.run, self.every_seconds, self.clock = run, every_seconds, clock
        self.last = clock()
        self.best = None  # (step, state copy, host copy) of a best epoch not on disk yet

    def flush_best(self) -> None:
        if self.best is not None:
            step, state, host = self.best
            self.best = None
            self.run.save_best(step, state, host)

    def latest(self, step: int, state: TrainState, host: dict) -> None:
        self.flush_best()
        self.run.save_latest(step, state, host)
        self.last = self.clock()

    def epoch_end(self, step: int, state: TrainState, host: dict, *, improved: bool, force: bool) -> None:
        due = force or self.clock() - self.last >= self.every_seconds
        if improved and due:  # a resume takes the newer of best and latest: one save, not two
            self.best = None  # superseded by this one
            self.run.save_best(step, state, host)
            self.last = self.clock()
        elif improved:
            # A copy: the state itself is donated to the next step.
            self.best = (step, jax.tree.map(jnp.copy, state), copy.deepcopy(host))
        elif due:
            self.latest(step, state, host)


def train_autoencoder(
    cfg: AEConfig,
    train_data,
    val_data,
    run_dir,
    *,
    resume: bool = False,
    progress: bool = False,
    max_steps: int | None = None,
) -> TrainResult:
    """Trains one autoencoder; writes checkpoints, metrics.jsonl, curves and grids to run_dir.

    train_data, val_data: objects with .crops and .targets, uint8 (N, S, S, 3), indexable by
    sorted index arrays (a ShardSet, a Subset of one, numpy arrays in a namespace).
    resume: continue from run_dir's latest checkpoint (the run ends with the same weights as
    an uninterrupted one). Without it, run_dir must not hold a run yet.
    max_steps: stop (as if killed) after this many optimizer updates in total, right after
    the step's checkpoint -- for tests of resume and for time-boxed runs.
    """
    check_config(cfg)
    run_dir = Path(run_dir)
    S = cfg.model.image_size
    n_train = check_data(train_data, "train data", S)
    n_val = check_data(val_data, "validation data", S)
    with_backgrounds = cfg.train.background_prob > 0
    bank = check_backgrounds(train_data, "train data", S) if with_backgrounds else None
    B = cfg.train.batch_size
    if n_train < B:
        raise TrainDataError(f"train data: {n_train} crops, fewer than train.batch_size={B}")
    if n_val < 1:
        raise TrainDataError("validation data: no crops (raise train.val_fraction?)")

    mesh = make_mesh()
    run = checkpoint.RunDir.open(run_dir, cfg, resume=resume)
    graphdef, state = init_state(cfg, mesh)
    host = _fresh_host_state(cfg, n_train, n_val)
    if resume and run.resume_step() is not None:
        _, shapes = abstract_state(cfg, mesh)
        state, host = run.restore_latest(shapes)
        if (host["n_train"], host["n_val"]) != (n_train, n_val):
            raise TrainDataError(
                f"{run_dir}: the run was trained on {host['n_train']} train / {host['n_val']} "
                f"validation crops, now given {n_train} / {n_val}; resume needs the same data"
            )
    history = run.read_history(before_epoch=host["epoch"])

    base_key = jax.random.fold_in(jax.random.key(cfg.train.seed), 1)
    base_key = jax.device_put(base_key, replicated(mesh))
    train_step = make_train_step(graphdef, cfg, mesh, backgrounds=bank)
    eval_step = make_eval_step(graphdef, mesh)
    reconstruct = make_reconstruct(graphdef)
    train_feed = BatchFeeder(train_data, mesh, B, with_masks=with_backgrounds)
    val_feed = BatchFeeder(val_data, mesh, B)
    saves = CheckpointCadence(run, cfg.train.checkpoint_every_seconds)

    try:
        return _epochs(
            cfg,
            run,
            saves,
            state,
            host,
            history,
            train_step,
            eval_step,
            reconstruct,
            train_feed,
            val_feed,
            val_data,
            mesh,
            base_key,
            progress,
            max_steps,
        )
    except BaseException:
        saves.flush_best()  # a divergence or Ctrl-C keeps the best epoch reached
        raise
    finally:
        run.close()


def _epochs(
    cfg,
    run,
    saves,
    state,
    host,
    history,
    train_step,
    eval_step,
    reconstruct,
    train_feed,
    val_feed,
    val_data,
    mesh,
    base_key,
    progress,
    max_steps,
) -> TrainResult:
    """The epoch loop of train_autoencoder (resumes at host["epoch"], host["step_in_epoch"])."""
    from cvmljax.viz import plots  # matplotlib, only once training runs

    B = cfg.train.batch_size
    n_train, n_val = host["n_train"], host["n_val"]
    pcfg = plateau_config(cfg.train)
    steps_per_epoch = n_train // B
    every = cfg.train.checkpoint_every_steps
    grid_idx = np.arange(min(8, n_val))
    last_plot = -math.inf

    def finish(reason: str | None) -> TrainResult:
        return TrainResult(
            run_dir=run.path,
            best_val_loss=host["best_val_loss"],
            best_epoch=host["best_epoch"],
            epochs_completed=host["epoch"],
            steps=host["epoch"] * steps_per_epoch + host["step_in_epoch"],
            stop_reason=reason or "stopped",
            history=history,
        )

    if host["stop_reason"] == "early_stop" or (
        host["stop_reason"] == "max_epochs" and host["epoch"] >= cfg.train.max_epochs
    ):
        return finish(host["stop_reason"])
    host["stop_reason"] = None

    state = set_learning_rate(state, epoch_lr(cfg.train, host["epoch"], PlateauState(**host["plateau"])), mesh)
    while host["epoch"] < cfg.train.max_epochs:
        epoch = host["epoch"]
        order = epoch_batches(n_train, B, cfg.train.seed, epoch)
        bar = None
        if progress:
            from tqdm import tqdm

            bar = tqdm(
                total=steps_per_epoch,
                initial=host["step_in_epoch"],
                desc=f"epoch {epoch + 1}/{cfg.train.max_epochs}",
                leave=False,
            )
        t0 = time.perf_counter()
        pending = None  # (global step, batch in epoch, metrics) of the step in flight
        sums = host["epoch_sums"]

        def settle():
            """Fetches the in-flight step's metrics (blocking) and adds them to the epoch sums."""
            nonlocal pending
            if pending is not None:
                step_no, metrics = pending
                pending = None
                values = _check_finite(step_no, epoch, metrics, run.last_good())
                for k in sums:
                    sums[k] += values[k]
                if bar is not None:
                    bar.update(1)
                    bar.set_postfix(loss=f"{values['loss'] / B:.2f}", kl=f"{values['kl'] / B:.2f}")

        i = host["step_in_epoch"]
        next_batch = train_feed.batch(order[i]) if i < steps_per_epoch else None
        while i < steps_per_epoch:
            step_no = epoch * steps_per_epoch + i  # updates applied before this one
            state, metrics = train_step(state, next_batch, base_key)
            # Gather the next batch on the host while the device runs this step, then block
            # on the previous step's metrics only.
            next_batch = train_feed.batch(order[i + 1]) if i + 1 < steps_per_epoch else None
            settle()
            pending = (step_no, metrics)
            i += 1
            done = step_no + 1
            stop_now = max_steps is not None and done >= max_steps
            if i < steps_per_epoch and ((every and done % every == 0) or stop_now):
                settle()  # never checkpoint a state whose loss was not checked
                host.update(step_in_epoch=i, epoch_seconds=host["epoch_seconds"] + time.perf_counter() - t0)
                t0 = time.perf_counter()
                saves.latest(done, state, host)
                if stop_now:
                    if bar is not None:
                        bar.close()
                    return finish(None)
        settle()
        if bar is not None:
            bar.close()
        epoch_seconds = host["epoch_seconds"] + time.perf_counter() - t0

        val_loss = validation_loss(eval_step, state, val_feed, n_val)
        lr_used = epoch_lr(cfg.train, epoch, PlateauState(**host["plateau"]))
        plateau = plateau_step(PlateauState(**host["plateau"]), val_loss, pcfg)
        next_lr = epoch_lr(cfg.train, epoch + 1, plateau)
        improved = val_loss < host["best_val_loss"]
        done = (epoch + 1) * steps_per_epoch
        if improved:
            host.update(best_val_loss=val_loss, best_epoch=epoch, epochs_since_best=0)
        else:
            host["epochs_since_best"] += 1
        n_seen = steps_per_epoch * B
        line = {
            "epoch": epoch,
            "step": done,
            "lr": lr_used,
            "next_lr": next_lr,
            "train_loss": sums["loss"] / n_seen,
            "train_recon": sums["recon"] / n_seen,
            "train_kl": sums["kl"] / n_seen,
            "val_loss": val_loss,
            "best_val_loss": host["best_val_loss"],
            "epoch_seconds": epoch_seconds,
            "time": time.time(),
        }
        reason = None
        # A fixed schedule runs its max_epochs: the plateau controller only keeps its books.
        plateau_stops = cfg.train.lr_schedule == "plateau"
        if plateau_stops and should_stop_early(plateau, pcfg, host["epochs_since_best"], cfg.train.early_stop_patience):
            reason = "early_stop"
        elif epoch + 1 >= cfg.train.max_epochs:
            reason = "max_epochs"
        host.update(
            epoch=epoch + 1,
            step_in_epoch=0,
            epoch_seconds=0.0,
            plateau=dataclasses.asdict(plateau),
            epoch_sums={"loss": 0.0, "recon": 0.0, "kl": 0.0},
            stop_reason=reason,
        )
        history.append(line)
        # The metrics line goes first: a resume drops lines of epochs it replays, so a kill
        # between any two of these writes neither loses nor duplicates an epoch.
        run.append_metrics(line)
        last_epoch = reason is not None or (max_steps is not None and done >= max_steps)
        saves.epoch_end(done, state, host, improved=improved, force=last_epoch)
        state = set_learning_rate(state, next_lr, mesh)
        if jax.process_index() == 0 and (last_epoch or time.perf_counter() - last_plot >= 20.0):
            # matplotlib takes ~0.5 s a figure: at most one every 20 s, and the final one
            plots.training_curves(history, run.curves_path)
            last_plot = time.perf_counter()
        if cfg.train.recon_grid_every and (epoch + 1) % cfg.train.recon_grid_every == 0:
            # Every process joins the computation (the state lives on the global mesh).
            crops = np.asarray(val_data.crops[grid_idx])
            recon = np.asarray(jax.device_get(reconstruct(state, jax.device_put(crops, replicated(mesh)))))
            if jax.process_index() == 0:
                plots.reconstruction_grid(
                    crops,
                    np.asarray(val_data.targets[grid_idx]),
                    recon,
                    run.grid_path(epoch),
                    title=f"epoch {epoch + 1}",
                )
        if progress:
            print(
                f"epoch {epoch + 1}: train {line['train_loss']:.3f} (recon {line['train_recon']:.3f}"
                f", kl {line['train_kl']:.3f}) val {val_loss:.3f} lr {lr_used:.2e} "
                f"{epoch_seconds:.1f}s",
                flush=True,
            )
        if max_steps is not None and done >= max_steps:
            return finish(reason)
        if reason is not None:
            return finish(reason)
    return finish(host["stop_reason"] or "max_epochs")


def load_autoencoder(run_dir, which: str = "best"):
    """(model, cfg): the trained autoencoder of a run directory, BatchNorm statistics included.

    which: "best" (the best validation epoch) or "latest". The model is an nnx.Module ready
    for model.encode(images, train=False); restored onto the default device.
    """
    if which not in ("best", "latest"):
        raise ValueError(f"which: expected 'best' or 'latest', got {which!r}")
    cfg = checkpoint.read_config(run_dir)
    mesh = jax.sharding.Mesh(jax.devices()[:1], (DATA_AXIS,))
    graphdef, shapes = abstract_state(cfg, mesh)
    run = checkpoint.RunDir(run_dir)
    try:
        if which == "best":
            state, _ = run.restore_best(shapes)
        else:
            if run.resume_step() is None:
                raise FileNotFoundError(f"{run.path / 'checkpoints' / 'latest'}: no checkpoint yet")
            state, _ = run.restore_latest(shapes)
    finally:
        run.close()
    return nnx.merge(graphdef, state.params, state.batch_stats), cfg
