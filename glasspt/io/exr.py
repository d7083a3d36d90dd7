"""OpenEXR images: linear float32 RGB, as rendered (no tonemapping, no colour transform).

Arrays are ``(H, W, C)``, row 0 at the top of the image, float32. Files are written with
lossless ZIP compression as float32 channels ``R``, ``G``, ``B``, so a write/read round trip
is bit-exact. Writes are atomic: the image goes to a temporary file in the target folder which
then replaces the target, so a failed write never leaves a half-written or clobbered file.

Errors about a file (missing, not an EXR, corrupt, wrong channels, NaN/Inf pixels, unwritable)
are :class:`~glasspt.errors.ImageError` with a one-line message.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import OpenEXR

from glasspt.errors import ImageError
from glasspt.io.atomic import atomic_path
from glasspt.io.checks import rgb_to_write

__all__ = ["read_exr", "read_exr_channels", "read_exr_channels_typed", "read_exr_rgb", "write_exr"]

_MAGIC = b"\x76\x2f\x31\x01"  # first 4 bytes of every OpenEXR file

# attributes OpenEXR manages itself; extra_header may not override them
_RESERVED = frozenset(
    {
        "channels",
        "compression",
        "dataWindow",
        "displayWindow",
        "lineOrder",
        "pixelAspectRatio",
        "screenWindowCenter",
        "screenWindowWidth",
        "type",
        "tiles",
        "chunkCount",
        "name",
        "version",
    }
)

# channel order of read_exr: these first (those present), then the others by name
_CANONICAL = ("R", "G", "B", "A", "Y")


def _one_line(e: BaseException) -> str:
    text = " ".join(str(e).split())
    return text or type(e).__name__


def _header_value(path: Path, key: Any, value: Any) -> str | int | float:
    if not isinstance(key, str) or not key:
        raise ImageError(str(path), f"extra header key must be a non-empty string (got {key!r})")
    if key in _RESERVED:
        raise ImageError(str(path), f"extra header key {key!r} is reserved by OpenEXR")
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, bool):
        return int(value)
    if isinstance(value, (str, int, float)):
        if isinstance(value, int) and not -(2**31) <= value < 2**31:
            return str(value)  # EXR int attributes are 32-bit
        return value
    raise ImageError(str(path), f"extra header {key!r}: value must be str, int or float (got {type(value).__name__})")


def write_exr(path: str | Path, rgb: np.ndarray, extra_header: dict[str, Any] | None = None) -> None:
    """Write a linear RGB image ``(H, W, 3)`` as float32 channels R, G, B (ZIP compressed).

    ``extra_header`` adds string / int / float attributes to the EXR header (e.g. render
    settings). The write is atomic (temporary file in the same folder, then ``os.replace``).
    Raises :class:`ImageError` if the array is not ``(H, W, 3)`` with H, W >= 1, contains
    NaN/Inf, or the file cannot be written.
    """
    p = Path(path)
    a = np.ascontiguousarray(rgb_to_write(p, rgb), dtype=np.float32)
    if not np.all(np.isfinite(a)):  # finite values beyond float32's range
        raise ImageError(str(p), f"image to write has {int(np.count_nonzero(~np.isfinite(a)))} NaN/Inf values")

    header: dict[str, Any] = {
        "compression": OpenEXR.ZIP_COMPRESSION,
        "type": OpenEXR.scanlineimage,
    }
    for key, value in (extra_header or {}).items():
        header[key] = _header_value(p, key, value)
    channels = {c: np.ascontiguousarray(a[:, :, i]) for i, c in enumerate("RGB")}

    folder = p.parent if str(p.parent) else Path(".")
    if not folder.is_dir():
        raise ImageError(str(p), f"cannot write: folder {folder} does not exist")
    try:
        with atomic_path(p, ".tmp.exr") as tmp:
            OpenEXR.File(header, channels).write(tmp)
    except ImageError:
        raise
    except Exception as e:
        why = e.strerror if isinstance(e, OSError) and e.strerror else _one_line(e)
        raise ImageError(str(p), f"cannot write EXR: {why}") from None


def _open(path: Path) -> Any:
    if not path.exists():
        raise ImageError(str(path), "file not found")
    if not path.is_file():
        raise ImageError(str(path), "not a file")
    try:
        with open(path, "rb") as f:
            magic = f.read(4)
    except OSError as e:
        raise ImageError(str(path), f"cannot read: {e.strerror or _one_line(e)}") from None
    if magic != _MAGIC:
        raise ImageError(str(path), "not an OpenEXR file (bad magic number)")
    try:
        return OpenEXR.File(str(path), separate_channels=True)
    except Exception as e:
        raise ImageError(str(path), f"corrupt or unreadable EXR: {_one_line(e)}") from None


def read_exr_channels(path: str | Path) -> dict[str, np.ndarray]:
    """All channels of the first part of an EXR file, by name, each ``(H, W)`` float32.

    Half and uint channels are converted to float32. Raises :class:`ImageError` for a missing,
    non-EXR or corrupt file, subsampled channels, or NaN/Inf pixel values.
    """
    return read_exr_channels_typed(path)[0]


def read_exr_channels_typed(path: str | Path) -> tuple[dict[str, np.ndarray], dict[str, str]]:
    """:func:`read_exr_channels`, and each channel's sample format as stored in the file
    (``"float16"`` for half, ``"float32"``, ``"uint32"``), by name."""
    p = Path(path)
    f = _open(p)
    try:
        raw = {name: ch.pixels for name, ch in f.channels().items()}
    except Exception as e:
        raise ImageError(str(p), f"corrupt or unreadable EXR: {_one_line(e)}") from None
    if not raw:
        raise ImageError(str(p), "EXR file has no channels")
    out: dict[str, np.ndarray] = {}
    formats: dict[str, str] = {}
    shape = None
    for name, pixels in raw.items():
        a = np.asarray(pixels)
        if a.ndim != 2:
            raise ImageError(str(p), f"channel {name!r} has unexpected shape {a.shape}")
        if shape is None:
            shape = a.shape
        elif a.shape != shape:
            raise ImageError(str(p), f"channel {name!r} is subsampled ({a.shape} vs {shape}); not supported")
        formats[name] = a.dtype.name
        a = a.astype(np.float32, copy=False)
        bad = ~np.isfinite(a)
        if np.any(bad):
            raise ImageError(str(p), f"channel {name!r} has {int(np.count_nonzero(bad))} NaN/Inf values")
        out[name] = a
    return out, formats


def read_exr(path: str | Path) -> np.ndarray:
    """Read an EXR file as ``(H, W, C)`` float32.

    Channel order: those of R, G, B, A, Y that are present, in that order, then any other
    channels sorted by name (use :func:`read_exr_channels` to get the names). Raises
    :class:`ImageError` as :func:`read_exr_channels` does.
    """
    ch = read_exr_channels(path)
    names = [c for c in _CANONICAL if c in ch] + sorted(c for c in ch if c not in _CANONICAL)
    return np.stack([ch[c] for c in names], axis=-1)


def read_exr_rgb(path: str | Path) -> np.ndarray:
    """Read an EXR file as linear RGB ``(H, W, 3)`` float32.

    Accepts files with R, G, B channels (any others, e.g. A, are ignored) or a single luminance
    channel Y (repeated into R, G and B). Raises :class:`ImageError` if neither is there, e.g.
    ``missing channel(s) B (found: R, G)``, or as :func:`read_exr_channels` does.
    """
    img = read_exr_rgb_or_y(path)
    return np.repeat(img, 3, axis=-1) if img.shape[-1] == 1 else img


def read_exr_rgb_or_y(path: str | Path) -> np.ndarray:
    """Like :func:`read_exr_rgb`, but a Y-only file comes back as ``(H, W, 1)``."""
    p = Path(path)
    ch = read_exr_channels(p)
    if all(c in ch for c in "RGB"):
        return np.stack([ch["R"], ch["G"], ch["B"]], axis=-1)
    found = ", ".join(sorted(ch))
    if "Y" in ch and not any(c in ch for c in "RGB"):
        return ch["Y"][:, :, None]
    missing = [c for c in "RGB" if c not in ch]
    if any(c in ch for c in "RGB"):
        raise ImageError(str(p), f"missing channel(s) {', '.join(missing)} (found: {found})")
    raise ImageError(str(p), f"no R, G, B or Y channels (found: {found})")
