"""The pose heads: the 6D rotation MLP and the 2D-centre MLP on frozen latents (docs/method.md, Heads and KNN).

Heads are plain pytrees of arrays (`MLPHead`), not Flax modules: the whole training run is one
`lax.while_loop` whose carry holds the weights, the AdamW state, the best weights, the plateau
controller and the per-epoch history, and a NamedTuple of arrays is the simplest thing to carry,
to donate and to save as .npz. The layers follow PyTorch's nn.Linear (the reference is PyTorch):
weight and bias ~ U(-1/sqrt(fan_in), 1/sqrt(fan_in)), ELU between layers, none after the last.

Inputs are fed raw by default, as the reference does (mu, and box pixels of order 100). The
option `HeadsConfig.standardize_inputs` z-scores them with training statistics kept inside the
head (our option, not the paper's).

Training reproduces the reference loop (scripts/mlp_r.py, mlp_t.py of CVML-Pose) epoch for epoch:
one full-batch AdamW step, then the validation loss under the new weights, then PyTorch's
ReduceLROnPlateau step (mode min, relative threshold, eps on the lr change), then "new best
(strictly lower validation loss) -> keep these weights, reset the stop counter; worse while the
lr is at its floor -> count", stopping when the counter reaches `early_stop_patience`.
"""

from __future__ import annotations

import functools
import json
import math
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import optax

from cvmljax.core import atomic
from cvmljax.core.geometry import rot6d_to_matrix

# The heads' config is plain data (cvmljax.core.heads_config, where the presets table reads it);
# it is re-exported here, beside the heads it configures.
from cvmljax.core.heads_config import (  # noqa: F401
    HeadsConfig,
    HeadsError,
    config_dict,
    demo,
    paper,
    tiny,
    with_overrides,
)

ROTATION_SIZES = (128, 64, 32, 16, 6)
CENTRE_SIZES = (133, 64, 32, 16, 8, 2)


class MLPHead(NamedTuple):
    """An MLP as arrays: layers[i] = {"kernel": (in, out), "bias": (out,)}; x -> (x - shift) / scale first."""

    layers: tuple[dict[str, jax.Array], ...]
    in_shift: jax.Array  # (D,) subtracted from the inputs (zeros unless standardize_inputs)
    in_scale: jax.Array  # (D,) inputs divided by this after the shift (ones unless standardize_inputs)


def init_mlp(key: jax.Array, sizes: tuple[int, ...]) -> MLPHead:
    """PyTorch nn.Linear's default init: kaiming_uniform(a=sqrt(5)) = U(+-1/sqrt(fan_in)), bias alike."""
    shapes = [s for fan_in, fan_out in zip(sizes[:-1], sizes[1:]) for s in ((fan_in, fan_out), (fan_out,))]
    # One draw for every weight, cut into layers: a single small random kernel to compile, where a
    # draw per array (or a jitted init) costs seconds of XLA compile on a CPU.
    flat = np.asarray(jax.random.uniform(key, (sum(math.prod(s) for s in shapes),), jnp.float32, -1.0, 1.0))
    layers, start = [], 0
    for fan_in, fan_out in zip(sizes[:-1], sizes[1:]):
        bound = np.float32(1.0 / np.sqrt(fan_in))
        n_w, n_b = fan_in * fan_out, fan_out
        layers.append(
            {
                "kernel": jnp.asarray(flat[start : start + n_w].reshape(fan_in, fan_out) * bound),
                "bias": jnp.asarray(flat[start + n_w : start + n_w + n_b] * bound),
            }
        )
        start += n_w + n_b
    return MLPHead(tuple(layers), jnp.zeros(sizes[0], jnp.float32), jnp.ones(sizes[0], jnp.float32))


def init_rotation_head(key: jax.Array, latent_dim: int = ROTATION_SIZES[0]) -> MLPHead:
    """L -> 64 -> 32 -> 16 -> 6 (10,966 parameters for the paper's L = 128)."""
    return init_mlp(key, (latent_dim, *ROTATION_SIZES[1:]))


def init_centre_head(key: jax.Array, latent_dim: int = ROTATION_SIZES[0]) -> MLPHead:
    """L + 5 -> 64 -> 32 -> 16 -> 8 -> 2 (11,338 parameters for L = 128)."""
    return init_mlp(key, (latent_dim + 5, *CENTRE_SIZES[1:]))


def input_dim(head: MLPHead) -> int:
    """Features a head takes: L for the rotation head, L + 5 for the centre head."""
    return int(head.layers[0]["kernel"].shape[0])


def count_params(head: MLPHead) -> int:
    """Trainable parameters (kernels and biases; the input shift and scale are not trained)."""
    return int(sum(leaf.size for leaf in jax.tree.leaves(head.layers)))


def mlp_apply(head: MLPHead, x_NxD: jax.Array) -> jax.Array:
    """The MLP on a batch (N, D) -> (N, out); ELU between layers, linear output."""
    x = (x_NxD - head.in_shift[None, :]) / head.in_scale[None, :]
    for i, layer in enumerate(head.layers):
        x = x @ layer["kernel"] + layer["bias"][None, :]
        if i < len(head.layers) - 1:
            x = jax.nn.elu(x)
    return x


def rotation_from_latent(head: MLPHead, mu_NxL: jax.Array) -> jax.Array:
    """Rotation matrices (N, 3, 3) from latents: the MLP's 6D output through Gram-Schmidt (jittable)."""
    return rot6d_to_matrix(mlp_apply(head, mu_NxL))


def rotation_l1_loss(pred_Nx6: jax.Array, R_Nx3x3: jax.Array) -> jax.Array:
    """The reference's loss: mean |GS(pred) - R| over all N x 9 entries (nn.L1Loss)."""
    return jnp.mean(jnp.abs(rot6d_to_matrix(pred_Nx6) - R_Nx3x3))


def symmetric_rotation_l1_loss(pred_Nx6: jax.Array, R_Nx3x3: jax.Array, sym_Sx3x3: jax.Array) -> jax.Array:
    """Mean over samples of min over symmetries S of mean |GS(pred) - R S| (9 entries).

    R S is the GT rotation composed with a model symmetry (bop_toolkit convention: the pose
    (R, t) equals (R S_R, R S_t + t)); the identity is always included. A scan over S keeps the
    memory at O(N), whatever the number of symmetries (a continuous one gives ~315).
    """
    R_pred = rot6d_to_matrix(pred_Nx6)
    sym = jnp.concatenate([jnp.eye(3, dtype=R_pred.dtype)[None], sym_Sx3x3.astype(R_pred.dtype)], axis=0)

    def step(best_N, S):
        err = jnp.mean(jnp.abs(R_pred - R_Nx3x3 @ S[None]), axis=(1, 2))
        return jnp.minimum(best_N, err), None

    best, _ = jax.lax.scan(step, jnp.full(R_pred.shape[:1], jnp.inf, R_pred.dtype), sym)
    return jnp.mean(best)


def centre_l1_loss(pred_Nx2: jax.Array, centre_Nx2: jax.Array) -> jax.Array:
    """Mean |pred - centre| in px over the N x 2 entries (nn.L1Loss)."""
    return jnp.mean(jnp.abs(pred_Nx2 - centre_Nx2))


def _loss_fn(kind: str):
    if kind == "rotation":
        return lambda pred, y, sym: rotation_l1_loss(pred, y)
    if kind == "rotation_sym":
        return symmetric_rotation_l1_loss
    if kind == "centre":
        return lambda pred, y, sym: centre_l1_loss(pred, y)
    raise HeadsError(f"unknown head kind {kind!r}")


class _FitState(NamedTuple):
    head: MLPHead
    opt_state: Any
    lr: jax.Array  # the lr of the next update (f32 scalar)
    best_head: MLPHead  # weights of the best validation epoch so far
    best_val: jax.Array  # lowest validation loss so far (strict comparisons, as the reference)
    best_epoch: jax.Array
    sched_best: jax.Array  # ReduceLROnPlateau's own best (relative threshold)
    num_bad: jax.Array  # ReduceLROnPlateau's bad-epoch counter
    no_improve: jax.Array  # epochs at the lr floor without a new best (the stop counter)
    epoch: jax.Array  # epochs done
    stopped: jax.Array  # early stop fired
    nonfinite: jax.Array  # a NaN / inf loss appeared at epoch - 1
    hist_train: jax.Array  # (max_epochs,) training loss of each epoch (before its update)
    hist_val: jax.Array  # (max_epochs,) validation loss after each epoch's update
    hist_lr: jax.Array  # (max_epochs,) lr used by each epoch's update


def _optimizer(b1: float, b2: float, eps: float, weight_decay: float) -> optax.GradientTransformation:
    # lr 1 here, the real lr multiplies the update in the step: optax.adamw scales the decay by the
    # lr too (p -= lr (adam + wd p)), exactly PyTorch's AdamW, and the plateau controller can keep
    # the lr as one carried scalar.
    return optax.adamw(1.0, b1=b1, b2=b2, eps=eps, weight_decay=weight_decay)


def _controller(cfg: HeadsConfig) -> dict[str, jax.Array]:
    # Traced scalars, not static ones, so that configs differing only in schedule share one compile.
    return {
        "factor": jnp.float32(cfg.plateau_factor),
        "patience": jnp.int32(cfg.plateau_patience),
        "threshold": jnp.float32(cfg.plateau_threshold),
        "min_delta": jnp.float32(cfg.plateau_min_delta),
        "floor": jnp.float32(cfg.lr_floor),
        "stop_patience": jnp.int32(cfg.early_stop_patience),
    }


@functools.cache
def _chunk_runner(kind: str, b1: float, b2: float, eps: float, weight_decay: float):
    """A jitted `run(state, data, ctrl, chunk_end) -> state` running epochs until chunk_end or a stop."""
    loss_fn = _loss_fn(kind)
    opt = _optimizer(b1, b2, eps, weight_decay)

    def objective(layers, frozen, x, y, sym):
        head = frozen._replace(layers=layers)
        return loss_fn(mlp_apply(head, x), y, sym)

    def epoch_step(state: _FitState, data, ctrl) -> _FitState:
        x_train, y_train, x_val, y_val, sym = data
        e = state.epoch
        train_loss, grads = jax.value_and_grad(objective)(state.head.layers, state.head, x_train, y_train, sym)
        updates, opt_state = opt.update(grads, state.opt_state, state.head.layers)
        updates = jax.tree.map(lambda u: state.lr * u, updates)
        head = state.head._replace(layers=optax.apply_updates(state.head.layers, updates))
        val_loss = objective(head.layers, head, x_val, y_val, sym)

        # torch.optim.lr_scheduler.ReduceLROnPlateau.step(val_loss), mode min, threshold_mode rel.
        better = val_loss < state.sched_best * (1.0 - ctrl["threshold"])
        sched_best = jnp.where(better, val_loss, state.sched_best)
        num_bad = jnp.where(better, 0, state.num_bad + 1)
        reduce = num_bad > ctrl["patience"]
        reduced_lr = jnp.maximum(state.lr * ctrl["factor"], ctrl["floor"])
        lr = jnp.where(reduce & (state.lr - reduced_lr > ctrl["min_delta"]), reduced_lr, state.lr)
        num_bad = jnp.where(reduce, 0, num_bad)

        # The reference's best-weights / early-stop bookkeeping, after the scheduler step.
        improved = val_loss < state.best_val
        best_head = jax.tree.map(lambda new, old: jnp.where(improved, new, old), head, state.best_head)
        worse_at_floor = (val_loss > state.best_val) & (lr == ctrl["floor"])
        no_improve = jnp.where(improved, 0, jnp.where(worse_at_floor, state.no_improve + 1, state.no_improve))

        return _FitState(
            head=head,
            opt_state=opt_state,
            lr=lr,
            best_head=best_head,
            best_val=jnp.where(improved, val_loss, state.best_val),
            best_epoch=jnp.where(improved, e, state.best_epoch),
            sched_best=sched_best,
            num_bad=num_bad,
            no_improve=no_improve,
            epoch=e + 1,
            stopped=no_improve >= ctrl["stop_patience"],
            nonfinite=~(jnp.isfinite(train_loss) & jnp.isfinite(val_loss)),
            hist_train=state.hist_train.at[e].set(train_loss),
            hist_val=state.hist_val.at[e].set(val_loss),
            hist_lr=state.hist_lr.at[e].set(state.lr),
        )

    def run(state: _FitState, data, ctrl, chunk_end) -> _FitState:
        def cond(s):
            return (s.epoch < chunk_end) & ~s.stopped & ~s.nonfinite

        return jax.lax.while_loop(cond, lambda s: epoch_step(s, data, ctrl), state)

    return jax.jit(run, donate_argnums=(0,))


def _as_f32(name: str, a, shape_tail: tuple[int, ...]) -> jnp.ndarray:
    a = np.asarray(a, dtype=np.float32)
    if a.ndim != 1 + len(shape_tail) or a.shape[1:] != shape_tail or a.shape[0] == 0:
        raise HeadsError(f"{name}: expected shape (N>0, {', '.join(map(str, shape_tail))}), got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise HeadsError(f"{name}: {int(np.sum(~np.isfinite(a)))} non-finite value(s)")
    return jnp.asarray(a)


def _fit(kind, head, x_train, y_train, x_val, y_val, sym, cfg: HeadsConfig, progress: bool, callback):
    if cfg.standardize_inputs:
        x_np = np.asarray(x_train, dtype=np.float64)
        std = x_np.std(axis=0)
        head = head._replace(
            in_shift=jnp.asarray(x_np.mean(axis=0), jnp.float32),
            in_scale=jnp.asarray(np.where(std > 0, std, 1.0), jnp.float32),
        )
    opt_state = _optimizer(cfg.b1, cfg.b2, cfg.eps, cfg.weight_decay).init(head.layers)
    nan_history = functools.partial(jnp.full, (cfg.max_epochs,), jnp.nan, jnp.float32)
    # Every leaf its own buffer: the state is donated, and a buffer donated twice is an error.
    inf, zero = functools.partial(jnp.full, (), jnp.inf, jnp.float32), functools.partial(jnp.zeros, (), jnp.int32)
    state = _FitState(
        head=head,
        opt_state=opt_state,
        lr=jnp.float32(cfg.learning_rate),
        best_head=jax.tree.map(jnp.copy, head),
        best_val=inf(),
        best_epoch=jnp.full((), -1, jnp.int32),
        sched_best=inf(),
        num_bad=zero(),
        no_improve=zero(),
        epoch=zero(),
        stopped=jnp.zeros((), bool),
        nonfinite=jnp.zeros((), bool),
        hist_train=nan_history(),
        hist_val=nan_history(),
        hist_lr=nan_history(),
    )
    run = _chunk_runner(kind, cfg.b1, cfg.b2, cfg.eps, cfg.weight_decay)
    data, ctrl = (x_train, y_train, x_val, y_val, sym), _controller(cfg)

    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=cfg.max_epochs, desc=f"{kind} head", unit="epoch")
    done = 0
    while True:
        state = run(state, data, ctrl, jnp.int32(min(done + cfg.epochs_per_chunk, cfg.max_epochs)))
        epoch = int(state.epoch)
        if bar is not None:
            bar.update(epoch - done)
            bar.set_postfix(val=f"{float(state.best_val):.5g}", lr=f"{float(state.lr):.2g}")
        done = epoch
        if callback is not None:
            callback(epoch, float(state.best_val), float(state.lr))
        if bool(state.nonfinite):
            raise HeadsError(
                f"{kind} head: non-finite loss at epoch {epoch - 1} (lr {float(state.hist_lr[epoch - 1]):.3g})"
            )
        if bool(state.stopped) or epoch >= cfg.max_epochs:
            break
    if bar is not None:
        bar.close()

    history = {
        "train_loss": np.asarray(state.hist_train[:done]),
        "val_loss": np.asarray(state.hist_val[:done]),
        "lr": np.asarray(state.hist_lr[:done]),
        "best_epoch": int(state.best_epoch),
        "best_val_loss": float(state.best_val),
        "epochs": done,
        "stopped_early": bool(state.stopped),
    }
    return jax.device_get(state.best_head), history


def train_rotation_head(
    mu_train,
    R_train,
    mu_val,
    R_val,
    cfg: HeadsConfig,
    key: jax.Array,
    symmetries=None,
    progress: bool = False,
    callback=None,
) -> tuple[MLPHead, dict]:
    """Train the rotation MLP on latents mu (N, 128) against GT cam_R_m2c (N, 3, 3).

    symmetries: (S, 3, 3) model symmetry rotations, required when cfg.symmetry_aware (and refused
    otherwise, so a forgotten flag can't silently change the loss). progress: a tqdm bar;
    callback(epochs_done, best_val_loss, lr) after every chunk of cfg.epochs_per_chunk epochs
    (logging, timing). Returns the best-validation
    head and the history (per-epoch "train_loss", "val_loss", "lr" arrays, "best_epoch",
    "best_val_loss", "epochs", "stopped_early").
    """
    latent_dim = np.shape(mu_train)[-1] if np.ndim(mu_train) == 2 else ROTATION_SIZES[0]
    x_tr = _as_f32("train_rotation_head mu_train", mu_train, (latent_dim,))
    x_va = _as_f32("train_rotation_head mu_val", mu_val, (latent_dim,))
    y_tr = _as_f32("train_rotation_head R_train", R_train, (3, 3))
    y_va = _as_f32("train_rotation_head R_val", R_val, (3, 3))
    _check_rows("train_rotation_head", x_tr, y_tr, x_va, y_va)
    if cfg.symmetry_aware:
        if symmetries is None:
            raise HeadsError("train_rotation_head: cfg.symmetry_aware is set but no symmetries were given")
        sym = _as_f32("train_rotation_head symmetries", symmetries, (3, 3))
        kind = "rotation_sym"
    else:
        if symmetries is not None:
            raise HeadsError("train_rotation_head: symmetries given but cfg.symmetry_aware is False")
        sym, kind = jnp.eye(3, dtype=jnp.float32)[None], "rotation"
    return _fit(kind, init_rotation_head(key, latent_dim), x_tr, y_tr, x_va, y_va, sym, cfg, progress, callback)


def train_centre_head(
    features_train,
    centre_train,
    features_val,
    centre_val,
    cfg: HeadsConfig,
    key: jax.Array,
    progress: bool = False,
    callback=None,
) -> tuple[MLPHead, dict]:
    """Train the centre MLP: features [mu, x, y, w, h, s] (N, 133) (cvmljax.pose.readout.centre_features) against
    the projected object centre (N, 2) px (`geometry.centre_from_translation`). Returns as
    `train_rotation_head`."""
    in_dim = np.shape(features_train)[-1] if np.ndim(features_train) == 2 else CENTRE_SIZES[0]
    if in_dim < 6:
        raise HeadsError(
            f"train_centre_head features_train: expected (N, L + 5) features, got {np.shape(features_train)}"
        )
    x_tr = _as_f32("train_centre_head features_train", features_train, (in_dim,))
    x_va = _as_f32("train_centre_head features_val", features_val, (in_dim,))
    y_tr = _as_f32("train_centre_head centre_train", centre_train, (2,))
    y_va = _as_f32("train_centre_head centre_val", centre_val, (2,))
    _check_rows("train_centre_head", x_tr, y_tr, x_va, y_va)
    sym = jnp.eye(3, dtype=jnp.float32)[None]
    return _fit("centre", init_centre_head(key, in_dim - 5), x_tr, y_tr, x_va, y_va, sym, cfg, progress, callback)


def _check_rows(fn, x_tr, y_tr, x_va, y_va):
    if x_tr.shape[0] != y_tr.shape[0] or x_va.shape[0] != y_va.shape[0]:
        raise HeadsError(
            f"{fn}: inputs and targets differ in rows (train {x_tr.shape[0]} vs {y_tr.shape[0]}, "
            f"val {x_va.shape[0]} vs {y_va.shape[0]})"
        )


_apply_jit = jax.jit(mlp_apply)
_rotation_jit = jax.jit(rotation_from_latent)


def predict_rotation(head: MLPHead, mu_NxL) -> np.ndarray:
    """Rotation matrices cam_R_m2c (N, 3, 3) float32 from latents (N, L); jitted."""
    return np.asarray(_rotation_jit(head, _as_f32("predict_rotation mu", mu_NxL, (input_dim(head),))))


def predict_centre(head: MLPHead, features_NxD) -> np.ndarray:
    """Projected object centres (N, 2) px from cvmljax.pose.readout.centre_features rows (N, L + 5); jitted."""
    return np.asarray(_apply_jit(head, _as_f32("predict_centre features", features_NxD, (input_dim(head),))))


def save_head(path, head: MLPHead, meta: dict | None = None) -> Path:
    """Write a head to .npz (arrays only, no pickle), atomically; meta must be JSON-serialisable."""
    path = Path(path)
    arrays = {
        "in_shift": np.asarray(head.in_shift),
        "in_scale": np.asarray(head.in_scale),
        "meta_json": np.array(json.dumps(meta or {}, sort_keys=True)),
    }
    for i, layer in enumerate(head.layers):
        arrays[f"layer{i}_kernel"] = np.asarray(layer["kernel"])
        arrays[f"layer{i}_bias"] = np.asarray(layer["bias"])
    return atomic.write_npz(path, arrays)


def load_head(path) -> tuple[MLPHead, dict]:
    """Read a head written by `save_head` -> (head, meta)."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            n_layers = sum(1 for k in z.files if k.endswith("_kernel"))
            if n_layers == 0 or "in_shift" not in z.files:
                raise HeadsError(f"{path}: not a head file (expected layer0_kernel, ..., in_shift, in_scale)")
            layers = tuple(
                {"kernel": jnp.asarray(z[f"layer{i}_kernel"]), "bias": jnp.asarray(z[f"layer{i}_bias"])}
                for i in range(n_layers)
            )
            head = MLPHead(layers, jnp.asarray(z["in_shift"]), jnp.asarray(z["in_scale"]))
            meta = json.loads(str(z["meta_json"])) if "meta_json" in z.files else {}
    except (OSError, KeyError, ValueError) as err:
        if isinstance(err, HeadsError):
            raise
        raise HeadsError(f"{path}: cannot read head file ({err})") from err
    return head, meta
