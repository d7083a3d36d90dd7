"""The views of a fit: each a camera with its own target image (and mask), sharing the materials.

A fit of one photograph has one view, the scene's camera. Several photographs of the same
object from other places constrain the same materials through other paths; each view is a
camera, a target and an optional mask, and (with ``fit_gain``) its own per-channel gain.
Every view renders at the scene's film size.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..errors import UsageError
from ..scene.types import Camera, Scene

SCENE_VIEW = "scene"  # the name of the view through the scene file's own camera


@dataclass(frozen=True)
class View:
    """One view: ``camera`` (a :class:`~glasspt.scene.Camera`, a camera file with a
    ``[camera]`` table as in a scene file, or None for the scene's camera), ``target`` (an
    image path or an (H, W, 3) / (H, W, 1) linear array) and ``mask`` (a path, ``"alpha"``
    for the target's alpha channel, an (H, W) array in [0, 1], or None). ``name`` labels the
    view's gain entries (default: the camera file's stem, or ``scene``)."""

    camera: Camera | str | Path | None
    target: str | Path | np.ndarray
    mask: str | Path | np.ndarray | None = None
    name: str | None = None


def parse_view(text: str) -> View:
    """``CAMERA.toml:TARGET[:MASK]`` (the ``--view`` option) as a :class:`View`."""
    parts = text.split(":")
    if len(parts) not in (2, 3) or not all(parts):
        raise UsageError(f"--view {text!r}: expected CAMERA.toml:TARGET or CAMERA.toml:TARGET:MASK")
    return View(parts[0], parts[1], parts[2] if len(parts) == 3 else None)


def resolve_cameras(views: list[View], scene: Scene) -> tuple[list[Camera], list[str]]:
    """Each view's camera (files read, one-line errors naming the file) and a distinct name."""
    from ..scene.loader import load_camera

    cameras: list[Camera] = []
    names: list[str] = []
    for v in views:
        if v.camera is None:
            cameras.append(scene.camera)
            base = v.name or SCENE_VIEW
        elif isinstance(v.camera, Camera):
            cameras.append(v.camera)
            base = v.name or f"view{len(names)}"
        else:
            cameras.append(load_camera(v.camera, scene.film))
            base = v.name or Path(v.camera).stem
        name, k = base, 2
        while name in names:
            name, k = f"{base}_{k}", k + 1
        names.append(name)
    return cameras, names


def check_sizes(cameras: list[Camera], names: list[str], width: int, height: int) -> None:
    """A calibrated view camera must have the aspect ratio of the film the fit renders (its
    intrinsics are rescaled to that film, as for a resampled photograph)."""
    for cam, name in zip(cameras, names, strict=True):
        if cam.calibrated and cam.width is not None and cam.height is not None \
                and abs(cam.width * height - cam.height * width) > 0:
            raise UsageError(f"view {name}: its camera is calibrated for {cam.width}x{cam.height} images but the "
                             f"fit renders {width}x{height} (another aspect ratio; give the target at the camera's "
                             "size, or --width/--height in its proportions)")


def gain_names(view_names: list[str]) -> list[str]:
    """Entry names of the views' gains: ``gain[c]`` for one view, ``NAME.gain[c]`` for several."""
    if len(view_names) == 1:
        return [f"gain[{c}]" for c in range(3)]
    return [f"{n}.gain[{c}]" for n in view_names for c in range(3)]
