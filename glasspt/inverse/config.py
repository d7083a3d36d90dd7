"""Every setting of a fit, in one typed object, with its default and the reason for it."""

from __future__ import annotations

from dataclasses import dataclass, fields

from ..errors import UsageError
from .inputs import ENCODINGS, normal_saturation


@dataclass(frozen=True)
class FitConfig:
    """Settings of :func:`glasspt.fit` (CLI flag in brackets). Sample counts are per pixel.

    The loop (:mod:`glasspt.inverse.loop`):

    - ``step_paths`` (``--step-paths``, 600,000): paths of one step's residual render, spread
      over its pixels. It sets the cost of a step whatever the object's size on screen; 600k
      paths is about 2,000 spp over scene1's red sphere, where the residuals' render noise and
      the target's are of one order.
    - ``max_pixels`` (``--max-pixels``, 512): pixels a step renders. An object covering more is
      drawn as a fresh stratified subset each step. At a fixed path count the render noise of a
      step does not depend on how many pixels share it, while the target's noise and the
      model's pixel-to-pixel misfit fall with more pixels; what limits the count is the spp
      left for each pixel's difference column (ior), whose attenuation grows as its spp falls.
    - ``jacobian_fraction`` (``--jacobian-fraction``, 1/4): Jacobian spp as a share of the
      residuals'. A step is A^-1 J^T r: r's noise enters first order, a column's own noise e
      only through e^T r (relative variance |e|^2 / |J|^2), so samples go to the residuals.
    - ``burn_in`` (3), ``settle`` (2), ``average`` (``--average``, 10): averaging starts after
      at least ``burn_in`` steps once ``settle`` steps in a row were full Gauss-Newton steps;
      the estimate pools the next ``average`` steps' renders (:mod:`glasspt.inverse.errors`;
      its render noise falls as 1 / average). ``max_steps`` (``--max-steps``, 20) bounds the loop.
    - ``ramp`` (3): the first steps render at 1/8, 1/4, 1/2 of ``step_paths`` (far from the
      solution a step needs direction, not precision).
    - ``max_step`` (1.0): the largest move of any entry in one step, in units of its step scale
      (:data:`glasspt.inverse.coords.STEP_SCALE`: 0.05 in ior, 0.5 in sigma = -log Kt).
    - ``ior_step`` (0.01): the forward-difference step of ior's Jacobian column.

    The global step (:mod:`glasspt.inverse.basin`), for every free ior:

    - ``scan_points`` (``--scan-points``, 24): candidates over the ior range at the coarsest
      level (0.083 apart over (1, 3)); each finer level scans 9 across the best one's
      neighbours, to 0.01 apart at the finest.
    - ``scan_block`` (8): the coarsest level compares residuals summed over blocks of this
      many pixels a side (a loss that is wide and smooth in ior); each level halves it, to 1.
    - ``scan_spp`` (``--scan-spp``, 32) and ``scan_max_spp`` (``--scan-max-spp``, 256): a level
      that tells basins apart starts at ``scan_spp`` and doubles its samples until every
      candidate outside the best one's basin lies more than ``scan_z`` (3) of its own margin's
      noise above it, measured from two independent renders; at ``scan_max_spp`` it
      goes on, and the next level searches every candidate the noise left plausible.
    - ``global_step`` (``--no-global-step`` turns it off): an ior given with ``--init`` is
      where the search starts, not a reason to skip it.

    Gains (``--fit-gain``): ``gain_context`` (256): without a mask, each view's fitted pixels
    gain up to this many that no fitted material reaches (drawn evenly over the rest of the
    film): their residuals depend on the view's gain alone and tie it to the known scene, so
    that it is not traded against the absorption.

    Pixels and weights: ``roi_threshold`` (``--roi-threshold``, 0.5) and ``pilot_spp`` (32):
    without a mask, the fitted pixels are those where at least that share of the pilot paths
    reach a fitted material. ``weighted`` (``--unweighted`` turns it off): each residual is
    weighted by the inverse of its render variance, from ``weight_renders`` (16) renders of
    ``weight_spp`` (64) at the loop's start (on scene1 it divides Kt's least standard error
    by 1.8 at equal spp). ``seed`` (``--seed``, 0): every render's seed is a named stream of it
    (:mod:`glasspt.inverse.seeds`).

    The target (:mod:`glasspt.inverse.inputs`): ``target_encoding`` (``--target-encoding``,
    ``"auto"``): how a target file's values map to linear light, ``"linear"``, ``"srgb"`` (the
    IEC 61966-2-1 curve), or ``"auto"``: sRGB for integer files (PNG, 8/16-bit TIFF), linear
    for float ones (EXR, float TIFF), the usual convention (a linear integer export, e.g. a
    raw converter's linear 16-bit TIFF, needs ``"linear"``). ``saturation``
    (``--saturation``, None): pixels where some channel's stored value (integer codes divided
    by the top code, float values as stored) is at least this are left out of the fit, since a
    clipped pixel's true value is unknown; None means 1.0 (the top code) for integer files and
    no threshold for float ones, ``"none"`` no threshold at all.
    """

    step_paths: int = 600_000
    max_pixels: int = 512
    jacobian_fraction: float = 0.25
    burn_in: int = 3
    settle: int = 2
    average: int = 10
    max_steps: int = 20
    ramp: int = 3
    max_step: float = 1.0
    ior_step: float = 0.01
    scan_points: int = 24
    scan_block: int = 8
    scan_spp: int = 32
    scan_max_spp: int = 256
    scan_z: float = 3.0
    global_step: bool = True
    gain_context: int = 256
    roi_threshold: float = 0.5
    pilot_spp: int = 32
    weighted: bool = True
    weight_renders: int = 16
    weight_spp: int = 64
    seed: int = 0
    target_encoding: str = "auto"
    saturation: float | str | None = None

    def __post_init__(self) -> None:
        flag = lambda name: "--" + name.replace("_", "-")  # noqa: E731
        if self.target_encoding not in ENCODINGS:
            raise UsageError(f"--target-encoding: expected one of {', '.join(ENCODINGS)}, "
                             f"got {self.target_encoding!r}")
        object.__setattr__(self, "saturation", normal_saturation(self.saturation))  # "0.9" -> 0.9
        for f in fields(self):
            v = getattr(self, f.name)
            if f.name in ("target_encoding", "saturation") or f.type in ("bool", "str") \
                    or isinstance(v, (bool, str)):
                continue
            if not isinstance(v, (int, float)) or v != v:
                raise UsageError(f"{flag(f.name)}: expected a number, got {v!r}")
        positive = ("step_paths", "max_pixels", "average", "max_steps", "max_step", "ior_step", "scan_points",
                    "scan_block", "scan_spp", "scan_max_spp", "scan_z", "pilot_spp", "weight_spp")
        for name in positive:
            if not getattr(self, name) > 0:
                raise UsageError(f"{flag(name)}: expected a positive number, got {getattr(self, name)}")
        for name in ("burn_in", "settle", "ramp", "seed", "gain_context"):
            if getattr(self, name) < 0:
                raise UsageError(f"{flag(name)}: expected a non-negative integer, got {getattr(self, name)}")
        if not 0.0 < self.jacobian_fraction <= 1.0:
            raise UsageError(f"--jacobian-fraction: expected a fraction in (0, 1], got {self.jacobian_fraction}")
        if not 0.0 < self.roi_threshold <= 1.0:
            raise UsageError(f"--roi-threshold: expected a fraction in (0, 1], got {self.roi_threshold}")
        if self.weighted and self.weight_renders < 2:
            raise UsageError(f"--weight-renders: expected at least 2 (a variance), got {self.weight_renders}")
        if self.scan_max_spp < self.scan_spp:
            raise UsageError(f"--scan-max-spp: {self.scan_max_spp} is below --scan-spp {self.scan_spp}")
        if self.max_steps < self.burn_in + self.average:
            raise UsageError(f"--max-steps: {self.max_steps} leaves no room for {self.burn_in} burn-in and "
                             f"{self.average} averaged steps")
