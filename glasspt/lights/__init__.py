"""Light sources: emissive spheres sampled by solid angle."""

from .sphere_light import cone_pdf, sample_cone

__all__ = ["cone_pdf", "sample_cone"]
