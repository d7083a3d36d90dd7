"""XLA:CPU settings glasspt needs, applied before JAX creates its CPU client.

jaxlib 0.10's CPU compiler hands some fusions to its YNNPACK library ("YNN fusions"). On this
project's machines that both computes some broadcast-multiply-then-reduce patterns *wrong*
(no error; 67,297 of 100,000 values wrong in the reproduction in tests/test_xla_flags.py) and
slows the path tracer down 2-5x. ``--xla_cpu_experimental_ynn_fusion_type=`` (an empty list)
turns them all off. The flag is added to ``XLA_FLAGS`` unless the user already set that flag;
it only takes effect if no JAX computation ran before glasspt was imported, and a warning says
so otherwise.
"""

from __future__ import annotations

import os
import warnings

YNN_FLAG = "--xla_cpu_experimental_ynn_fusion_type"


def _cpu_client_started() -> bool:
    try:
        from jax._src import xla_bridge

        return bool(getattr(xla_bridge, "_backends", {}))
    except Exception:  # private API moved: assume not started
        return False


def apply_xla_flags() -> None:
    flags = os.environ.get("XLA_FLAGS", "")
    if YNN_FLAG in flags:
        return
    if _cpu_client_started():
        warnings.warn(
            f"glasspt was imported after JAX started; set XLA_FLAGS={YNN_FLAG}= before the first "
            "JAX computation to avoid XLA:CPU's miscompiled (and slow) YNN fusions",
            RuntimeWarning,
            stacklevel=3,
        )
        return
    os.environ["XLA_FLAGS"] = (flags + " " + YNN_FLAG + "=").strip()
