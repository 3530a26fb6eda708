"""The paper's latent-space study: t-SNE of a multi-object autoencoder's latents.

One autoencoder trained on several objects (cvml train-ae A B C --out RUN) encodes their test
crops; scikit-learn's t-SNE embeds mu in 2-D; the PNG colours points by object and marks them by
genus (the number of handles of the object's surface: 0 ape/duck, 1 iron, 2 can in the paper).
Genus comes from models/objects_genus.json ({obj_id: {"name", "genus"}}, written by the
synthetic generator) or a user's file of the same form; real datasets have none, and then the
markers follow the object and the figure says that genus is unknown.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from cvmljax.core import atomic
from cvmljax.data import shards
from cvmljax.pose import knn
from cvmljax.training import encode, train

GENUS_FILE = "objects_genus.json"
_MARKERS = ("o", "^", "s", "D", "v", "P", "X", "*", "<", ">")


class TsneError(ValueError):
    """Bad input to the latent study, in one line."""


def read_genus(path) -> dict[int, dict]:
    """{obj_id: {"genus": int, "name": str}} from a genus JSON ({id: {"name", "genus"}} or {id: genus})."""
    path = Path(path)
    try:
        raw = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise TsneError(f"{path}: cannot read a genus file ({err})") from None
    if not isinstance(raw, dict):
        raise TsneError(f'{path}: expected a JSON object {{obj_id: {{"genus": g}}}}')
    out = {}
    for key, value in raw.items():
        entry = value if isinstance(value, dict) else {"genus": value}
        genus = entry.get("genus")
        if not (isinstance(key, str) and key.strip().isdigit()) or not isinstance(genus, int) or genus < 0:
            raise TsneError(f"{path}: entry {key!r}: expected an object id with a genus >= 0, got {value!r}")
        out[int(key)] = {"genus": genus, "name": str(entry.get("name", f"obj {int(key)}"))}
    return out


def embed(mu_NxL, *, seed: int = 0, perplexity: float = 30.0) -> np.ndarray:
    """2-D t-SNE embedding (N, 2) of latents (scikit-learn, PCA init, seeded).

    The perplexity is capped below the number of samples (t-SNE needs perplexity < N).
    """
    from sklearn.manifold import TSNE

    mu = np.asarray(mu_NxL, np.float64)
    if mu.ndim != 2 or len(mu) < 3:
        raise TsneError(f"t-SNE needs at least 3 latents (N, L), got shape {mu.shape}")
    if not np.all(np.isfinite(mu)):
        raise TsneError("t-SNE: non-finite latents")
    perplexity = float(min(perplexity, max(1.0, (len(mu) - 1) / 3.0)))
    return TSNE(n_components=2, perplexity=perplexity, init="pca", random_state=seed).fit_transform(mu)


def neighbour_agreement(x_NxD, labels_N, k: int = 5) -> float:
    """Fraction of each point's k nearest neighbours (Euclidean, itself excluded) sharing its
    label, averaged: 1 = perfectly clustered by the label; chance is about sum(p_label^2)."""
    x = np.asarray(x_NxD, np.float64)
    labels = np.asarray(labels_N)
    k = int(min(k, len(x) - 1))
    if k < 1:
        raise TsneError("neighbour_agreement needs at least 2 points")
    # k + 1 neighbours in bounded memory; drop the point itself (or, among exact duplicates
    # listed before it, the last neighbour) so that each row keeps k others.
    _, idx = knn.nearest_neighbours(x, x, k + 1)
    is_self = idx == np.arange(len(x))[:, None]
    drop = np.where(is_self.any(axis=1), np.argmax(is_self, axis=1), k)
    keep = np.ones_like(idx, bool)
    keep[np.arange(len(x)), drop] = False
    nearest = idx[keep].reshape(len(x), k)
    return float(np.mean(labels[nearest] == labels[:, None]))


def plot(path, embedding_Nx2, obj_ids_N, genus: dict | None, title: str) -> Path:
    """Scatter PNG: colour = object, marker = genus (or object, when genus is unknown)."""
    from cvmljax.viz import plots

    plt = plots.plt
    emb = np.asarray(embedding_Nx2)
    obj_ids = np.asarray(obj_ids_N)
    objects = sorted(set(obj_ids.tolist()))
    known = genus is not None and all(o in genus for o in objects)
    cmap = plt.get_cmap("tab10" if len(objects) <= 10 else "tab20")
    fig, ax = plt.subplots(figsize=(7, 6))
    for i, o in enumerate(objects):
        rows = obj_ids == o
        if known:
            g = genus[o]["genus"]
            marker, label = _MARKERS[g % len(_MARKERS)], f"{genus[o]['name']} ({o}), genus {g}"
        else:
            marker, label = _MARKERS[i % len(_MARKERS)], f"obj {o}"
        ax.scatter(
            emb[rows, 0],
            emb[rows, 1],
            s=14,
            color=cmap(i % cmap.N),
            marker=marker,
            label=label,
            alpha=0.8,
            linewidths=0,
        )
    note = "colour: object, marker: genus" if known else "colour and marker: object (genus unknown)"
    ax.set(title=f"{title}\n{note}", xlabel="t-SNE 1", ylabel="t-SNE 2")
    ax.legend(fontsize=7, markerscale=1.5)
    fig.tight_layout()
    return plots.save_figure_atomic(fig, path)


def latent_study(
    ae_run_dir,
    shard_dirs,
    out_png,
    *,
    which: str = "best",
    genus_file=None,
    perplexity: float = 30.0,
    seed: int = 0,
    max_per_object: int | None = None,
    batch_size: int = 256,
) -> dict:
    """Encode each shard folder with one (multi-object) AE, embed with t-SNE, write the PNG.

    Also writes <out>.npz (embedding, obj_id, mu) and returns a summary dict (counts per object,
    genus source, perplexity used). genus_file: default models/objects_genus.json of the shards'
    source dataset, when it exists. max_per_object: a seeded subsample per object (t-SNE is
    quadratic in N).
    """
    if not shard_dirs:
        raise TsneError("no shard folders given")
    model, cfg = train.load_autoencoder(ae_run_dir, which=which)
    mus, ids, roots = [], [], set()
    rng = np.random.default_rng(seed)
    for folder in shard_dirs:
        data = shards.open_shards(folder)
        if data.image_size != cfg.model.image_size:
            raise TsneError(
                f"{folder}: crops are {data.image_size} px, the autoencoder takes {cfg.model.image_size} px"
            )
        rows = np.arange(len(data))
        if max_per_object is not None and len(rows) > max_per_object:
            rows = np.sort(rng.permutation(len(rows))[:max_per_object])
        mus.append(encode.encode_shards(model, data.crops[rows], batch_size))
        ids.append(data.meta["obj_id"][rows])
        roots.add(data.manifest.get("source_root"))
    mu, obj_ids = np.concatenate(mus), np.concatenate(ids)
    if genus_file is None:
        candidates = [Path(r) / "models" / GENUS_FILE for r in roots if r]
        genus_file = next((p for p in candidates if p.is_file()), None)
    genus = read_genus(genus_file) if genus_file else None
    objects = sorted(set(obj_ids.tolist()))
    known = genus is not None and all(o in genus for o in objects)
    emb = embed(mu, seed=seed, perplexity=perplexity)
    out_png = Path(out_png)
    m = cfg.model
    title = (
        f"t-SNE of {len(mu)} latents, {len(objects)} object(s)\n{m.arch} {m.image_size} px "
        f"width {m.width:g}, {which} checkpoint of {Path(ae_run_dir).resolve().parent.name}/"
        f"{Path(ae_run_dir).name}"
    )
    plot(out_png, emb, obj_ids, genus, title)
    atomic.write_npz(out_png.with_suffix(".npz"), {"embedding": emb, "obj_id": obj_ids, "mu": mu})
    agreement = {"object_latent": neighbour_agreement(mu, obj_ids), "object_tsne": neighbour_agreement(emb, obj_ids)}
    if known:
        g = np.array([genus[o]["genus"] for o in obj_ids.tolist()])
        agreement.update(genus_latent=neighbour_agreement(mu, g), genus_tsne=neighbour_agreement(emb, g))
    return {
        "png": str(out_png),
        "points": int(len(mu)),
        "neighbour_agreement_k5": agreement,
        "per_object": {str(o): int(np.sum(obj_ids == o)) for o in objects},
        "genus_file": None if genus_file is None else str(genus_file),
        "genus_known": known,
        "genus": {str(o): genus[o]["genus"] for o in objects if genus and o in genus},
        "perplexity": float(min(perplexity, max(1.0, (len(mu) - 1) / 3.0))),
    }
