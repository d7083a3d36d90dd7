"""Reading and checking what a fit is given: the target image, the mask, initial values, ranges.

Every problem is a one-line :class:`~glasspt.errors.ImageError` (naming the file) or
:class:`~glasspt.errors.UsageError` (naming the option).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import ImageError, UsageError
from ..io.exr import read_exr_channels, read_exr_rgb_or_y
from ..params import Param
from .bounds import DEFAULT_RANGES


@dataclass
class Target:
    """A target image: ``pixels`` (H, W, C) linear float32 with C = 3 (RGB) or 1 (luminance Y)."""

    path: str
    pixels: np.ndarray

    @property
    def luminance_only(self) -> bool:
        return self.pixels.shape[-1] == 1


def load_target(path: str | Path, width: int, height: int) -> Target:
    """Read a target EXR: R, G, B (any A ignored) or a single Y channel, of exactly
    ``width`` x ``height`` pixels, finite everywhere (the reader checks NaN/Inf)."""
    p = Path(path)
    pixels = read_exr_rgb_or_y(p)
    h, w = pixels.shape[:2]
    if (w, h) != (width, height):
        raise ImageError(str(p), f"target is {w}x{h} but the fit renders {width}x{height} "
                                 "(set --width/--height or the scene's [film] to match)")
    if np.any(pixels < 0.0):
        raise ImageError(str(p), f"target has {int(np.count_nonzero(pixels < 0))} negative values")
    return Target(str(p), pixels.astype(np.float32))


def load_mask(path: str | Path, width: int, height: int) -> np.ndarray:
    """A per-pixel weight (H, W) in [0, 1] from an EXR (its Y, A, or R channel, in that order
    of preference) or an 8-bit PNG (grey or RGB, divided by 255). Zero pixels are ignored."""
    p = Path(path)
    if p.suffix.lower() == ".png":
        mask = _read_png_mask(p)
    else:
        ch = read_exr_channels(p)
        name = next((c for c in ("Y", "A", "R") if c in ch), None)
        if name is None:
            raise ImageError(str(p), f"mask needs a Y, A or R channel (found: {', '.join(sorted(ch))})")
        mask = ch[name]
    h, w = mask.shape
    if (w, h) != (width, height):
        raise ImageError(str(p), f"mask is {w}x{h} but the fit renders {width}x{height}")
    if np.any(mask < 0.0) or np.any(mask > 1.0):
        raise ImageError(str(p), "mask values must lie in [0, 1]")
    if not np.any(mask > 0.0):
        raise ImageError(str(p), "mask is zero everywhere: nothing to fit")
    return mask.astype(np.float32)


def _read_png_mask(p: Path) -> np.ndarray:
    try:
        import matplotlib.image as mpimg

        img = np.asarray(mpimg.imread(p))
    except FileNotFoundError:
        raise ImageError(str(p), "file not found") from None
    except ImportError:
        raise ImageError(str(p), "reading a PNG mask needs matplotlib; give an EXR mask instead") from None
    except Exception as e:  # a corrupt PNG: the decoder's own message, on one line
        raise ImageError(str(p), f"unreadable PNG: {' '.join(str(e).split())}") from None
    if img.ndim == 3:
        img = img[..., 0]
    img = img.astype(np.float32)
    return img / 255.0 if img.max() > 1.0 else img


def parse_assignments(items: list[str], flag: str) -> dict[str, str]:
    """``["red_glass.ior=1.4", ...]`` -> {"red_glass.ior": "1.4"}."""
    out: dict[str, str] = {}
    for item in items:
        name, eq, value = item.partition("=")
        if not eq or not name or not value:
            raise UsageError(f"{flag} {item!r}: expected MATERIAL.FIELD=VALUE")
        out[name.strip()] = value.strip()
    return out


def _numbers(text: str, flag: str, name: str) -> list[float]:
    try:
        vals = [float(x) for x in text.replace(",", " ").split()]
    except ValueError:
        raise UsageError(f"{flag} {name}: expected numbers, got {text!r}") from None
    if not vals or not all(math.isfinite(v) for v in vals):
        raise UsageError(f"{flag} {name}: expected finite numbers, got {text!r}")
    return vals


def parse_ranges(items: list[str], params: list[Param]) -> dict[int, tuple[float, float]]:
    """``--range red_glass.ior=1.3,2.0`` -> {entry index: (lo, hi)} (a colour's range applies to
    each of its channels). A range must lie inside the field's physical one."""
    by_name = {p.name: p for p in params}
    starts = np.cumsum([0] + [p.size for p in params])
    out: dict[int, tuple[float, float]] = {}
    for name, text in parse_assignments(items, "--range").items():
        if name not in by_name:
            raise UsageError(f"--range {name}: not a fitted parameter (fitted: {', '.join(by_name)})")
        p = by_name[name]
        vals = _numbers(text, "--range", name)
        if len(vals) != 2 or not vals[0] < vals[1]:
            raise UsageError(f"--range {name}: expected LO,HI with LO < HI, got {text!r}")
        plo, phi = DEFAULT_RANGES[p.field]
        if vals[0] < plo or vals[1] > phi:
            raise UsageError(f"--range {name}: must lie inside the physical range [{plo:g}, {phi:g}]")
        k = params.index(p)
        for i in range(starts[k], starts[k + 1]):
            out[int(i)] = (vals[0], vals[1])
    return out


def parse_inits(items: list[str], params: list[Param]) -> dict[str, list[float]]:
    """``--init red_glass.ior=1.4 --init red_glass.Kt=0.5,0.5,0.5`` (a colour takes 1 or 3 numbers)."""
    by_name = {p.name: p for p in params}
    out: dict[str, list[float]] = {}
    for name, text in parse_assignments(items, "--init").items():
        if name not in by_name:
            raise UsageError(f"--init {name}: not a fitted parameter (fitted: {', '.join(by_name)})")
        vals = _numbers(text, "--init", name)
        size = by_name[name].size
        if len(vals) == 1 and size == 3:
            vals = vals * 3
        if len(vals) != size:
            raise UsageError(f"--init {name}: expected {size} number(s), got {len(vals)}")
        out[name] = vals
    return out
