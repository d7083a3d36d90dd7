"""The material parameters, in one table: :data:`MATERIAL_TABLE`.

Each row is one differentiable field of a material: its name, its shape (a colour, one value
per RGB channel, or a scalar), its value when a scene file leaves it out, the values a scene
file may give it, and the range a fit searches by default, each with the reason for it.
Everything else that lists the fields is derived from this table: the scene loader's checks
and defaults (:mod:`glasspt.scene.loader`), :data:`MATERIAL_FIELDS` / :data:`COLOUR_FIELDS` /
:data:`SCALAR_FIELDS`, the fit's ranges (:data:`glasspt.inverse.bounds.DEFAULT_RANGES`),
the device table built from the host one (:func:`glasspt.integrator.device_scene.device_materials`)
and the material the BSDF reads at a hit (:func:`glasspt.integrator.path`'s ``_material``).

The typed classes that hold one array per field, :class:`glasspt.scene.types.Materials`,
:class:`glasspt.core.arrays.DeviceMaterials` and :class:`glasspt.bsdf.SurfaceMaterial`, spell
their fields out for static typing; ``tests/test_fields.py`` checks that they follow the table.
A material's model choices (``ndf``, ``fresnel``: strings, not differentiable) are not
parameters and are not in it (:data:`glasspt.scene.types.MATERIAL_MODELS`).

Pure Python: no numpy, no JAX, so that every layer may import it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

__all__ = [
    "BSDF_FIELDS", "COLOUR", "COLOUR_FIELDS", "FIELD", "MATERIAL_FIELDS", "MATERIAL_TABLE", "SCALAR",
    "SCALAR_FIELDS", "Interval", "MaterialField",
]

COLOUR: tuple[int, ...] = (3,)  # one value per RGB channel (a scene file may give one number: grey)
SCALAR: tuple[int, ...] = ()


@dataclass(frozen=True)
class Interval:
    """The values ``lo <= x <= hi`` (``lo < x`` when ``open_lo``); ``hi`` may be inf."""

    lo: float
    hi: float = math.inf
    open_lo: bool = False

    def __contains__(self, x: float) -> bool:
        return (x > self.lo if self.open_lo else x >= self.lo) and x <= self.hi


@dataclass(frozen=True)
class MaterialField:
    """One row of :data:`MATERIAL_TABLE`.

    ``shape`` is one material's value (:data:`COLOUR` or :data:`SCALAR`); the tables hold
    ``(M,) + shape`` arrays. ``default`` is the value when a scene file leaves the key out (a
    colour's is grey, the same in each channel); ``file_range`` what a scene file may give (each
    channel of a colour); ``fit_range`` the range ``glasspt fit`` searches unless ``--range``
    narrows it (closed, ``hi`` may be inf). ``bsdf``: the BSDF reads it at a hit
    (:class:`glasspt.bsdf.SurfaceMaterial` carries it); ``emission`` is the one it does not,
    the integrator adds it where a path meets the surface. The ``why_*`` strings give the reason
    for each choice in one line.
    """

    name: str
    shape: tuple[int, ...]
    why_shape: str
    default: float
    why_default: str
    file_range: Interval
    why_file_range: str
    fit_range: tuple[float, float]
    why_fit_range: str
    bsdf: bool = True

    @property
    def size(self) -> int:
        """Entries of one material's value in a flat parameter vector (3 or 1)."""
        return math.prod(self.shape)

    @property
    def colour(self) -> bool:
        return self.shape == COLOUR


MATERIAL_TABLE: tuple[MaterialField, ...] = (
    MaterialField(
        "Kd", COLOUR, "the diffuse (Lambertian) albedo, which differs per channel",
        0.0, "a material has a diffuse lobe only if it asks for one",
        Interval(0.0, 1.0), "a fraction of the light: above 1 the surface would create energy",
        (0.0, 1.0), "the whole physical range: no narrower one holds for every scene",
    ),
    MaterialField(
        "Ks", COLOUR, "the specular colour (microfacet reflection's scale, an opaque Schlick surface's F0)",
        0.0, "a material has a specular lobe only if it asks for one",
        Interval(0.0, 1.0), "a reflectance: above 1 the surface would create energy",
        (0.0, 1.0), "the whole physical range: no narrower one holds for every scene",
    ),
    MaterialField(
        "alpha", SCALAR, "the Phong exponent of the microfacet NDF: one isotropic roughness for all channels",
        1.0, "a broad lobe, harmless where Ks and Kt are 0 (their defaults too)",
        Interval(0.0), "0 is the flattest Phong lobe (Beckmann/GGX width 1); a negative one would peak at grazing",
        (0.0, math.inf), "the file's range: sharpness spans decades, and the fit works in log alpha",
    ),
    MaterialField(
        "Kt", COLOUR, "the fraction of light left after one scene unit inside (Beer's law), per channel",
        0.0, "opaque: a material is a dielectric (some channel > 0) only if it asks to be",
        Interval(0.0, 1.0), "a fraction kept: above 1 the medium would amplify light",
        (0.0, 1.0), "the whole physical range: clear (1) to opaque (0)",
    ),
    MaterialField(
        "ior", SCALAR, "the index of refraction inside (the outside's is 1), one for all channels: no dispersion",
        1.0, "no bend and no Fresnel reflection; an opaque material does not read it",
        Interval(0.0, open_lo=True), "Snell's law needs a positive index; below 1 still refracts (TIR on the way in)",
        (1.0, 3.0), "transparent solids and liquids lie in [1, 3] (water 1.33, diamond 2.42, rutile 2.9)",
    ),
    MaterialField(
        "emission", COLOUR, "the emitted radiance (W sr^-1 m^-2), per channel",
        0.0, "a material is a light only if it asks to be",
        Interval(0.0), "radiance is never negative and has no upper bound",
        (0.0, math.inf), "the file's range: nothing bounds a light's radiance",
        bsdf=False,
    ),
)
"""The material parameters, in the order of the material tables' fields."""

FIELD: dict[str, MaterialField] = {f.name: f for f in MATERIAL_TABLE}
"""The rows of :data:`MATERIAL_TABLE` by name."""

MATERIAL_FIELDS: tuple[str, ...] = tuple(f.name for f in MATERIAL_TABLE)
"""The fields of a material, in the order of :class:`glasspt.scene.types.Materials`."""

COLOUR_FIELDS: tuple[str, ...] = tuple(f.name for f in MATERIAL_TABLE if f.colour)
SCALAR_FIELDS: tuple[str, ...] = tuple(f.name for f in MATERIAL_TABLE if not f.colour)
BSDF_FIELDS: tuple[str, ...] = tuple(f.name for f in MATERIAL_TABLE if f.bsdf)
"""The fields the BSDF reads at a hit, in the order of :class:`glasspt.bsdf.SurfaceMaterial`."""
