"""ELBO and reconstruction loss against hand-computed values."""

from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np
import pytest

from cvmljax.nn.losses import elbo_loss, kl_divergence, reconstruction_sse


def _example():
    # batch of 2 one-pixel RGB images; latent of size 2
    recon = jnp.array([[[[0.5, 0.0, 1.0]]], [[[0.25, 0.25, 0.25]]]])
    target = jnp.array([[[[1.0, 0.0, 0.0]]], [[[0.25, 0.75, 0.0]]]])
    mu = jnp.array([[0.0, 1.0], [2.0, -1.0]])
    logvar = jnp.array([[0.0, math.log(2.0)], [0.0, 0.0]])
    return recon, target, mu, logvar


def test_reconstruction_sse_by_hand():
    recon, target, _, _ = _example()
    # 0.5^2 + 0 + 1^2 + 0 + 0.5^2 + 0.25^2
    assert float(reconstruction_sse(recon, target)) == pytest.approx(0.25 + 1.0 + 0.25 + 0.0625)


def test_kl_by_hand():
    _, _, mu, logvar = _example()
    # per element 1 + logvar - mu^2 - exp(logvar):
    # (1 + 0 - 0 - 1) + (1 + ln2 - 1 - 2) + (1 + 0 - 4 - 1) + (1 + 0 - 1 - 1)
    inner = 0.0 + (math.log(2.0) - 2.0) + (-4.0) + (-1.0)
    assert float(kl_divergence(mu, logvar)) == pytest.approx(-0.5 * inner, rel=1e-6)


@pytest.mark.parametrize("kl_weight", [0.0, 0.1, 1.0])
def test_elbo_is_sse_plus_weighted_kl(kl_weight):
    recon, target, mu, logvar = _example()
    loss, aux = elbo_loss(recon, target, mu, logvar, kl_weight)
    sse = 1.5625
    kl = -0.5 * ((math.log(2.0) - 2.0) - 5.0)
    assert float(aux["recon"]) == pytest.approx(sse)
    assert float(aux["kl"]) == pytest.approx(kl, rel=1e-6)
    assert float(loss) == pytest.approx(sse + kl_weight * kl, rel=1e-6)
    if kl_weight == 0.0:
        assert float(loss) == float(aux["recon"])


def test_kl_is_zero_at_the_prior_and_loss_sums_over_batch():
    mu = jnp.zeros((3, 4))
    logvar = jnp.zeros((3, 4))
    assert float(kl_divergence(mu, logvar)) == 0.0
    rng = np.random.default_rng(0)
    recon = jnp.asarray(rng.random((3, 2, 2, 3)), jnp.float32)
    target = jnp.asarray(rng.random((3, 2, 2, 3)), jnp.float32)
    whole = float(reconstruction_sse(recon, target))
    parts = sum(float(reconstruction_sse(recon[i : i + 1], target[i : i + 1])) for i in range(3))
    assert whole == pytest.approx(parts, rel=1e-6)
