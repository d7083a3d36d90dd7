"""The BSDF: three lobes (diffuse, microfacet reflection, microfacet transmission)."""

from .bsdf import (
    DIFFUSE,
    REFLECT,
    TRANSMIT,
    BsdfConfig,
    Sample,
    SurfaceMaterial,
    direction_weights,
    eval_and_pdf,
    evaluate,
    lobe_weights,
    pdf,
    sample,
)
from .eta import compute_eta

__all__ = [
    "DIFFUSE", "REFLECT", "TRANSMIT", "BsdfConfig", "Sample", "SurfaceMaterial",
    "compute_eta", "direction_weights", "eval_and_pdf", "evaluate", "lobe_weights", "pdf", "sample",
]
