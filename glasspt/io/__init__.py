"""Image files: linear float EXR (:mod:`.exr`), any supported image read at full depth (EXR, PNG,
TIFF: :mod:`.image`), tonemapped sRGB PNG previews, 16-bit sRGB PNGs and matplotlib figures as
PNG (:mod:`.png`), the sRGB curve both ways (:mod:`.srgb`); atomic writes (:mod:`.atomic`)."""

from .exr import read_exr, read_exr_channels, read_exr_rgb, write_exr
from .image import ImageData, read_image
from .png import encode_png, linear_to_srgb8, write_figure_png, write_png, write_png16
from .srgb import srgb_decode, srgb_encode

__all__ = [
    "ImageData",
    "encode_png",
    "linear_to_srgb8",
    "read_exr",
    "read_exr_channels",
    "read_exr_rgb",
    "read_image",
    "srgb_decode",
    "srgb_encode",
    "write_exr",
    "write_figure_png",
    "write_png",
    "write_png16",
]
