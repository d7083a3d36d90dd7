"""Light sources: emissive spheres sampled by solid angle (:mod:`.sphere_light`), emissive
triangles sampled by area (:mod:`.triangle_light`), an equirectangular environment map sampled
by luminance x solid angle (:mod:`.environment`), and the one distribution over all of them that
next-event estimation draws from (:mod:`.table`, imported from there). Lights read the scene's
device arrays from :mod:`glasspt.core`; they import nothing of the integrator."""

from .environment import DeviceEnvironment, build_environment, env_lookup, sample_environment
from .sphere_light import cone_pdf, sample_cone
from .triangle_light import sample_triangle_point, triangle_area, triangle_solid_angle_pdf

__all__ = ["DeviceEnvironment", "build_environment", "cone_pdf", "env_lookup", "sample_cone",
           "sample_environment", "sample_triangle_point", "triangle_area", "triangle_solid_angle_pdf"]
