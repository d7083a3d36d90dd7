"""glasspt turns off XLA:CPU's YNN fusions, which miscompute this reduction in jaxlib 0.10."""

from __future__ import annotations

import os

import jax
import jax.numpy as jnp
import numpy as np

import glasspt  # noqa: F401 - sets XLA_FLAGS before the first computation
from glasspt._xla import YNN_FLAG


def test_flag_is_set():
    assert YNN_FLAG in os.environ.get("XLA_FLAGS", "")


def test_broadcast_multiply_reduce_is_computed_right():
    """The reproduction: with the YNN reduce fusion on, about 67% of these values are wrong."""
    rng = np.random.default_rng(0)
    o = rng.normal(size=(1000, 3)).astype(np.float32)
    d = rng.normal(size=(1000, 3)).astype(np.float32)
    b = rng.normal(size=(100, 3)).astype(np.float32)
    got = np.asarray(jax.jit(lambda o, d, b: jnp.sum(b[None] * o[:, None], -1) + d[:, :1])(o, d, b))
    want = (b[None].astype(np.float64) * o[:, None]).sum(-1) + d[:, :1]
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-5)
