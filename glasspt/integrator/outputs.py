"""What a fixed-loop pass records of its paths: one small typed output per kind of record.

A pass traces ``passes`` samples of each of ``npix`` pixels, path ``sample * npix + pixel``.
Each output says what it needs the tracer to keep (:attr:`PassOutput.record_weights`,
:attr:`PassOutput.uses_touch_mask`), what it takes from one finished path
(:meth:`PassOutput.of_path`) and how a batch's paths are folded into the pass's result
(:meth:`PassOutput.reduce`). The tracer keeps every record in its path state; what an output
does not read, XLA removes from the compiled pass (a plain render's compiled lane loop has the
same instructions with the signature and lobe weights deleted from the tracer, measured on
scene1 in ``docs/results.md``).

The instances :data:`RADIANCE`, :data:`SIGNATURE`, :data:`WEIGHTS` and :data:`TOUCH` are the
outputs there are; they are hashable and part of a pass function's cache key.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax.numpy as jnp
from jax import Array

from .path import PathState
from .rng import hash32


@dataclass(frozen=True)
class PassOutput:
    """Base: the radiance of each path, summed per pixel, (npix, 3) float32."""

    name: str = "radiance"
    record_weights: bool = False  # the tracer records each vertex's lobe probabilities
    uses_touch_mask: bool = False  # the tracer sets PathState.touched from the pass's touch mask

    def of_path(self, end: PathState, weights: Array | None, key: Array) -> Array:
        return end.radiance

    def reduce(self, out: Array, passes: int, npix: int) -> Array:
        return out.reshape(passes, npix, 3).sum(axis=0)


@dataclass(frozen=True)
class _Signature(PassOutput):
    """(npix,) uint32: the sum over the pixel's paths of a hash of each path's discrete
    structure and key (see :meth:`glasspt.integrator.render.Renderer.signatures`)."""

    def of_path(self, end: PathState, weights: Array | None, key: Array) -> Array:
        return hash32(end.signature ^ key)

    def reduce(self, out: Array, passes: int, npix: int) -> Array:
        return out.reshape(passes, npix).sum(axis=0, dtype=jnp.uint32)


@dataclass(frozen=True)
class _Weights(PassOutput):
    """(passes * npix, max_depth + 1, 2, 3): every path's lobe probabilities at each vertex, in
    path order (what ``frozen_w`` takes back)."""

    def of_path(self, end: PathState, weights: Array | None, key: Array) -> Array:
        assert weights is not None
        return weights

    def reduce(self, out: Array, passes: int, npix: int) -> Array:
        return out


@dataclass(frozen=True)
class _Touch(PassOutput):
    """(npix,) int32: how many of the pixel's paths hit a material of the touch mask."""

    def of_path(self, end: PathState, weights: Array | None, key: Array) -> Array:
        return end.touched.astype(jnp.int32)

    def reduce(self, out: Array, passes: int, npix: int) -> Array:
        return out.reshape(passes, npix).sum(axis=0)


RADIANCE = PassOutput()
SIGNATURE = _Signature("signature")
WEIGHTS = _Weights("weights", record_weights=True)
TOUCH = _Touch("touch", uses_touch_mask=True)
