"""The autoencoders of CVML-Pose in Flax NNX, NHWC (docs/method.md, Architectures).

CVML-base, CVML-18 ("resnet18"), CVML-34 ("resnet34") are variational: the encoder gives
(mu, logvar) of the latent, the shared decoder maps a latent back to an image in [0, 1].
"aae" is the Augmented Autoencoder's plain autoencoder (the ablation row of Table 5).

Image sizes: every net keeps its number of stride-2 stages (5 for the CVML nets, 4 for AAE), so
the bottleneck side is image_size / 32 (image_size / 16 for AAE) and only the flatten size
(c_last * side^2) changes with the input size, as in the reference's `size // 32`; the decoder
starts from that side and doubles it 5 (AAE: 4) times, so it reproduces the input size exactly.

Channel widths scale with ModelConfig.width: c -> max(1, round(c * width)), as in
../shared/bench/torch_reference.py; the latent size stays latent_dim.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import nnx

from cvmljax.core.config import ModelConfig
from cvmljax.nn.conv import conv2d, depth_to_space

ENCODER_WIDTHS = (128, 256, 256, 512, 512)  # CVML encoders, one per stride-2 stage
DECODER_WIDTHS = (512, 256, 256, 128)  # CVML decoder convs before the last (-> 3 channels)
RESNET_BLOCKS = {"resnet18": (2, 2, 2, 2, 2), "resnet34": (3, 4, 6, 3, 2)}
AAE_WIDTHS = (128, 256, 512, 512)  # AAE's training template, encoder order
BN_MOMENTUM = 0.9  # Flax convention; PyTorch's 0.1
BN_EPSILON = 1e-5

# Nearest upsample x2 then a 5x5 conv (pad 2): output row 2i + a reads low-res row
# i + floor((a + u) / 2) for tap u in -2..2, i.e. offsets -1, 0, 1. _PHASE_TAPS[a, o, k] is 1
# where tap k = u + 2 of phase a lands on offset o - 1 (docs/method.md, Architectures).
_PHASE_TAPS = np.zeros((2, 3, 5), np.float32)
for _a in range(2):
    for _k in range(5):
        _PHASE_TAPS[_a, (_a + _k - 2) // 2 + 1, _k] = 1.0


def channels(c: int, width: float) -> int:
    """The width-scaled channel count of a layer of nominal width c."""
    return max(1, int(round(c * width)))


def _dtype(cfg: ModelConfig):
    return {"float32": jnp.float32, "bfloat16": jnp.bfloat16}[cfg.dtype]


class Conv(nnx.Conv):
    """nnx.Conv (same parameters, initialisation and checkpoints) computed by cvmljax.nn.conv.conv2d.

    Only square kernels with equal strides and symmetric explicit padding, as built by _conv.
    """

    def __call__(self, x_BxHxWxC: jax.Array) -> jax.Array:
        y = conv2d(
            x_BxHxWxC.astype(self.dtype), self.kernel[...].astype(self.dtype), self.strides[0], self.padding[0][0]
        )
        return y + self.bias[...].astype(self.dtype)[None, None, None, :]


def _conv(cin, cout, kernel, stride, dtype, rngs):
    pad = kernel // 2  # explicit: "SAME" pads stride-2 layers (1, 2) and shifts the maps
    return Conv(cin, cout, (kernel, kernel), (stride, stride), padding=((pad, pad), (pad, pad)), dtype=dtype, rngs=rngs)


def _bn(num_features, dtype, rngs):
    return nnx.BatchNorm(num_features, momentum=BN_MOMENTUM, epsilon=BN_EPSILON, dtype=dtype, rngs=rngs)


def upsample_nearest_2x(x_BxHxWxC: jax.Array) -> jax.Array:
    """Nearest-neighbour upsampling by 2 in both spatial axes."""
    b, h, w, c = x_BxHxWxC.shape
    x = jnp.broadcast_to(x_BxHxWxC[:, :, None, :, None, :], (b, h, 2, w, 2, c))
    return x.reshape(b, 2 * h, 2 * w, c)


def phase_kernels(kernel_5x5xIxO: jax.Array) -> jax.Array:
    """The 3x3 kernel with 4*O outputs equivalent to nearest-upsample x2 + the 5x5 kernel.

    Output channel (2a + b) * O + o is phase (a, b) (output pixel (2i + a, 2j + b)) of channel o.
    """
    taps = jnp.asarray(_PHASE_TAPS, kernel_5x5xIxO.dtype)
    k = jnp.einsum("aiu,bjv,uvco->ijcabo", taps, taps, kernel_5x5xIxO, precision=jax.lax.Precision.HIGHEST)
    cin, cout = kernel_5x5xIxO.shape[2:]
    return k.reshape(3, 3, cin, 4 * cout)


class UpConv(nnx.Module):
    """Nearest upsample x2 -> Conv 5x5 stride 1 pad 2, with bias.

    fast=True computes the same function as a 3x3 conv on the low-resolution map with 4x the
    outputs followed by depth-to-space (36 instead of 100 multiply-adds per low-res pixel and
    channel pair). The parameters are the 5x5 conv's either way, so checkpoints are identical.
    """

    def __init__(self, cin: int, cout: int, *, fast: bool, dtype, rngs: nnx.Rngs):
        self.conv = _conv(cin, cout, 5, 1, dtype, rngs)
        self.fast = fast
        self.dtype = dtype

    def __call__(self, x_BxHxWxC: jax.Array) -> jax.Array:
        if not self.fast:
            return self.conv(upsample_nearest_2x(x_BxHxWxC))
        kernel = self.conv.kernel[...]
        # sum the taps in the wider of param and compute dtype, then round once
        kernel = phase_kernels(kernel.astype(jnp.promote_types(kernel.dtype, self.dtype)))
        kernel = kernel.astype(self.dtype)
        bias = jnp.tile(self.conv.bias[...], 4).astype(self.dtype)[None, None, None, :]
        y = conv2d(x_BxHxWxC.astype(self.dtype), kernel, 1, 1) + bias
        return depth_to_space(y, 2)


class BaseEncoder(nnx.Module):
    """CVML-base: 5 x [Conv 5x5 stride 2 -> ELU -> BatchNorm]."""

    def __init__(self, width: float, dtype, rngs: nnx.Rngs):
        widths = [channels(c, width) for c in ENCODER_WIDTHS]
        cins = [3] + widths[:-1]
        self.convs = nnx.List([_conv(ci, co, 5, 2, dtype, rngs) for ci, co in zip(cins, widths)])
        self.norms = nnx.List([_bn(co, dtype, rngs) for co in widths])
        self.out_channels = widths[-1]

    def __call__(self, x, *, train: bool):
        for conv, norm in zip(self.convs, self.norms):
            x = norm(jax.nn.elu(conv(x)), use_running_average=not train)
        return x


class ResidualBlock(nnx.Module):
    """Conv 5x5 (stride s) -> BN -> ELU -> Conv 5x5 -> BN, + shortcut, ELU.

    The shortcut is the identity, or a bare 1x1 conv (with bias, no BN) of the same stride where
    the stride or the width changes.
    """

    def __init__(self, cin: int, cout: int, stride: int, dtype, rngs: nnx.Rngs):
        self.conv1 = _conv(cin, cout, 5, stride, dtype, rngs)
        self.bn1 = _bn(cout, dtype, rngs)
        self.conv2 = _conv(cout, cout, 5, 1, dtype, rngs)
        self.bn2 = _bn(cout, dtype, rngs)
        self.shortcut = _conv(cin, cout, 1, stride, dtype, rngs) if stride != 1 or cin != cout else None

    def __call__(self, x, *, train: bool):
        y = jax.nn.elu(self.bn1(self.conv1(x), use_running_average=not train))
        y = self.bn2(self.conv2(y), use_running_average=not train)
        return jax.nn.elu(y + (x if self.shortcut is None else self.shortcut(x)))


class ResNetEncoder(nnx.Module):
    """CVML-18/34: stem Conv 7x7 stride 2 -> BN -> ELU (no max-pool), then 5 residual stages."""

    def __init__(self, blocks: tuple[int, ...], width: float, dtype, rngs: nnx.Rngs):
        widths = [channels(c, width) for c in ENCODER_WIDTHS]
        self.stem = _conv(3, widths[0], 7, 2, dtype, rngs)
        self.stem_bn = _bn(widths[0], dtype, rngs)
        layers, cin = [], widths[0]
        for stage, (cout, n) in enumerate(zip(widths, blocks)):
            for i in range(n):
                layers.append(ResidualBlock(cin, cout, 2 if (i == 0 and stage > 0) else 1, dtype, rngs))
                cin = cout
        self.blocks = nnx.List(layers)
        self.out_channels = widths[-1]

    def __call__(self, x, *, train: bool):
        x = jax.nn.elu(self.stem_bn(self.stem(x), use_running_average=not train))
        for block in self.blocks:
            x = block(x, train=train)
        return x


class Decoder(nnx.Module):
    """Dense -> act -> reshape -> 5 x [upsample x2 -> Conv 5x5 -> act], sigmoid at the end.

    act is ELU then BatchNorm for CVML-base, BatchNorm then ELU for CVML-18/34.
    """

    def __init__(
        self,
        latent_dim: int,
        side: int,
        c_first: int,
        width: float,
        *,
        bn_first: bool,
        fast: bool,
        dtype,
        rngs: nnx.Rngs,
    ):
        self.side, self.c_first, self.bn_first = side, c_first, bn_first
        flat = c_first * side * side
        self.dense = nnx.Linear(latent_dim, flat, dtype=dtype, rngs=rngs)
        self.dense_bn = _bn(flat, dtype, rngs)
        chans = [c_first] + [channels(c, width) for c in DECODER_WIDTHS] + [3]
        self.convs = nnx.List([UpConv(chans[i], chans[i + 1], fast=fast, dtype=dtype, rngs=rngs) for i in range(5)])
        self.norms = nnx.List([_bn(c, dtype, rngs) for c in chans[1:-1]])

    def _act(self, x, norm, train):
        if self.bn_first:
            return jax.nn.elu(norm(x, use_running_average=not train))
        return norm(jax.nn.elu(x), use_running_average=not train)

    def __call__(self, z_BxL, *, train: bool):
        x = self._act(self.dense(z_BxL), self.dense_bn, train)
        x = x.reshape(z_BxL.shape[0], self.side, self.side, self.c_first)
        for conv, norm in zip(self.convs[:-1], self.norms):
            x = self._act(conv(x), norm, train)
        return jax.nn.sigmoid(self.convs[-1](x))


def _reparameterise(mu, logvar, noise_key):
    if noise_key is None:
        return mu
    eps = jax.random.normal(noise_key, mu.shape, mu.dtype)
    return mu + jnp.exp(0.5 * logvar) * eps


class CvmlVAE(nnx.Module):
    """CVML-base / CVML-18 / CVML-34: encoder -> (mu, logvar) -> z -> decoder."""

    variational = True  # trains with the ELBO; AAE's plain autoencoder has this False

    def __init__(self, cfg: ModelConfig, rngs: nnx.Rngs):
        dtype = _dtype(cfg)
        if cfg.arch == "base":
            self.encoder = BaseEncoder(cfg.width, dtype, rngs)
        else:
            self.encoder = ResNetEncoder(RESNET_BLOCKS[cfg.arch], cfg.width, dtype, rngs)
        side = cfg.image_size // 32
        flat = self.encoder.out_channels * side * side
        self.fc_mu = nnx.Linear(flat, cfg.latent_dim, dtype=dtype, rngs=rngs)
        self.fc_logvar = nnx.Linear(flat, cfg.latent_dim, dtype=dtype, rngs=rngs)
        self.decoder = Decoder(
            cfg.latent_dim,
            side,
            self.encoder.out_channels,
            cfg.width,
            bn_first=cfg.arch != "base",
            fast=cfg.fast_decoder,
            dtype=dtype,
            rngs=rngs,
        )

    def encode(self, images_BxSxSx3, *, train: bool = False):
        """(mu_BxL, logvar_BxL) in float32 of images in [0, 1]."""
        h = self.encoder(images_BxSxSx3, train=train)
        h = h.reshape(h.shape[0], -1)
        return self.fc_mu(h).astype(jnp.float32), self.fc_logvar(h).astype(jnp.float32)

    def decode(self, z_BxL, *, train: bool = False):
        """Images in [0, 1], float32, from latents."""
        return self.decoder(z_BxL, train=train).astype(jnp.float32)

    def __call__(self, images_BxSxSx3, *, train: bool, noise_key: jax.Array | None):
        mu, logvar = self.encode(images_BxSxSx3, train=train)
        z = _reparameterise(mu, logvar, noise_key)
        return self.decode(z, train=train), mu, logvar


class AAE(nnx.Module):
    """The Augmented Autoencoder's net (Sundermeyer et al.): a plain autoencoder, no BatchNorm.

    Encoder 4 x [Conv 5x5 stride 2 -> ReLU] (128, 256, 512, 512), flatten, Dense -> latent.
    Decoder mirrored as in AAE's decoder.py: Dense -> ReLU -> reshape to side x side x 512, then
    3 x [upsample x2 -> Conv 5x5 -> ReLU] (512, 256, 128), upsample x2 -> Conv 5x5 -> 3, sigmoid.
    There is no variance: logvar is returned as zeros and noise_key is ignored, so train it with
    kl_weight = 0 (the L2 loss of AAE).
    """

    variational = False

    def __init__(self, cfg: ModelConfig, rngs: nnx.Rngs):
        dtype = _dtype(cfg)
        widths = [channels(c, cfg.width) for c in AAE_WIDTHS]
        cins = [3] + widths[:-1]
        self.convs = nnx.List([_conv(ci, co, 5, 2, dtype, rngs) for ci, co in zip(cins, widths)])
        self.side, self.c_last = cfg.image_size // 16, widths[-1]
        flat = self.c_last * self.side * self.side
        self.fc_latent = nnx.Linear(flat, cfg.latent_dim, dtype=dtype, rngs=rngs)
        self.dense = nnx.Linear(cfg.latent_dim, flat, dtype=dtype, rngs=rngs)
        dec = widths[::-1] + [3]  # 512 (dense) -> 512 -> 256 -> 128 -> 3
        self.up_convs = nnx.List(
            [UpConv(dec[i], dec[i + 1], fast=cfg.fast_decoder, dtype=dtype, rngs=rngs) for i in range(4)]
        )

    def encode(self, images_BxSxSx3, *, train: bool = False):
        """(latent_BxL, zeros_BxL) in float32; `train` is accepted for the common API."""
        del train
        h = images_BxSxSx3
        for conv in self.convs:
            h = jax.nn.relu(conv(h))
        mu = self.fc_latent(h.reshape(h.shape[0], -1)).astype(jnp.float32)
        return mu, jnp.zeros_like(mu)

    def decode(self, z_BxL, *, train: bool = False):
        del train
        x = jax.nn.relu(self.dense(z_BxL)).reshape(z_BxL.shape[0], self.side, self.side, self.c_last)
        for conv in self.up_convs[:-1]:
            x = jax.nn.relu(conv(x))
        return jax.nn.sigmoid(self.up_convs[-1](x)).astype(jnp.float32)

    def __call__(self, images_BxSxSx3, *, train: bool, noise_key: jax.Array | None):
        del noise_key
        mu, logvar = self.encode(images_BxSxSx3, train=train)
        return self.decode(mu, train=train), mu, logvar


def build_autoencoder(cfg: ModelConfig, rngs: nnx.Rngs) -> CvmlVAE | AAE:
    """The autoencoder of cfg.arch with parameters initialised from rngs.

    model(images_BxSxSx3 in [0, 1], *, train, noise_key) -> (recon_BxSxSx3 in [0, 1], mu_BxL,
    logvar_BxL); noise_key None gives z = mu. model.encode(images, train=False) -> (mu, logvar).
    """
    if cfg.arch == "aae":
        return AAE(cfg, rngs)
    return CvmlVAE(cfg, rngs)


def count_params(model: nnx.Module) -> int:
    """Trainable parameters (nnx.Param leaves; BatchNorm running statistics are not counted)."""
    return int(sum(np.prod(x.shape) for x in jax.tree.leaves(nnx.state(model, nnx.Param))))
