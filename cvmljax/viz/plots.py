"""Training PNGs: loss and lr curves per epoch, reconstruction grids (matplotlib, Agg backend).

Every figure is written under a temporary name in the target folder and renamed, so a reader
(or a kill) never sees a half-written PNG.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # headless: no display, no GUI toolkit

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.ticker import MaxNLocator  # noqa: E402

from cvmljax.core import atomic  # noqa: E402


def save_figure_atomic(fig, path) -> Path:
    """Saves fig as a PNG at path via a temporary file and a rename; closes the figure."""
    try:
        return atomic.write_figure(path, fig)
    finally:
        plt.close(fig)


def training_curves(history: list[dict], path) -> Path:
    """Three panels over epochs: train loss and its recon and KL parts with the validation
    loss (per crop, log scale), and the lr used (log scale). history: metrics.jsonl lines."""
    if not history:
        raise ValueError("training_curves: empty history")
    epochs = np.array([h["epoch"] + 1 for h in history])
    col = {
        k: np.array([h[k] for h in history], np.float64)
        for k in ("train_loss", "train_recon", "train_kl", "val_loss", "lr")
    }
    fig, (ax_loss, ax_kl, ax_lr) = plt.subplots(1, 3, figsize=(13, 3.8))
    ax_loss.plot(epochs, col["train_loss"], label="train loss (ELBO)")
    ax_loss.plot(epochs, col["train_recon"], label="train recon SSE", linestyle="--")
    ax_loss.plot(epochs, col["val_loss"], label="val recon SSE (mu)")
    best = int(np.argmin(col["val_loss"]))
    ax_loss.scatter(
        [epochs[best]],
        [col["val_loss"][best]],
        color="k",
        zorder=3,
        label=f"best val {col['val_loss'][best]:.3g} (epoch {epochs[best]})",
    )
    ax_loss.set(xlabel="epoch", ylabel="per crop", title="losses")
    if np.all(col["train_loss"] > 0) and np.all(col["val_loss"] > 0):
        ax_loss.set_yscale("log")
    ax_loss.legend(fontsize=7)
    ax_kl.plot(epochs, col["train_kl"], color="tab:purple")
    ax_kl.set(xlabel="epoch", ylabel="per crop", title="train KL divergence")
    ax_lr.plot(epochs, col["lr"], color="tab:red", drawstyle="steps-post")
    ax_lr.set(xlabel="epoch", ylabel="learning rate", title="learning rate", yscale="log")
    for ax in (ax_loss, ax_kl, ax_lr):
        ax.grid(alpha=0.3)
        ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    fig.tight_layout()
    return save_figure_atomic(fig, path)


def _as_unit(images) -> np.ndarray:
    images = np.asarray(images)
    if images.dtype == np.uint8:
        return images.astype(np.float32) / 255.0
    return np.clip(images.astype(np.float32), 0.0, 1.0)


def reconstruction_grid(crops_NxSxSx3, targets_NxSxSx3, recon_NxSxSx3, path, *, title: str = "") -> Path:
    """Rows: input crop, target render, reconstruction from mu; one column per sample.
    uint8 arrays are read as 0..255, float arrays as [0, 1]."""
    rows = [
        ("input", _as_unit(crops_NxSxSx3)),
        ("target", _as_unit(targets_NxSxSx3)),
        ("reconstruction", _as_unit(recon_NxSxSx3)),
    ]
    n = len(rows[0][1])
    if n == 0 or any(r.shape != rows[0][1].shape for _, r in rows):
        raise ValueError(
            f"reconstruction_grid: expected equal non-empty NxSxSx3 arrays, got {[r.shape for _, r in rows]}"
        )
    # One image in one axes: matplotlib's per-axes setup made a 3 x 8 grid of subplots cost
    # ~0.8 s, a tenth of a demo autoencoder's time at one grid every 5 epochs.
    S, gap = rows[0][1].shape[1], 2
    mosaic = np.ones((3 * S + 2 * gap, n * S + (n - 1) * gap, 3), np.float32)
    for r, (_, images) in enumerate(rows):
        for c in range(n):
            y, x = r * (S + gap), c * (S + gap)
            mosaic[y : y + S, x : x + S] = images[c]
    fig, ax = plt.subplots(figsize=(1.4 * n + 0.8, 4.6))
    ax.imshow(mosaic, interpolation="nearest")
    ax.set_xticks([])
    ax.set_yticks([(S - 1) / 2 + r * (S + gap) for r in range(3)], [name for name, _ in rows], fontsize=8)
    ax.tick_params(length=0)
    for spine in ax.spines.values():
        spine.set_visible(False)
    if title:
        ax.set_title(title, fontsize=9)
    fig.tight_layout()
    return save_figure_atomic(fig, path)
