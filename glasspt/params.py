"""Material parameters named ``MATERIAL.FIELD`` (e.g. ``red_glass.ior``, ``red_glass.Kt``), and
the map between a flat parameter vector and the device material table.

A colour field (Kd, Ks, Kt, emission) contributes 3 entries (R, G, B), a scalar field (alpha,
ior) one (the fields and their shapes: :data:`glasspt.core.fields.MATERIAL_TABLE`). Entry
names: ``red_glass.ior``, ``red_glass.Kt[0]``, ``red_glass.Kt[1]``, ...
"""

from __future__ import annotations

from dataclasses import dataclass

import jax.numpy as jnp
import numpy as np
from jax import Array

from .core.arrays import DeviceMaterials
from .core.fields import FIELD, MATERIAL_FIELDS
from .errors import UsageError
from .scene.types import Materials


@dataclass(frozen=True)
class Param:
    material: str
    field: str
    index: int  # row in the material table

    @property
    def name(self) -> str:
        return f"{self.material}.{self.field}"

    @property
    def size(self) -> int:
        return FIELD[self.field].size

    def entry_names(self) -> list[str]:
        return [self.name] if self.size == 1 else [f"{self.name}[{c}]" for c in range(3)]


def parse_params(names: list[str], materials: Materials, flag: str = "--param") -> list[Param]:
    """``["red_glass.ior", ...]`` -> Params; an unknown material or field is a UsageError whose
    message starts with ``flag`` (the command-line option that named it)."""
    out: list[Param] = []
    for name in names:
        mat, dot, field = name.partition(".")
        if not dot or not mat or not field:
            raise UsageError(f"{flag} {name!r}: expected MATERIAL.FIELD, e.g. glass.ior")
        if mat not in materials.names:
            raise UsageError(f"{flag} {name!r}: unknown material {mat!r} (scene has {', '.join(materials.names)})")
        if field not in MATERIAL_FIELDS:
            raise UsageError(f"{flag} {name!r}: unknown field {field!r} (one of {', '.join(MATERIAL_FIELDS)})")
        p = Param(mat, field, materials.index(mat))
        if p in out:
            raise UsageError(f"{flag} {name!r}: given twice")
        out.append(p)
    return out


def entry_names(params: list[Param]) -> list[str]:
    return [n for p in params for n in p.entry_names()]


def get_vector(mats: DeviceMaterials, params: list[Param]) -> Array:
    """The parameters' current values as one flat float32 vector."""
    parts = [jnp.reshape(getattr(mats, p.field)[p.index], (-1,)) for p in params]
    return jnp.concatenate(parts) if parts else jnp.zeros(0, jnp.float32)


def set_vector(mats: DeviceMaterials, params: list[Param], theta: Array) -> DeviceMaterials:
    """A copy of ``mats`` with the parameters replaced by ``theta`` (differentiable in theta)."""
    fields = mats._asdict()
    k = 0
    for p in params:
        value = theta[k:k + p.size]
        k += p.size
        table = fields[p.field]
        fields[p.field] = table.at[p.index].set(value if p.size == 3 else value[0])
    return DeviceMaterials(**fields)


def vector_size(params: list[Param]) -> int:
    return int(np.sum([p.size for p in params]))
