"""Import glasspt before any test module runs a JAX computation (it sets XLA:CPU flags)."""

import glasspt  # noqa: F401
