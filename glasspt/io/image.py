"""Read an image file at its full depth into float32: OpenEXR, PNG and TIFF.

:func:`read_image` returns :class:`ImageData`: ``pixels`` (H, W, C) float32 with C = 1 (grey)
or 3 (RGB), ``alpha`` (H, W) float32 or None, and the file's sample format. Integer samples are
divided by their largest code (255 or 65535), so they lie in [0, 1]; float samples are kept as
stored. Nothing is decoded here: whether the values are linear or sRGB-encoded is the caller's
decision (:mod:`glasspt.io.srgb`), and premultiplied (associated) alpha is not divided out.

=========  ====================================================  ==========================
suffix     channels                                              sample formats
=========  ====================================================  ==========================
``.exr``   R, G, B (+ A), or Y (+ A); other channels ignored      half, float (not uint)
``.png``   grey, grey+alpha, RGB, RGBA; palette and tRNS expand   1 to 16 bits per sample
           to RGB(A); 1, 2 and 4 bits are scaled to 8 bits
``.tif``,  grey (min-is-black), grey+alpha, RGB, RGBA; one page;  uint8, uint16, float16,
``.tiff``  interleaved or planar                                  float32, float64
=========  ====================================================  ==========================

Libraries. EXR goes through :mod:`glasspt.io.exr` (OpenEXR, already the renderer's format).
PNG is decoded by ``imagecodecs.png_decode`` (libpng) and TIFF by ``tifffile``, both by
Christoph Gohlke and released every few months; both return 16-bit samples as uint16, with
no colour conversion, and tifffile decompresses LZW and the other TIFF codecs through
imagecodecs, so the two are one dependency in practice. The others were worse at this job:
Pillow (and imageio's Pillow plugin) opens a 16-bit RGB PNG as 8-bit RGB, dropping the low
byte; OpenCV reads 16-bit at full depth but in BGR order, cannot read grey+alpha, and is a far
larger install; pypng is pure Python (slow on photographs) and was last released in 2022.

Every failure is a one-line :class:`~glasspt.errors.ImageError` naming the file: a missing or
unreadable file, an unsupported suffix (the message lists the supported ones), a corrupt file,
an unsupported channel count, photometric interpretation or sample format, or NaN/Inf samples
in a float file.
"""

from __future__ import annotations

import io
import logging
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from glasspt.errors import ImageError
from glasspt.io.exr import read_exr_channels_typed

__all__ = ["FLOAT_FORMATS", "INTEGER_FORMATS", "SUFFIXES", "ImageData", "read_image"]

SUFFIXES = {".exr": "EXR", ".png": "PNG", ".tif": "TIFF", ".tiff": "TIFF"}
INTEGER_FORMATS = {"uint8": 255.0, "uint16": 65535.0}  # sample format -> its largest code
FLOAT_FORMATS = ("float16", "float32", "float64")
_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_TIFF_MAGICS = (b"II*\x00", b"MM\x00*", b"II+\x00", b"MM\x00+")  # classic and BigTIFF
_LAYOUTS = "1 (grey), 2 (grey+alpha), 3 (RGB), 4 (RGBA)"


@dataclass(frozen=True)
class ImageData:
    """An image as stored: ``pixels`` (H, W, C) float32, C in {1, 3}; ``alpha`` (H, W) float32
    or None; ``sample_format`` the file's (``"uint8"``, ``"uint16"``, ``"float16"``,
    ``"float32"``, ``"float64"``; an EXR mixing half and float channels says ``"float32"``);
    ``file_format`` ``"EXR"``, ``"PNG"`` or ``"TIFF"``."""

    path: str
    pixels: np.ndarray
    alpha: np.ndarray | None
    sample_format: str
    file_format: str

    @property
    def is_integer(self) -> bool:
        """Integer samples (PNG, integer TIFF), divided by their largest code."""
        return self.sample_format in INTEGER_FORMATS

    @property
    def size(self) -> tuple[int, int]:
        """(width, height)."""
        return int(self.pixels.shape[1]), int(self.pixels.shape[0])

    def describe(self) -> str:
        """E.g. ``"RGBA uint16 PNG"``."""
        layout = ("Y" if self.pixels.shape[-1] == 1 else "RGB") + ("A" if self.alpha is not None else "")
        return f"{layout} {self.sample_format} {self.file_format}"


def _one_line(e: BaseException) -> str:
    text = " ".join(str(e).split())
    return f"{type(e).__name__}: {text}" if text else type(e).__name__


def read_image(path: str | Path) -> ImageData:
    """Read ``path`` (suffix ``.exr``, ``.png``, ``.tif`` or ``.tiff``, any case) at full
    depth; see the module docstring. Raises :class:`ImageError` on every failure."""
    p = Path(path)
    kind = SUFFIXES.get(p.suffix.lower())
    if kind is None:
        supported = ", ".join(SUFFIXES)
        got = f"'{p.suffix}'" if p.suffix else "no suffix"
        raise ImageError(str(p), f"unsupported image format ({got}; supported: {supported})")
    if not p.exists():
        raise ImageError(str(p), "file not found")
    if not p.is_file():
        raise ImageError(str(p), "not a file")
    if kind == "EXR":
        return _read_exr(p)
    try:
        data = p.read_bytes()
    except OSError as e:
        raise ImageError(str(p), f"cannot read: {e.strerror or _one_line(e)}") from None
    return _read_png(p, data) if kind == "PNG" else _read_tiff(p, data)


def _split(p: Path, a: np.ndarray, file_format: str) -> ImageData:
    """(H, W) or (H, W, S) samples -> ImageData (checked, normalised, float32)."""
    fmt = a.dtype.name
    if fmt not in INTEGER_FORMATS and fmt not in FLOAT_FORMATS:
        supported = ", ".join([*INTEGER_FORMATS, *FLOAT_FORMATS])
        raise ImageError(str(p), f"unsupported sample format {fmt} (supported: {supported})")
    if a.ndim == 2:
        a = a[:, :, None]
    if a.ndim != 3 or a.shape[0] < 1 or a.shape[1] < 1:
        raise ImageError(str(p), f"unsupported image shape {a.shape}")
    s = a.shape[2]
    if s not in (1, 2, 3, 4):
        raise ImageError(str(p), f"unsupported channel count {s} (supported: {_LAYOUTS})")
    if fmt in INTEGER_FORMATS:
        x = (a.astype(np.float64) / INTEGER_FORMATS[fmt]).astype(np.float32)
    else:
        with np.errstate(over="ignore"):
            x = a.astype(np.float32)
        bad = ~np.isfinite(x)
        if np.any(bad):
            what = "are NaN/Inf" if not np.all(np.isfinite(a)) else "exceed float32's range"
            raise ImageError(str(p), f"{int(np.count_nonzero(bad))} samples {what}")
    colour, alpha = (x[:, :, :s - 1], x[:, :, s - 1]) if s in (2, 4) else (x, None)
    return ImageData(str(p), np.ascontiguousarray(colour),
                     None if alpha is None else np.ascontiguousarray(alpha), fmt, file_format)


def _read_png(p: Path, data: bytes) -> ImageData:
    import imagecodecs

    if not data.startswith(_PNG_SIGNATURE):
        raise ImageError(str(p), "not a PNG file (bad signature)")
    try:
        a = np.asarray(imagecodecs.png_decode(data))
    except Exception as e:  # libpng's message, or a decode error on a mangled chunk
        raise ImageError(str(p), f"corrupt or unreadable PNG ({_one_line(e)})") from None
    return _split(p, a, "PNG")


class _Collect(logging.Handler):
    """Keeps a logger's messages (tifffile logs what it skips in a damaged file as warnings)."""

    def __init__(self) -> None:
        super().__init__(logging.WARNING)
        self.messages: list[str] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.messages.append(re.sub(r"^<[^>]*>\s*", "", " ".join(record.getMessage().split())))


def _read_tiff(p: Path, data: bytes) -> ImageData:
    import tifffile

    if data[:4] not in _TIFF_MAGICS:
        raise ImageError(str(p), "not a TIFF file (bad magic number)")
    log = logging.getLogger("tifffile")
    collect, propagate = _Collect(), log.propagate
    log.addHandler(collect)
    log.propagate = False  # its warnings go into the one-line error, not onto stderr
    try:
        with tifffile.TiffFile(io.BytesIO(data)) as tif:
            pages = len(tif.pages)
            if pages == 0:
                why = collect.messages[-1] if collect.messages else "no image in the file"
                raise ImageError(str(p), f"corrupt or unreadable TIFF ({why})")
            page = tif.pages[0]
            if not isinstance(page, tifffile.TiffPage):
                raise ValueError("first page is not a TIFF page")
            photometric, axes, bits = page.photometric, page.axes, page.bitspersample
            a = np.asarray(page.asarray())
    except ImageError:
        raise
    except Exception as e:
        why = _one_line(e) if not collect.messages else f"{_one_line(e)}; {collect.messages[-1]}"
        raise ImageError(str(p), f"corrupt or unreadable TIFF ({why})") from None
    finally:
        log.removeHandler(collect)
        log.propagate = propagate
    if pages != 1:
        raise ImageError(str(p), f"TIFF has {pages} pages; give a single image")
    if bits != 8 * a.dtype.itemsize:  # e.g. 1-bit bilevel, or 12-bit samples unpacked to uint16
        raise ImageError(str(p), f"unsupported TIFF bit depth {bits} (supported: 8, 16, 32 and 64)")
    pm = tifffile.PHOTOMETRIC
    name = getattr(photometric, "name", str(photometric))
    if photometric not in (pm.MINISBLACK, pm.RGB):
        raise ImageError(str(p), f"unsupported TIFF photometric interpretation {name} "
                                 "(supported: MINISBLACK grey, RGB)")
    if axes == "SYX":  # planar configuration "separate": one plane per sample
        a = np.moveaxis(a, 0, -1)
    elif axes not in ("YX", "YXS"):
        raise ImageError(str(p), f"unsupported TIFF layout (axes {axes})")
    s = 1 if a.ndim == 2 else a.shape[2]
    if (photometric == pm.RGB) != (s in (3, 4)):
        raise ImageError(str(p), f"unsupported channel count {s} for a {name} TIFF "
                                 f"(supported: {_LAYOUTS})")
    return _split(p, a, "TIFF")


def _read_exr(p: Path) -> ImageData:
    ch, formats = read_exr_channels_typed(p)
    found = ", ".join(sorted(ch))
    if all(c in ch for c in "RGB"):
        names = ["R", "G", "B"]
    elif "Y" in ch and not any(c in ch for c in "RGB"):
        names = ["Y"]
    elif any(c in ch for c in "RGB"):
        missing = ", ".join(c for c in "RGB" if c not in ch)
        raise ImageError(str(p), f"missing channel(s) {missing} (found: {found})")
    else:
        raise ImageError(str(p), f"no R, G, B or Y channels (found: {found})")
    if "A" in ch:
        names.append("A")
    used = {formats[c] for c in names}
    if not used <= {"float16", "float32"}:
        bad = ", ".join(sorted(c for c in names if formats[c] not in ("float16", "float32")))
        raise ImageError(str(p), f"unsupported EXR sample format in channel(s) {bad} "
                                 f"({', '.join(sorted(used))}; supported: half, float)")
    fmt = "float16" if used == {"float16"} else "float32"
    colour = np.stack([ch[c] for c in names if c != "A"], axis=-1)
    return ImageData(str(p), colour, ch.get("A"), fmt, "EXR")
