"""Autoencoders: Table 3 parameter counts, shapes at every size, eval determinism, sampling,
the exact fast decoder against the plain one; and the config presets and overrides."""

from __future__ import annotations

import dataclasses
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from flax import nnx

from cvmljax.core.config import AEConfig, ConfigError, ModelConfig, demo, paper, tiny, with_overrides
from cvmljax.nn.models import build_autoencoder, count_params

TABLE_3 = {
    "base": 27_774_211,
    "resnet18": 79_082_243,
    "resnet34": 112_682_499,
    # not in Table 3: derived from AAE's decoder.py/encoder.py at 128 px (see models.AAE)
    "aae": 29_742_211,
}


def _abstract(cfg: ModelConfig):
    return nnx.eval_shape(lambda: build_autoencoder(cfg, nnx.Rngs(0)))


@pytest.mark.parametrize("arch", list(TABLE_3))
def test_parameter_counts_match_table_3(arch):
    assert count_params(_abstract(ModelConfig(arch=arch))) == TABLE_3[arch]


def test_batch_stats_are_not_counted():
    model = _abstract(ModelConfig(arch="base"))
    n_stats = sum(np.prod(x.shape) for x in jax.tree.leaves(nnx.state(model, nnx.BatchStat)))
    assert n_stats > 0
    n_all = sum(np.prod(x.shape) for x in jax.tree.leaves(nnx.state(model)))
    assert count_params(model) == n_all - n_stats


@pytest.mark.parametrize("arch", ["base", "resnet18", "resnet34", "aae"])
@pytest.mark.parametrize("size,width", [(32, 1.0), (64, 0.25), (128, 0.5), (256, 1 / 16)])
def test_output_shapes_at_every_size(arch, size, width):
    cfg = ModelConfig(arch=arch, image_size=size, width=width, latent_dim=16)
    graphdef, state = nnx.split(_abstract(cfg))

    def forward(state, images):
        return nnx.merge(graphdef, state)(images, train=True, noise_key=jax.random.key(0))

    recon, mu, logvar = jax.eval_shape(forward, state, jax.ShapeDtypeStruct((2, size, size, 3), jnp.float32))
    assert recon.shape == (2, size, size, 3) and recon.dtype == jnp.float32
    assert mu.shape == logvar.shape == (2, 16)


def _tiny_model(arch="base", **changes):
    cfg = dataclasses.replace(tiny(arch).model, **changes)
    return build_autoencoder(cfg, nnx.Rngs(0)), cfg


def _images(cfg, batch=4, seed=0):
    return jax.random.uniform(jax.random.key(seed), (batch, cfg.image_size, cfg.image_size, 3))


@nnx.jit(static_argnames=("train",))
def _forward(model, images, key, *, train):
    return model(images, train=train, noise_key=key)


@pytest.mark.parametrize("arch", ["base", "resnet18", "aae"])
def test_eval_mode_is_deterministic_and_uses_mu(arch):
    model, cfg = _tiny_model(arch)
    images = _images(cfg)
    stats_before = jax.tree.map(np.asarray, nnx.state(model, nnx.BatchStat))
    recon1, mu1, logvar1 = _forward(model, images, None, train=False)
    recon2, mu2, _ = _forward(model, images, None, train=False)
    np.testing.assert_array_equal(recon1, recon2)
    np.testing.assert_array_equal(mu1, mu2)
    mu3, logvar3 = nnx.jit(lambda m, x: m.encode(x))(model, images)
    np.testing.assert_allclose(mu3, mu1, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(logvar3, logvar1, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(nnx.jit(lambda m, z: m.decode(z))(model, mu1), recon1, rtol=1e-6, atol=1e-6)
    assert float(recon1.min()) >= 0.0 and float(recon1.max()) <= 1.0
    jax.tree.map(np.testing.assert_array_equal, stats_before, jax.tree.map(np.asarray, nnx.state(model, nnx.BatchStat)))


def test_train_mode_updates_batch_statistics():
    model, cfg = _tiny_model("base")
    before = jax.tree.map(np.asarray, nnx.state(model, nnx.BatchStat))
    _forward(model, _images(cfg), jax.random.key(1), train=True)
    after = jax.tree.map(np.asarray, nnx.state(model, nnx.BatchStat))
    assert not all(np.array_equal(a, b) for a, b in zip(jax.tree.leaves(before), jax.tree.leaves(after)))


def test_reparameterisation_samples_mu_plus_sigma_eps():
    model, cfg = _tiny_model("base")
    images = _images(cfg)
    key = jax.random.key(5)
    recon, mu, logvar = _forward(model, images, key, train=False)
    z = mu + jnp.exp(0.5 * logvar) * jax.random.normal(key, mu.shape)
    np.testing.assert_allclose(nnx.jit(lambda m, z: m.decode(z))(model, z), recon, rtol=1e-5, atol=1e-6)
    other, _, _ = _forward(model, images, jax.random.key(6), train=False)
    assert not np.allclose(other, recon)


def test_aae_is_a_plain_autoencoder():
    model, cfg = _tiny_model("aae")
    assert not model.variational and build_autoencoder(tiny().model, nnx.Rngs(0)).variational
    images = _images(cfg)
    a, _, logvar = _forward(model, images, jax.random.key(1), train=True)
    b, _, _ = _forward(model, images, None, train=True)
    np.testing.assert_array_equal(a, b)
    assert not np.any(np.asarray(logvar))


def _loss_and_grads(model, images, key):
    graphdef, params, rest = nnx.split(model, nnx.Param, ...)

    def loss(params, images):
        # copy=True: under jax.grad, BatchNorm may only mutate Variables made at this trace level
        model = nnx.merge(graphdef, params, rest, copy=True)
        recon, mu, logvar = model(images, train=True, noise_key=key)
        return jnp.sum((recon - images) ** 2) + jnp.sum(mu**2 + logvar**2)

    return jax.jit(jax.value_and_grad(loss, argnums=(0, 1)))(params, images)


@pytest.mark.parametrize("arch", ["base", "aae"])  # the CVML nets share one Decoder class
def test_fast_decoder_equals_plain_in_outputs_and_gradients(arch):
    fast, cfg = _tiny_model(arch, fast_decoder=True)
    plain, _ = _tiny_model(arch, fast_decoder=False)

    # identical parameter trees: checkpoints load either way
    def shapes(m):
        return jax.tree.map(lambda x: x.shape, nnx.state(m, nnx.Param))

    assert shapes(fast) == shapes(plain)
    images = _images(cfg)
    key = jax.random.key(2)
    out_fast = _forward(fast, images, key, train=False)
    out_plain = _forward(plain, images, key, train=False)
    for a, b in zip(out_fast, out_plain):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-6)
    (lf, gf), (lp, gp) = _loss_and_grads(fast, images, key), _loss_and_grads(plain, images, key)
    np.testing.assert_allclose(lf, lp, rtol=1e-5)

    # relative to the whole gradient: biases just before a BatchNorm have a true gradient of
    # zero, so their float32 values are rounding noise on both sides
    def flat(g):
        return np.concatenate([np.ravel(np.asarray(x)) for x in jax.tree.leaves(g)])

    assert np.linalg.norm(flat(gf) - flat(gp)) <= 1e-5 * np.linalg.norm(flat(gp))
    for a, b in zip(jax.tree.leaves(gf), jax.tree.leaves(gp)):
        assert a.shape == b.shape


def test_fast_decoder_is_exact_in_float64():
    script = textwrap.dedent("""
        import jax, jax.numpy as jnp, numpy as np
        from flax import nnx
        from cvmljax.nn.models import UpConv
        rng = np.random.default_rng(0)
        x = jnp.asarray(rng.normal(size=(2, 5, 6, 3)))
        results = []
        for fast in (True, False):
            up = UpConv(3, 4, fast=fast, dtype=jnp.float64, rngs=nnx.Rngs(0))
            # float64 parameters (param_dtype is float32): replace the Variables outright
            up.conv.kernel = nnx.Param(jnp.asarray(rng.normal(size=(5, 5, 3, 4))) if fast else results[0][3])
            up.conv.bias = nnx.Param(jnp.asarray(rng.normal(size=(4,))) if fast else results[0][4])
            graphdef, state = nnx.split(up)
            loss = lambda state, x: jnp.sum(jnp.sin(nnx.merge(graphdef, state, copy=True)(x)))
            y = nnx.merge(graphdef, state)(x)
            assert y.dtype == jnp.float64 and y.shape == (2, 10, 12, 4), (y.dtype, y.shape)
            g_state, g_x = jax.grad(loss, argnums=(0, 1))(state, x)
            results.append([np.asarray(y), [np.asarray(g) for g in jax.tree.leaves(g_state)],
                            np.asarray(g_x), up.conv.kernel[...], up.conv.bias[...]])
        (y1, gs1, gx1, _, _), (y2, gs2, gx2, _, _) = results
        diffs = [np.abs(y1 - y2).max(), np.abs(gx1 - gx2).max()]
        diffs += [np.abs(a - b).max() for a, b in zip(gs1, gs2)]
        print(max(float(d) for d in diffs))
    """)
    env = {"JAX_ENABLE_X64": "1", "JAX_PLATFORMS": "cpu", "PATH": "/usr/bin:/bin"}
    done = subprocess.run(
        [sys.executable, "-c", script],
        capture_output=True,
        text=True,
        env=env,
        cwd=str(__import__("pathlib").Path(__file__).resolve().parents[1]),
        timeout=300,
    )
    assert done.returncode == 0, done.stderr[-2000:]
    assert float(done.stdout.strip().splitlines()[-1]) < 1e-12


def test_bfloat16_compute_keeps_float32_params_and_outputs():
    model, cfg = _tiny_model("resnet18", dtype="bfloat16")
    assert all(x.dtype == jnp.float32 for x in jax.tree.leaves(nnx.state(model, nnx.Param)))
    ref, _ = _tiny_model("resnet18")
    images = _images(cfg)
    recon, mu, logvar = _forward(model, images, None, train=False)
    assert recon.dtype == mu.dtype == logvar.dtype == jnp.float32
    want = _forward(ref, images, None, train=False)[0]
    assert float(jnp.abs(recon - want).max()) < 0.05


def test_width_multiplier_rounds_like_the_torch_reference():
    # ch(c) = max(1, round(c * width)): at width 1/16 the encoder is 8-16-16-32-32 channels
    model = _abstract(ModelConfig(arch="base", width=1 / 16, image_size=32, latent_dim=8))
    kernels = [c.kernel.shape for c in model.encoder.convs]
    assert [k[-1] for k in kernels] == [8, 16, 16, 32, 32]
    assert model.fc_mu.kernel.shape == (32, 8)
    tiny_width = _abstract(ModelConfig(arch="base", width=1e-3, image_size=32))
    assert [c.kernel.shape[-1] for c in tiny_width.encoder.convs] == [1] * 5


def test_presets_are_frozen_and_valid():
    for preset in (paper, demo, tiny):
        cfg = preset()
        assert isinstance(cfg, AEConfig)
        with pytest.raises(dataclasses.FrozenInstanceError):
            cfg.model.width = 2.0  # type: ignore[misc]
    assert paper().model == ModelConfig() and paper().train.batch_size == 128
    assert paper("resnet18").model.arch == "resnet18"


def test_overrides_convert_types():
    cfg = with_overrides(
        paper(),
        "train.batch_size=32",
        "train.learning_rate=3e-4",
        "model.fast_decoder=false",
        "model.arch=aae",
        "train.augment=1",
    )
    assert cfg.train.batch_size == 32 and isinstance(cfg.train.batch_size, int)
    assert cfg.train.learning_rate == 3e-4 and cfg.model.fast_decoder is False
    assert cfg.model.arch == "aae" and cfg.train.augment is True
    assert cfg.train.kl_weight == 0.1  # untouched fields keep their values


@pytest.mark.parametrize(
    "override,message",
    [
        ("train.batchsize=3", "unknown field train.batchsize"),
        ("optim.lr=3", "unknown section 'optim'"),
        ("train.batch_size", "SECTION.FIELD=VALUE"),
        ("train.batch_size=many", "train.batch_size: expected int"),
        ("model.fast_decoder=maybe", "model.fast_decoder: expected a boolean"),
        ("model.arch=vgg", "model.arch: expected one of"),
        ("model.image_size=100", "model.image_size: expected a multiple of 32"),
    ],
)
def test_bad_overrides_raise_one_clear_error(override, message):
    with pytest.raises(ConfigError, match=message.replace("(", r"\(")):
        with_overrides(paper(), override)
    assert issubclass(ConfigError, ValueError)
