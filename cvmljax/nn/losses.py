"""The autoencoder's losses, summed over the batch as the reference does (docs/method.md, Training and augmentation)."""

from __future__ import annotations

import jax
import jax.numpy as jnp


def reconstruction_sse(recon_BxSxSx3: jax.Array, target_BxSxSx3: jax.Array) -> jax.Array:
    """Sum over batch and pixels of (target - recon)^2, in float32 (the validation loss)."""
    diff = target_BxSxSx3.astype(jnp.float32) - recon_BxSxSx3.astype(jnp.float32)
    return jnp.sum(diff * diff)


def kl_divergence(mu_BxL: jax.Array, logvar_BxL: jax.Array) -> jax.Array:
    """KL(N(mu, exp(logvar)) || N(0, 1)) summed over batch and latent dims."""
    mu = mu_BxL.astype(jnp.float32)
    logvar = logvar_BxL.astype(jnp.float32)
    return -0.5 * jnp.sum(1.0 + logvar - mu * mu - jnp.exp(logvar))


def elbo_loss(
    recon_BxSxSx3: jax.Array, target_BxSxSx3: jax.Array, mu_BxL: jax.Array, logvar_BxL: jax.Array, kl_weight: float
) -> tuple[jax.Array, dict[str, jax.Array]]:
    """The reference's per-batch loss: SSE + kl_weight * KL, and its two terms.

    Returns (loss, {"recon": SSE, "kl": KL}); the KL is reported even where kl_weight is 0.
    """
    recon = reconstruction_sse(recon_BxSxSx3, target_BxSxSx3)
    kl = kl_divergence(mu_BxL, logvar_BxL)
    return recon + kl_weight * kl, {"recon": recon, "kl": kl}
