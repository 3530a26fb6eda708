"""The frozen predictor's data and its network: one pure jitted function per object.

A `Predictor` holds, per object (one model per object, as the paper), everything inference
needs and nothing it does not: the autoencoder's encoder weights and BatchNorm statistics
(not the decoder), the rotation and centre MLPs, the depth KNN's training features and K, the
AAE codebook, the training camera K_train and the crop size S. cvmljax.serve.predictor builds one
from a run directory or (through cvmljax.serve.export) from a predictor folder, and runs it.

Per object the network is `network(weights, crops_BxSxSx3 uint8, boxes_Bx4 px) -> (mu_BxL,
R_Bx3x3, centre_Bx2 px)`; the centre MLP reads cvmljax.pose.readout's centre features.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from cvmljax.bopkit import bop
from cvmljax.core import geometry
from cvmljax.core.config import ModelConfig
from cvmljax.nn import models
from cvmljax.pose import readout
from cvmljax.pose.heads import MLPHead, mlp_apply

# The attributes of each autoencoder class that its encode() reads (the decoder is left out).
_ENCODE_ATTRS = {"aae": ("convs", "fc_latent")}
_VAE_ENCODE_ATTRS = ("encoder", "fc_mu", "fc_logvar")


class PredictorError(ValueError):
    """Bad input to the predictor (image, box, camera, obj_id) or a bad predictor, in one line."""


@dataclass(frozen=True)
class ModelBox:
    """The model's axis-aligned box from models_info.json (mm), for overlays; None if unknown."""

    diameter: float  # mm
    min_xyz: np.ndarray  # (3,) mm
    size_xyz: np.ndarray  # (3,) mm

    @classmethod
    def from_info(cls, info: bop.ModelInfo) -> ModelBox:
        return cls(float(info.diameter), np.asarray(info.min_xyz, np.float64), np.asarray(info.size_xyz, np.float64))

    @classmethod
    def from_record(cls, record: Mapping) -> ModelBox:
        """The box of a predictor.json entry (`to_record`'s output)."""
        return cls(
            float(record["diameter"]),
            np.asarray(record["min_xyz"], np.float64),
            np.asarray(record["size_xyz"], np.float64),
        )

    def to_record(self) -> dict:
        return {"diameter": self.diameter, "min_xyz": self.min_xyz.tolist(), "size_xyz": self.size_xyz.tolist()}


@dataclass(frozen=True, eq=False)
class ObjectPredictor:
    """Everything needed to estimate the pose of one object from a crop."""

    obj_id: int
    model_config: ModelConfig  # the autoencoder's architecture (image_size = crop side S)
    weights: dict  # {"encoder", "batch_stats", "rotation", "centre"}: nested dicts of arrays
    network: Callable  # jitted network(weights, crops_u8, boxes) -> (mu, R, centre)
    depth: Any  # cvmljax.pose.knn.KnnDepthModel of either depth read-out (readout.predict_depth: t_z mm, K_train)
    codebook: Any  # cvmljax.pose.codebook.Codebook or None
    K_train: np.ndarray  # (3, 3) the camera the KNN depths were learnt with
    heads_config: dict  # the run's heads_config.json (provenance)
    model_box: ModelBox | None = None

    @property
    def image_size(self) -> int:
        """The crop side S in px the encoder takes."""
        return int(self.model_config.image_size)


@dataclass(frozen=True, eq=False)
class Predictor:
    """A frozen predictor: obj_id -> ObjectPredictor; `backend` says how the networks run."""

    objects: Mapping[int, ObjectPredictor]
    backend: str  # "model" (Flax model code) or "exported" (serialized jax.export artifacts)
    source: str  # where it was loaded from

    @property
    def obj_ids(self) -> list[int]:
        return sorted(self.objects)


def _stringify(tree):
    # jax.export serializes dicts with string keys only; nnx lists have int keys.
    if isinstance(tree, Mapping):
        return {str(k): _stringify(v) for k, v in tree.items()}
    return tree


def _unstringify(tree, like):
    if isinstance(like, Mapping):
        return {k: _unstringify(tree[str(k)], v) for k, v in like.items()}
    return tree


def head_to_tree(head) -> dict:
    """A cvmljax.pose.heads.MLPHead as a nested dict of arrays with string keys."""
    return {
        "layers": {str(i): {"kernel": layer["kernel"], "bias": layer["bias"]} for i, layer in enumerate(head.layers)},
        "in_shift": head.in_shift,
        "in_scale": head.in_scale,
    }


def head_from_tree(tree) -> MLPHead:
    layers = tree["layers"]
    return MLPHead(tuple(layers[str(i)] for i in range(len(layers))), tree["in_shift"], tree["in_scale"])


def _encoder_part(model, arch: str):
    """An nnx module holding only what `type(model).encode` reads (no decoder)."""

    class EncoderPart(nnx.Module):
        def __init__(self, attrs):
            for name in attrs:
                setattr(self, name, getattr(model, name))

    return EncoderPart(_ENCODE_ATTRS.get(arch, _VAE_ENCODE_ATTRS))


@functools.cache
def _network_parts(model_cfg: ModelConfig):
    """(graphdef, abstract params, abstract stats, encode fn) of a config's encoder (no init)."""

    def build():
        model = models.build_autoencoder(model_cfg, nnx.Rngs(0))
        return nnx.split(_encoder_part(model, model_cfg.arch), nnx.Param, nnx.BatchStat)

    graphdef, params, stats = nnx.eval_shape(build)
    encode = (models.AAE if model_cfg.arch == "aae" else models.CvmlVAE).encode
    return graphdef, nnx.to_pure_dict(params), nnx.to_pure_dict(stats), encode


def make_network(model_cfg: ModelConfig) -> Callable:
    """The pure network of a config: (weights, crops_BxSxSx3 uint8, boxes_Bx4 px) ->
    (mu_BxL float32, R_Bx3x3 float32 (Gram-Schmidt of the 6D head), centre_Bx2 px float32).

    Crops become float in [0, 1] as in training; BatchNorm uses its running statistics; the
    centre MLP reads [mu, x, y, w, h, s] with s = S / max(w, h) (cvmljax.pose.readout.centre_features).
    """
    graphdef, like_params, like_stats, encode = _network_parts(model_cfg)
    size = model_cfg.image_size

    def network(weights, crops_BxSxSx3, boxes_Bx4):
        part = nnx.merge(
            graphdef, _unstringify(weights["encoder"], like_params), _unstringify(weights["batch_stats"], like_stats)
        )
        mu, _ = encode(part, crops_BxSxSx3.astype(jnp.float32) / 255.0, train=False)
        R = geometry.rot6d_to_matrix(mlp_apply(head_from_tree(weights["rotation"]), mu))
        features = readout.centre_features_jax(mu, boxes_Bx4, size)
        centre = mlp_apply(head_from_tree(weights["centre"]), features)
        return mu, R, centre

    return network


@functools.cache
def jitted_network(model_cfg: ModelConfig) -> Callable:
    """make_network(model_cfg), jitted once per config (objects with one config share it)."""
    return jax.jit(make_network(model_cfg))


def abstract_weights(model_cfg: ModelConfig, rotation_sizes, centre_sizes) -> dict:
    """Shapes (jax.ShapeDtypeStruct on the default device) of a network's weights tree."""
    _, like_params, like_stats, _ = _network_parts(model_cfg)
    sharding = jax.sharding.SingleDeviceSharding(jax.devices()[0])

    def leaf(shape, dtype=jnp.float32):
        return jax.ShapeDtypeStruct(tuple(shape), dtype, sharding=sharding)

    def head(sizes):
        return {
            "layers": {
                str(i): {"kernel": leaf((a, b)), "bias": leaf((b,))}
                for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:]))
            },
            "in_shift": leaf((sizes[0],)),
            "in_scale": leaf((sizes[0],)),
        }

    to_leaf = lambda x: leaf(x.shape, x.dtype)  # noqa: E731
    return {
        "encoder": jax.tree.map(to_leaf, _stringify(like_params)),
        "batch_stats": jax.tree.map(to_leaf, _stringify(like_stats)),
        "rotation": head(rotation_sizes),
        "centre": head(centre_sizes),
    }


def head_sizes(head_tree) -> tuple[int, ...]:
    """The layer sizes (in, hidden..., out) of a head tree."""
    layers = head_tree["layers"]
    kernels = [np.shape(layers[str(i)]["kernel"]) for i in range(len(layers))]
    return tuple([kernels[0][0]] + [k[1] for k in kernels])


def weights_from_model(model, model_cfg: ModelConfig, rotation_head, centre_head) -> dict:
    """The network weights tree of a trained autoencoder (nnx module) and its two MLP heads."""
    _, params, stats = nnx.split(_encoder_part(model, model_cfg.arch), nnx.Param, nnx.BatchStat)
    to_array = lambda x: jnp.asarray(x)  # noqa: E731
    weights = {
        "encoder": _stringify(nnx.to_pure_dict(params)),
        "batch_stats": _stringify(nnx.to_pure_dict(stats)),
        "rotation": head_to_tree(rotation_head),
        "centre": head_to_tree(centre_head),
    }
    weights = jax.tree.map(to_array, weights)
    check_weights(weights, model_cfg, f"object weights ({model_cfg.arch})")
    return weights


def check_weights(weights: dict, model_cfg: ModelConfig, where: str) -> None:
    """Raises PredictorError unless the heads fit the encoder (latent size, centre input)."""
    latent = model_cfg.latent_dim
    rot, cen = head_sizes(weights["rotation"]), head_sizes(weights["centre"])
    if rot[0] != latent or rot[-1] != 6:
        raise PredictorError(f"{where}: rotation head {rot} does not map the latent ({latent}) to 6D")
    if cen[0] != latent + 5 or cen[-1] != 2:
        raise PredictorError(f"{where}: centre head {cen} does not map [mu ({latent}), box, s] to 2")


def check_K(K, name: str = "K") -> np.ndarray:
    """K as float64 (3, 3); a PredictorError unless finite pinhole intrinsics (fx, fy > 0)."""
    try:
        K = np.asarray(K, dtype=np.float64)
    except (TypeError, ValueError):
        raise PredictorError(f"{name}: expected a 3x3 camera matrix of numbers") from None
    if K.shape != (3, 3):
        raise PredictorError(f"{name}: expected a 3x3 camera matrix, got shape {K.shape}")
    if not np.all(np.isfinite(K)):
        raise PredictorError(f"{name}: not finite ({K.tolist()})")
    if not (K[0, 0] > 0 and K[1, 1] > 0) or not np.allclose(K[2], [0.0, 0.0, 1.0]):
        raise PredictorError(
            f"{name}: expected [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0, got {K.tolist()}"
        )
    return K
