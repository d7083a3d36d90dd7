"""8-bit sRGB PNG previews of linear renders, with a tiny numpy + zlib encoder (no Pillow),
16-bit sRGB PNGs of linear images (:func:`write_png16`, encoded by imagecodecs, the library
:mod:`.image` reads PNGs with), and matplotlib figures saved as PNG (:func:`write_figure_png`).

Tonemapping: ``x * 2**exposure``, clipped to [0, 1], sRGB OETF (IEC 61966-2-1, :mod:`.srgb`),
rounded to 8 bits. NaN pixels become black, +Inf white. Writes are atomic (temporary file in
the target folder, then ``os.replace``).
"""

from __future__ import annotations

import math
import struct
import zlib
from pathlib import Path

import numpy as np

from glasspt.errors import ImageError
from glasspt.io.atomic import atomic_path
from glasspt.io.checks import rgb_to_write
from glasspt.io.srgb import srgb_encode

__all__ = ["encode_png", "linear_to_srgb8", "write_figure_png", "write_png", "write_png16"]

_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def linear_to_srgb8(rgb_linear: np.ndarray, exposure: float = 0.0) -> np.ndarray:
    """Tonemap linear RGB to uint8 sRGB: scale by ``2**exposure`` (stops), clip to [0, 1],
    apply the sRGB OETF, round. Same shape as the input."""
    x = np.asarray(rgb_linear, dtype=np.float64) * (2.0 ** float(exposure))
    x = np.nan_to_num(x, nan=0.0, posinf=1.0, neginf=0.0)
    s = srgb_encode(np.clip(x, 0.0, 1.0))
    return np.clip(np.round(s * 255.0), 0, 255).astype(np.uint8)


def _chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)


def encode_png(rgb8: np.ndarray) -> bytes:
    """Encode a ``(H, W, 3)`` uint8 image as PNG bytes (8-bit RGB, no filtering, zlib level 6)."""
    a = np.asarray(rgb8)
    if a.ndim != 3 or a.shape[2] != 3 or a.dtype != np.uint8 or a.shape[0] < 1 or a.shape[1] < 1:
        raise ValueError(f"encode_png needs a (H, W, 3) uint8 array (got {a.shape} {a.dtype})")
    h, w, _ = a.shape
    rows = np.concatenate([np.zeros((h, 1), np.uint8), np.ascontiguousarray(a).reshape(h, w * 3)], axis=1)
    ihdr = struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0)  # 8-bit, colour type 2 (RGB)
    return (
        _SIGNATURE
        + _chunk(b"IHDR", ihdr)
        + _chunk(b"IDAT", zlib.compress(rows.tobytes(), 6))
        + _chunk(b"IEND", b"")
    )


def write_png(path: str | Path, rgb_linear: np.ndarray, exposure: float = 0.0) -> None:
    """Write a tonemapped sRGB preview of a linear ``(H, W, 3)`` image (see module docstring).

    ``exposure`` is in stops (+1 doubles the brightness). Raises :class:`ImageError` for a bad
    shape, a non-finite exposure or an unwritable file.
    """
    p = Path(path)
    a = rgb_to_write(p, rgb_linear, finite=False)
    if isinstance(exposure, bool) or not math.isfinite(float(exposure)):
        raise ImageError(str(p), f"exposure must be a finite number (got {exposure!r})")
    data = encode_png(linear_to_srgb8(a, exposure))
    _write_bytes(p, data)


def write_png16(path: str | Path, rgb_linear: np.ndarray) -> None:
    """Write a linear ``(H, W, 3)`` image as a 16-bit sRGB PNG: clipped to [0, 1], sRGB OETF,
    rounded to 16 bits (no exposure, no tonemapping beyond the clip), atomically. Read back by
    :func:`glasspt.io.image.read_image` and decoded with :func:`glasspt.io.srgb.srgb_decode`, a
    value comes back within half a code (0.5 / 65535 in encoded units). Raises
    :class:`ImageError` for a bad shape, NaN/Inf values or an unwritable file."""
    import imagecodecs

    p = Path(path)
    a = rgb_to_write(p, rgb_linear)
    codes = np.round(srgb_encode(np.clip(a.astype(np.float64), 0.0, 1.0)) * 65535.0).astype(np.uint16)
    data = bytes(imagecodecs.png_encode(np.ascontiguousarray(codes)))
    _write_bytes(p, data)


def _write_bytes(p: Path, data: bytes) -> None:
    """Write an encoded PNG atomically, with a one-line error for a missing folder or a failed write."""
    folder = p.parent if str(p.parent) else Path(".")
    if not folder.is_dir():
        raise ImageError(str(p), f"cannot write: folder {folder} does not exist")
    try:
        with atomic_path(p, ".tmp.png") as tmp, open(tmp, "wb") as f:
            f.write(data)
    except OSError as e:
        raise ImageError(str(p), f"cannot write PNG: {e.strerror or e}") from None


def write_figure_png(path: str | Path, fig, dpi: int = 110) -> None:
    """Save the matplotlib figure ``fig`` as the PNG ``path`` at ``dpi``, atomically (a reader
    sees the old file or the complete new one). The figure is left open. Raises
    :class:`ImageError` for an unwritable file. (This module does not import matplotlib: the
    figure brings it.)"""
    p = Path(path)
    try:
        with atomic_path(p, ".png") as tmp:
            fig.savefig(tmp, dpi=dpi, format="png")
    except OSError as e:
        raise ImageError(str(p), f"cannot write PNG: {e.strerror or e}") from None
