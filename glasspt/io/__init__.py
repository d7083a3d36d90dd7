"""Image files: linear float EXR (:mod:`.exr`), tonemapped sRGB PNG previews and matplotlib figures
as PNG (:mod:`.png`); atomic writes (:mod:`.atomic`)."""

from .exr import read_exr, read_exr_channels, read_exr_rgb, write_exr
from .png import encode_png, linear_to_srgb8, write_figure_png, write_png

__all__ = [
    "encode_png",
    "linear_to_srgb8",
    "read_exr",
    "read_exr_channels",
    "read_exr_rgb",
    "write_exr",
    "write_figure_png",
    "write_png",
]
