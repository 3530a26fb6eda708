"""Predictor I/O: a Predictor from a pose run directory (`from_run`), written as a self-contained
predictor folder (`write_predictor`, `export_predictor`), loaded back (`load_exported`), bad ones refused.

Layout of OUT_DIR (format "cvmljax-predictor", FORMAT_VERSION):
    predictor.json                 format name and version, per-object configs (ModelConfig,
                                   heads config, K_train, crop size, KNN k, head sizes, model
                                   box), software versions, and every other file's size + sha256
    params/                        one orbax checkpoint: {"obj_%06d": {"encoder", "batch_stats",
                                   "rotation", "centre"}} (encoder weights and BatchNorm
                                   statistics only, no decoder; MLP heads)
    obj_%06d/knn.npz               the depth KNN (cvmljax.pose.knn.KnnDepthModel.save)
    obj_%06d/codebook.npz          the AAE codebook (cvmljax.pose.codebook.save_codebook)
    obj_%06d/network.jax_export    jax.export serialization of the object's network (crops,
                                   boxes, weights) -> (mu, R, centre), batch dimension symbolic,
                                   lowered for CPU and CUDA: runs without cvmljax.nn.models

The folder is written under a temporary name beside OUT_DIR and renamed when complete. Loading
needs neither the training data nor pickle (npz with allow_pickle=False, orbax, flatbuffers),
and refuses another format or version, a missing file, or a file whose size or digest differs
from predictor.json's record (truncated, modified), each with a one-line message.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from cvmljax.bopkit import bop
from cvmljax.core import stages
from cvmljax.core.config import ModelConfig
from cvmljax.pose import codebook, knn, readout
from cvmljax.run import pipeline, run_layout
from cvmljax.serve import network
from cvmljax.serve.network import ModelBox, ObjectPredictor, Predictor, PredictorError
from cvmljax.training import train

FORMAT_NAME = "cvmljax-predictor"
FORMAT_VERSION = 1
PREDICTOR_JSON = "predictor.json"
PARAMS_DIR = "params"
NETWORK_FILE = "network.jax_export"
KNN_FILE = "knn.npz"
CODEBOOK_FILE = "codebook.npz"
# Platforms every network artifact is lowered for (lowering needs no such device present).
EXPORT_PLATFORMS = ("cpu", "cuda")


class PredictorFormatError(PredictorError):
    """A predictor folder that cannot be loaded (other format or version, missing or broken file)."""


def _obj_key(obj_id: int) -> str:
    return f"obj_{int(obj_id):06d}"


def serialize_network(model_cfg: ModelConfig, weights: dict, platforms=EXPORT_PLATFORMS) -> bytes:
    """jax.export serialization of make_network(model_cfg) with a symbolic batch size "b".

    Arguments of the artifact: (weights tree as in predictor.json's params, crops (b, S, S, 3)
    uint8, boxes (b, 4) float32 px); results (mu (b, L), R (b, 3, 3), centre (b, 2) px).
    """
    try:
        import flatbuffers  # noqa: F401  (jax.export's serializer needs it)
    except ImportError:
        raise PredictorFormatError(
            "exporting the network needs the 'flatbuffers' package (pip install flatbuffers)"
        ) from None
    (b,) = jax.export.symbolic_shape("b")
    S = model_cfg.image_size
    abstract = jax.tree.map(lambda x: jax.ShapeDtypeStruct(np.shape(x), jnp.asarray(x).dtype), weights)
    exported = jax.export.export(jax.jit(network.make_network(model_cfg)), platforms=tuple(platforms))(
        abstract, jax.ShapeDtypeStruct((b, S, S, 3), jnp.uint8), jax.ShapeDtypeStruct((b, 4), jnp.float32)
    )
    return bytes(exported.serialize())


def _object_record(obj: ObjectPredictor) -> dict:
    box = obj.model_box
    return {
        "obj_id": obj.obj_id,
        "model_config": dataclasses.asdict(obj.model_config),
        "image_size": obj.image_size,
        "latent_dim": obj.model_config.latent_dim,
        "K_train": np.asarray(obj.K_train, np.float64).tolist(),
        "knn_k": int(obj.depth.k),
        "knn_readout": obj.depth.readout,
        "knn_train_points": int(len(obj.depth.targets)),
        "rotation_sizes": list(network.head_sizes(obj.weights["rotation"])),
        "centre_sizes": list(network.head_sizes(obj.weights["centre"])),
        "has_codebook": obj.codebook is not None,
        "heads_config": obj.heads_config,
        "model_box": None if box is None else box.to_record(),
        "files": {
            "knn": f"{_obj_key(obj.obj_id)}/{KNN_FILE}",
            "codebook": f"{_obj_key(obj.obj_id)}/{CODEBOOK_FILE}" if obj.codebook is not None else None,
            "network": f"{_obj_key(obj.obj_id)}/{NETWORK_FILE}",
        },
    }


def write_predictor(predictor: Predictor, out_dir, *, overwrite: bool = False, source: str | None = None) -> Path:
    """Write a Predictor as a predictor folder (module docstring), atomically; returns out_dir."""
    from orbax.checkpoint import v1 as ocp

    out_dir = Path(out_dir).resolve()
    if out_dir.exists() and not overwrite:
        raise FileExistsError(f"{out_dir}: already exists (pass --overwrite to replace it)")
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = out_dir.with_name(f".{out_dir.name}.tmp-{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    try:
        objects = {}
        for obj_id in predictor.obj_ids:
            obj = predictor.objects[obj_id]
            folder = tmp / _obj_key(obj_id)
            folder.mkdir()
            obj.depth.save(folder / KNN_FILE)
            if obj.codebook is not None:
                codebook.save_codebook(folder / CODEBOOK_FILE, obj.codebook)
            (folder / NETWORK_FILE).write_bytes(serialize_network(obj.model_config, obj.weights))
            objects[str(obj_id)] = _object_record(obj)
        ocp.save((tmp / PARAMS_DIR).absolute(), {_obj_key(o): predictor.objects[o].weights for o in predictor.obj_ids})
        record = {
            "format": FORMAT_NAME,
            "format_version": FORMAT_VERSION,
            "created": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            "source": source or predictor.source,
            "software": stages.software_versions(),
            "params": PARAMS_DIR,
            "objects": objects,
            "files": stages.file_records(tmp),
        }
        (tmp / PREDICTOR_JSON).write_text(json.dumps(record, indent=1, sort_keys=True) + "\n")
        if out_dir.exists():
            old = out_dir.with_name(f".{out_dir.name}.old-{os.getpid()}")
            os.replace(out_dir, old)
            os.replace(tmp, out_dir)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, out_dir)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out_dir


def from_run(run_dir, which: str = "best") -> Predictor:
    """The predictor of a pose run directory (RUN_DIR/obj_%06d/{ae,heads}), in memory.

    which: the autoencoder checkpoint ("best" or "latest"). Models come from
    cvmljax.training.train.load_autoencoder, heads from cvmljax.run.pipeline.load_heads.
    """
    run_dir = Path(run_dir)
    obj_ids = run_layout.run_objects(run_dir)
    if not obj_ids:
        raise PredictorError(f"{run_dir}: no objects (no run.json objects and no obj_%06d folders)")
    objects = {}
    for obj_id in obj_ids:
        model, cfg = train.load_autoencoder(run_layout.ae_dir(run_dir, obj_id), which=which)
        fitted = pipeline.load_heads(run_dir, obj_id)
        size = fitted.config.get("image_size", cfg.model.image_size)
        if int(size) != cfg.model.image_size:
            raise PredictorError(
                f"{run_layout.heads_dir(run_dir, obj_id)}: heads trained on {size} px crops, "
                f"the autoencoder takes {cfg.model.image_size} px"
            )
        objects[int(obj_id)] = ObjectPredictor(
            obj_id=int(obj_id),
            model_config=cfg.model,
            weights=network.weights_from_model(model, cfg.model, fitted.rotation, fitted.centre),
            network=network.jitted_network(cfg.model),
            depth=fitted.depth,
            codebook=fitted.codebook,
            K_train=network.check_K(fitted.K_train, f"{run_layout.heads_dir(run_dir, obj_id)} K_train"),
            heads_config=dict(fitted.config),
            model_box=_run_model_box(run_dir, obj_id),
        )
    return Predictor(objects=objects, backend="model", source=str(run_dir))


def _run_model_box(run_dir, obj_id: int) -> ModelBox | None:
    """The object's box from the run's dataset models_info.json, where the run names one."""
    root = run_layout.read_run(run_dir).get("dataset_root")
    path = Path(root) / "models" / "models_info.json" if root else None
    if path is None or not path.is_file():
        return None
    info = bop.load_models_info(path).get(int(obj_id))
    if info is None:
        return None
    return ModelBox.from_info(info)


def is_run_dir(path) -> bool:
    path = Path(path)
    return (path / "run.json").is_file() or any(p.is_dir() for p in path.glob("obj_*/heads"))


def export_predictor(run_dir, out_dir, *, which: str = "best", models_info=None, overwrite: bool = False) -> Path:
    """`cvml export`: the predictor of a pose run directory -> a predictor folder.

    which: the autoencoder checkpoint ("best" or "latest"); models_info: a models_info.json
    whose boxes go into the folder for overlays (default: the run's dataset, where known).
    """
    predictor = from_run(run_dir, which=which)
    if models_info is not None:
        infos = bop.load_models_info(models_info)
        predictor = dataclasses.replace(
            predictor,
            objects={
                o: dataclasses.replace(obj, model_box=ModelBox.from_info(infos[o])) if o in infos else obj
                for o, obj in predictor.objects.items()
            },
        )
    return write_predictor(predictor, out_dir, overwrite=overwrite, source=str(Path(run_dir).resolve()))


# -------------------------------------------------------------------------------- loading


def read_record(folder) -> dict:
    """predictor.json of a folder, its format and version checked, and every listed file
    present with its recorded size and sha256."""
    folder = Path(folder)
    path = folder / PREDICTOR_JSON
    if not path.is_file():
        raise PredictorFormatError(f"{path}: missing (not a predictor folder; write one with cvml export)")
    try:
        record = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise PredictorFormatError(f"{path}: not valid JSON ({err}); truncated?") from None
    if not isinstance(record, dict) or record.get("format") != FORMAT_NAME:
        raise PredictorFormatError(
            f"{path}: format {record.get('format') if isinstance(record, dict) else None!r}, expected {FORMAT_NAME!r}"
        )
    version = record.get("format_version")
    if version != FORMAT_VERSION:
        raise PredictorFormatError(
            f"{path}: format_version {version!r}, this cvmljax reads version "
            f"{FORMAT_VERSION}; re-export the predictor with this version"
        )
    for key in ("objects", "files", "params"):
        if key not in record:
            raise PredictorFormatError(f"{path}: no {key!r} entry")
    for rel, want in record["files"].items():
        file = folder / rel
        if not file.is_file():
            raise PredictorFormatError(f"{file}: missing from the predictor folder (listed in {PREDICTOR_JSON})")
        size = file.stat().st_size
        if size != want["bytes"]:
            raise PredictorFormatError(
                f"{file}: {size} bytes, {PREDICTOR_JSON} records {want['bytes']} (truncated or modified)"
            )
        if stages.sha256_file(file) != want["sha256"]:
            raise PredictorFormatError(f"{file}: contents differ from the sha256 in {PREDICTOR_JSON} (corrupted)")
    return record


def _load_network(file: Path):
    try:
        return jax.export.deserialize(bytearray(file.read_bytes()))
    except ImportError:
        raise PredictorFormatError(
            f"{file}: loading needs the 'flatbuffers' package (pip install flatbuffers)"
        ) from None
    except Exception as err:  # flatbuffers / version errors come in many types
        raise PredictorFormatError(
            f"{file}: not a loadable jax.export artifact ({type(err).__name__}: {err})"
        ) from None


def _abstract_from_exported(exported) -> dict:
    sharding = jax.sharding.SingleDeviceSharding(jax.devices()[0])
    (args, _kwargs) = jax.tree.unflatten(exported.in_tree, list(exported.in_avals))
    return jax.tree.map(lambda a: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=sharding), args[0])


def load_exported(folder, backend: str = "model") -> Predictor:
    """The Predictor of a predictor folder. backend "model": networks from cvmljax.nn.models and
    the orbax weights; "exported": the serialized jax.export artifacts (no model code)."""
    from orbax.checkpoint import v1 as ocp

    folder = Path(folder).resolve()
    record = read_record(folder)
    where = folder / PREDICTOR_JSON
    entries, abstract, networks = {}, {}, {}
    for key, entry in record["objects"].items():
        try:
            obj_id = int(entry["obj_id"])
            model_cfg = ModelConfig(**entry["model_config"])
            rot_sizes, cen_sizes = tuple(entry["rotation_sizes"]), tuple(entry["centre_sizes"])
            files = entry["files"]
        except (KeyError, TypeError, ValueError) as err:
            raise PredictorFormatError(f"{where}: object {key}: bad entry ({err})") from None
        if str(obj_id) != key or model_cfg.image_size != entry.get("image_size"):
            raise PredictorFormatError(f"{where}: object {key}: inconsistent obj_id / image_size")
        if backend == "exported":
            exported = _load_network(folder / files["network"])
            networks[obj_id] = jax.jit(exported.call)
            abstract[_obj_key(obj_id)] = _abstract_from_exported(exported)
        else:
            networks[obj_id] = network.jitted_network(model_cfg)
            abstract[_obj_key(obj_id)] = network.abstract_weights(model_cfg, rot_sizes, cen_sizes)
        entries[obj_id] = (model_cfg, entry)
    try:
        weights = ocp.load((folder / record["params"]).absolute(), abstract)
    except Exception as err:  # orbax / tensorstore raise many types for a damaged checkpoint
        raise PredictorFormatError(
            f"{folder / record['params']}: cannot load the weights "
            f"({type(err).__name__}: {str(err).splitlines()[0][:300]})"
        ) from None

    objects = {}
    for obj_id, (model_cfg, entry) in entries.items():
        w = weights[_obj_key(obj_id)]
        network.check_weights(w, model_cfg, f"{where} object {obj_id}")
        depth = knn.KnnDepthModel.load(folder / entry["files"]["knn"])
        kind = entry.get("knn_readout", "reference")  # predictors exported before size_ratio existed
        expected = (entry["knn_k"], readout.depth_feature_count(kind, model_cfg.latent_dim), kind)
        if (depth.k, depth.features.shape[1], depth.readout) != expected:
            raise PredictorFormatError(
                f"{folder / entry['files']['knn']}: k {depth.k} / {depth.features.shape[1]} "
                f"features / read-out {depth.readout!r}, {PREDICTOR_JSON} expects k {expected[0]} / "
                f"{expected[1]} / {expected[2]!r}"
            )
        book = None
        if entry["files"].get("codebook"):
            book = codebook.load_codebook(folder / entry["files"]["codebook"])
        box = entry.get("model_box")
        objects[obj_id] = ObjectPredictor(
            obj_id=obj_id,
            model_config=model_cfg,
            weights=w,
            network=networks[obj_id],
            depth=depth,
            codebook=book,
            K_train=network.check_K(entry["K_train"], f"{where} object {obj_id} K_train"),
            heads_config=entry.get("heads_config") or {},
            model_box=None if box is None else ModelBox.from_record(box),
        )
    return Predictor(objects=objects, backend=backend, source=str(folder))
