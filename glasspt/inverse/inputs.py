"""Reading and checking what a fit is given: the target image, the mask, initial values, ranges.

A target or mask file is any image :func:`glasspt.io.image.read_image` reads (EXR, PNG, TIFF)
at its full depth. Every problem is a one-line :class:`~glasspt.errors.ImageError` (naming the
file) or :class:`~glasspt.errors.UsageError` (naming the option).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..errors import ImageError, UsageError
from ..io.image import ImageData, read_image
from ..io.srgb import srgb_decode
from ..params import Param
from .bounds import DEFAULT_RANGES

ENCODINGS = ("auto", "linear", "srgb")
ALPHA_MASK = "alpha"  # --mask alpha: the target's own alpha channel


@dataclass
class Target:
    """A target image: ``pixels`` (H, W, C) linear float32 with C = 3 (RGB) or 1 (luminance Y),
    decoded from the file's ``encoding`` (``"linear"`` or ``"srgb"``); ``alpha`` (H, W) in the
    file's own units (never decoded) or None; ``saturated`` (H, W) bool: some channel's stored
    value reached ``saturation`` (None: no threshold, nothing saturated); ``sample_format`` the
    file's (``"uint16"``, ``"float32"``, ...)."""

    path: str
    pixels: np.ndarray
    alpha: np.ndarray | None = None
    saturated: np.ndarray = field(default_factory=lambda: np.zeros((0, 0), bool))
    encoding: str = "linear"
    saturation: float | None = None
    sample_format: str = "float32"

    def __post_init__(self) -> None:
        if self.saturated.size == 0:
            self.saturated = np.zeros(self.pixels.shape[:2], bool)

    @property
    def luminance_only(self) -> bool:
        return self.pixels.shape[-1] == 1


def normal_saturation(saturation: float | str | None) -> float | str | None:
    """``saturation`` checked: None (the format's default), ``"none"`` (no threshold), or a
    positive finite float (a number or its text); anything else is a one-line UsageError."""
    if saturation is None:
        return None
    value: object = saturation
    if isinstance(value, str):
        if value.strip().lower() == "none":
            return "none"
        try:
            value = float(value)
        except ValueError:
            value = None
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.floating, np.integer)) \
            or not (value > 0 and math.isfinite(value)):
        raise UsageError(f"--saturation: expected a positive number or 'none', got {saturation!r}")
    return float(value)


def saturation_threshold(saturation: float | str | None, integer: bool) -> float | None:
    """The threshold a stored value saturates at: ``saturation`` when it is a number, none for
    ``"none"``, and by default 1.0 (the top code) for integer samples, none for float ones."""
    value = normal_saturation(saturation)
    if value is None:
        return 1.0 if integer else None
    return None if value == "none" else float(value)


def _encoding_of(encoding: str, integer: bool) -> str:
    if encoding not in ENCODINGS:
        raise UsageError(f"--target-encoding: expected one of {', '.join(ENCODINGS)}, got {encoding!r}")
    if encoding == "auto":
        return "srgb" if integer else "linear"
    return encoding


def make_target(path: str, stored: np.ndarray, alpha: np.ndarray | None, sample_format: str, integer: bool,
                encoding: str = "auto", saturation: float | str | None = None) -> Target:
    """A :class:`Target` from its stored values ``stored`` (H, W, C) (integer formats divided by
    their top code): saturated where any channel's stored value is >= the threshold
    (:func:`saturation_threshold`), then decoded from ``encoding`` (``"auto"``: sRGB for integer
    formats, linear for float ones) to linear light."""
    enc = _encoding_of(encoding, integer)
    thr = saturation_threshold(saturation, integer)
    saturated = np.any(stored >= thr, axis=-1) if thr is not None else np.zeros(stored.shape[:2], bool)
    linear = srgb_decode(stored).astype(np.float32) if enc == "srgb" else stored.astype(np.float32)
    return Target(path, linear, alpha, saturated, enc, thr, sample_format)


def load_target(path: str | Path, width: int, height: int, encoding: str = "auto",
                saturation: float | str | None = None) -> Target:
    """Read a target image of exactly ``width`` x ``height`` pixels: any file
    :func:`~glasspt.io.image.read_image` reads (EXR, PNG, TIFF; RGB or grey, with or without
    alpha), finite everywhere; negative values are kept (the residuals are linear in them).
    ``encoding`` and ``saturation`` as in :func:`make_target`."""
    p = Path(path)
    img = read_image(p)
    w, h = img.size
    if (w, h) != (width, height):
        raise ImageError(str(p), f"target is {w}x{h} but the fit renders {width}x{height} "
                                 "(set --width/--height or the scene's [film] to match)")
    return make_target(str(p), img.pixels, img.alpha, img.sample_format, img.is_integer, encoding, saturation)


def target_from_array(target, width: int, height: int, encoding: str = "auto",
                      saturation: float | str | None = None) -> Target:
    """A target given as an (H, W, 3), (H, W, 1) or (H, W) array: float samples (linear unless
    ``encoding`` says ``"srgb"``; no saturation unless ``saturation`` is given), finite,
    negative values kept as :func:`load_target` keeps them."""
    a = np.asarray(target, np.float32)
    a = a[..., None] if a.ndim == 2 else a
    if a.ndim != 3 or a.shape[-1] not in (1, 3) or a.shape[:2] != (height, width):
        raise UsageError(f"target: expected a ({height}, {width}, 3) or ({height}, {width}, 1) array, "
                         f"got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise UsageError(f"target: {int(np.count_nonzero(~np.isfinite(a)))} NaN/Inf values")
    return make_target("<array>", a, None, "float32", False, encoding, saturation)


def target_of(target, width: int, height: int, encoding: str = "auto",
              saturation: float | str | None = None) -> Target:
    """:func:`load_target` for a path, :func:`target_from_array` for anything else."""
    load = load_target if isinstance(target, (str, Path)) else target_from_array
    return load(target, width, height, encoding, saturation)


def drop_saturated(target: Target, ids: np.ndarray) -> tuple[np.ndarray, int]:
    """The flat pixel ids ``ids`` less the target's saturated pixels, and how many were left
    out; a one-line error if that leaves none."""
    keep = ~target.saturated.reshape(-1)[ids]
    left_out = int(ids.size - np.count_nonzero(keep))
    if ids.size and left_out == ids.size:
        raise ImageError(target.path, f"all {ids.size} candidate pixels are saturated (a stored value >= "
                                      f"{target.saturation:g}): nothing to fit (--saturation none keeps them)")
    return ids[keep], left_out


def _check_mask(path: str, mask: np.ndarray, width: int, height: int, what: str = "mask") -> np.ndarray:
    h, w = mask.shape
    if (w, h) != (width, height):
        raise ImageError(path, f"{what} is {w}x{h} but the fit renders {width}x{height}")
    if np.any(mask < 0.0) or np.any(mask > 1.0):
        raise ImageError(path, f"{what} values must lie in [0, 1]")
    if not np.any(mask > 0.0):
        raise ImageError(path, f"{what} is zero everywhere: nothing to fit")
    return mask.astype(np.float32)


def mask_channel(img: ImageData) -> np.ndarray:
    """The weights a mask image holds: its alpha channel when it has one that is not opaque
    everywhere, else its first channel (grey, Y or R). Integer samples are divided by their top
    code; nothing is sRGB-decoded (a mask is a weight, not a colour)."""
    if img.alpha is not None and not np.all(img.alpha == 1.0):
        return img.alpha
    return img.pixels[:, :, 0]


def load_mask(path: str | Path, width: int, height: int) -> np.ndarray:
    """A per-pixel weight (H, W) in [0, 1] from any image :func:`~glasspt.io.image.read_image`
    reads (EXR, PNG, TIFF, at full depth), as :func:`mask_channel` takes it. Zero pixels are
    ignored."""
    p = Path(path)
    return _check_mask(str(p), mask_channel(read_image(p)), width, height)


def alpha_mask(target: Target, width: int, height: int) -> np.ndarray:
    """``--mask alpha``: the target's alpha channel as the mask (checked as :func:`load_mask`
    checks a mask file)."""
    if target.alpha is None:
        layout = "Y" if target.luminance_only else "RGB"
        raise ImageError(target.path, f"--mask alpha: the target has no alpha channel ({layout} only)")
    return _check_mask(target.path, target.alpha, width, height, what="the target's alpha (--mask alpha)")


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
