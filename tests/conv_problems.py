"""Random convolution problems shared by test_conv.py and test_winograd.py.

Import with `from conv_problems import conv_problem`.
"""

import jax

from cvmljax.nn import conv


def conv_problem(h, w, c, o, k, stride, pad, dtype, seed=0, batch=2):
    """(x, kernel, dy): a batch x h x w x c input, a k x k x c x o kernel, an output gradient."""
    keys = jax.random.split(jax.random.key(seed), 3)
    x = jax.random.normal(keys[0], (batch, h, w, c), dtype)
    kernel = jax.random.normal(keys[1], (k, k, c, o), dtype)
    out = jax.eval_shape(lambda: conv._lax_conv(x, kernel, stride, pad)).shape
    return x, kernel, jax.random.normal(keys[2], out, dtype)
