"""The encode stage: frozen autoencoder, crops -> latent means mu, and the latents file.

mu (not a sample) is the representation every head and the KNN read (docs/method.md, Architectures: "for
validation and encoding use mu"). Crops are uint8 RGB (N, S, S, 3), converted to float in [0, 1]
on the device (as torchvision's ToTensor in the reference, and as cvmljax.training.train feeds them).
"""

from __future__ import annotations

import functools
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from cvmljax.core import atomic


class EncodeError(ValueError):
    """Bad input to the encode stage or a bad latents file, in one line."""


@functools.partial(jax.jit, static_argnums=0)
def _encode_batch(graphdef, state, crops_BxSxSx3):
    model = nnx.merge(graphdef, state)
    mu, _ = model.encode(crops_BxSxSx3.astype(jnp.float32) / 255.0, train=False)
    return mu.astype(jnp.float32)


@functools.partial(jax.jit, static_argnums=0)
def _reconstruct_batch(graphdef, state, crops_BxSxSx3):
    model = nnx.merge(graphdef, state)
    return model(crops_BxSxSx3.astype(jnp.float32) / 255.0, train=False, noise_key=None)[0]


def reconstruct(model, crops_NxSxSx3: np.ndarray) -> np.ndarray:
    """The decoder's output from mu of uint8 crops (N, S, S, 3), as uint8 (N, S, S, 3): one
    jitted call (an eager call of the net compiles each of its ~160 ops, ~4 s on a CPU)."""
    graphdef, state = nnx.split(model)
    recon = np.asarray(_reconstruct_batch(graphdef, state, np.asarray(crops_NxSxSx3, np.uint8)), np.float32)
    return np.clip(np.round(recon * 255.0), 0, 255).astype(np.uint8)


def encode_shards(model, crops_NxSxSx3, batch_size: int = 256) -> np.ndarray:
    """Latent means mu (N, L) float32 of uint8 crops (N, S, S, 3), in jitted batches.

    model: an nnx autoencoder (cvmljax.nn.models.build_autoencoder) or its (graphdef, state) pair;
    it is used in inference mode (BatchNorm running statistics). crops: any array-like indexable
    by row slices (a NumPy array, a memmap, a shards LazyArray). The last batch is padded to the
    batch size, so there is one compile; the next batch is read while the device works.
    """
    if isinstance(model, tuple):
        graphdef, state = model
    else:
        graphdef, state = nnx.split(model)
    shape, dtype = tuple(crops_NxSxSx3.shape), np.dtype(crops_NxSxSx3.dtype)
    if len(shape) != 4 or shape[1] != shape[2] or shape[3] != 3 or dtype != np.uint8:
        raise EncodeError(f"encode_shards: expected uint8 crops (N, S, S, 3), got {dtype} {shape}")
    if shape[0] == 0:
        raise EncodeError("encode_shards: no crops to encode (N = 0)")
    if batch_size < 1:
        raise EncodeError(f"encode_shards: batch_size must be >= 1, got {batch_size}")
    n = shape[0]
    batch_size = min(batch_size, n)
    out = None
    pending = None  # (start, rows, device array) of the batch in flight

    def collect(item):
        nonlocal out
        start, rows, mu = item
        mu = np.asarray(mu)
        if out is None:
            out = np.empty((n, mu.shape[1]), np.float32)
        out[start : start + rows] = mu[:rows]

    for start in range(0, n, batch_size):
        batch = np.asarray(crops_NxSxSx3[start : start + batch_size])
        rows = len(batch)
        if rows < batch_size:
            batch = np.concatenate([batch, np.zeros((batch_size - rows, *shape[1:]), np.uint8)])
        try:
            mu = _encode_batch(graphdef, state, batch)
        except (TypeError, ValueError) as err:
            raise EncodeError(f"encode_shards: crops of {shape[1]}x{shape[2]} px do not fit the model ({err})") from err
        if pending is not None:
            collect(pending)
        pending = (start, rows, mu)
    collect(pending)
    return out


def save_latents(path, mu_NxL, meta: dict | None = None) -> Path:
    """Write mu (N, L) and per-sample metadata arrays (each of length N) to one .npz, atomically.

    The file holds "mu" and every meta key (e.g. a ShardSet's meta: obj_id, cam_R_m2c, crop_box,
    ...), so the heads and the KNN can be trained from it alone. No pickle: object arrays refused.
    """
    path = Path(path)
    mu = np.asarray(mu_NxL)
    if mu.ndim != 2 or mu.dtype != np.float32:
        raise EncodeError(f"save_latents {path}: expected mu float32 (N, L), got {mu.dtype} {mu.shape}")
    arrays = {"mu": mu}
    for name, value in (meta or {}).items():
        value = np.asarray(value)
        if name == "mu":
            raise EncodeError(f"save_latents {path}: meta may not have a field named 'mu'")
        if value.dtype == object:
            raise EncodeError(f"save_latents {path}: meta field {name!r} is an object array (would need pickle)")
        if value.ndim == 0 or len(value) != len(mu):
            raise EncodeError(
                f"save_latents {path}: meta field {name!r} has shape {value.shape}, expected {len(mu)} rows"
            )
        arrays[name] = value
    return atomic.write_npz(path, arrays)


def load_latents(path) -> tuple[np.ndarray, dict[str, np.ndarray]]:
    """Read a file written by `save_latents` -> (mu (N, L) float32, meta dict of arrays)."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            if "mu" not in z.files:
                raise EncodeError(f"{path}: not a latents file (no 'mu' array)")
            arrays = {name: z[name] for name in z.files}
    except EncodeError:
        raise
    except (OSError, ValueError) as err:
        raise EncodeError(f"{path}: cannot read latents file ({err})") from err
    mu = arrays.pop("mu")
    for name, value in arrays.items():
        if len(value) != len(mu):
            raise EncodeError(f"{path}: field {name!r} has {len(value)} rows, mu has {len(mu)}")
    return mu, arrays
