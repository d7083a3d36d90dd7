"""The renderer's module-level caches: bounded, and keyed by object identity with a reference to
the object, so that an entry can never be served to another object that reuses a freed id."""

from __future__ import annotations

import gc
import weakref

import jax
import numpy as np
import pytest

from glasspt.geometry.brute import BruteBackend
from glasspt.integrator import render
from glasspt.integrator.caches import ByIdentity, LRUCache, by_identity
from glasspt.integrator.path import TraceConfig


def _backend(shift: float) -> BruteBackend:
    v = np.array([[[0, 0, 0], [1, 0, 0], [0, 1, 0]]], np.float32) + np.float32(shift)
    return BruteBackend.from_vertices(v)


def test_lru_cache_keeps_the_most_recently_used():
    c: LRUCache[int] = LRUCache(3)
    for k in "abc":
        c[k] = ord(k)
    assert c["a"] == ord("a")  # a use: b is now the oldest
    c["d"] = 4
    assert c.keys() == ["c", "a", "d"] and len(c) == 3
    assert c.get_or_make("e", lambda: 5) == 5 and "c" not in c
    assert c.get_or_make("e", lambda: pytest.fail("made twice")) == 5
    with pytest.raises(ValueError):
        LRUCache(0)


def test_identity_keys_tell_equal_objects_apart_and_hold_them():
    a, b = [1, 2], [1, 2]  # equal, not the same (and unhashable: identity needs no __hash__)
    assert ByIdentity(a) == ByIdentity(a) and ByIdentity(a) != ByIdentity(b)
    assert by_identity(None) is None

    class Thing:
        pass

    thing = Thing()
    ref = weakref.ref(thing)
    c: LRUCache[str] = LRUCache(1)
    c[(by_identity(thing), 0)] = "entry"
    del thing
    gc.collect()
    assert ref() is not None  # the key keeps its object, so no new object can have its id
    c["other"] = "evicts it"
    gc.collect()
    assert ref() is None  # evicted: the object is free to go


def test_pass_function_cache_stays_bounded():
    cfg = TraceConfig(max_depth=1)
    before = len(render._PASS_FUNCTIONS)
    assert before <= render.PASS_FUNCTION_CACHE_SIZE
    for width in range(1, 2 * render.PASS_FUNCTION_CACHE_SIZE + 2):  # jit wrappers only: nothing compiles
        render._pass_function(cfg, width, 1, 1, None)
    assert len(render._PASS_FUNCTIONS) == render.PASS_FUNCTION_CACHE_SIZE
    for width in range(1, 2 * render.PASS_FUNCTION_CACHE_SIZE + 2):
        render._refill_pixels_function(cfg, width, 1, None, 8, 1)
    assert len(render._REFILL_PIXEL_FUNCTIONS) == render.PASS_FUNCTION_CACHE_SIZE


def test_two_backends_never_share_an_entry():
    cfg = TraceConfig(max_depth=1)
    b1, b2 = _backend(0.0), _backend(5.0)
    f1, f2 = (render._pass_function(cfg, 4, 4, 1, b) for b in (b1, b2))
    assert f1 is not f2 and f1.backend is b1 and f2.backend is b2
    assert render._pass_function(cfg, 4, 4, 1, b1) is f1  # the same backend shares
    dev = jax.devices()[0]
    np.testing.assert_array_equal(np.asarray(f1.leaves_on(dev)[0]), np.asarray(b1.v0))
    np.testing.assert_array_equal(np.asarray(f2.leaves_on(dev)[0]), np.asarray(b2.v0))
    keys = [k for k in render._MESH_ON_DEVICE.keys() if k[0] is not None and k[0].obj in (b1, b2)]
    assert len(keys) == 2

    # A backend whose entries are all evicted is freed; while one entry remains it is not, so
    # its id cannot pass to a new backend that would then find the old entry.
    ref = weakref.ref(b1)
    del b1, f1, keys
    gc.collect()
    assert ref() is not None
    for width in range(1, render.PASS_FUNCTION_CACHE_SIZE + 1):
        render._pass_function(cfg, width, 2, 1, None)
    for _ in range(render.MESH_ON_DEVICE_CACHE_SIZE):
        render.PassFunction(lambda *a: None, _backend(1.0)).leaves_on(dev)
    gc.collect()
    assert ref() is None
