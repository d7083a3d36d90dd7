"""Import glasspt before any test module runs a JAX computation (it sets XLA:CPU flags).

The suite runs without JAX's persistent compilation cache unless ``GLASSPT_JAX_CACHE`` names
one: two full runs on 2026-12-21 ended in a segfault inside the cache's executable
serialization (a read, then a write into an empty cache) at the same test, which passed alone,
and a fresh CI machine has no entries to reuse."""

import os

os.environ.setdefault("GLASSPT_JAX_CACHE", "off")

import glasspt  # noqa: F401
