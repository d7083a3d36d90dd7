"""Autodiff derivatives of a render against central finite differences (``glasspt gradcheck``).

For each parameter entry theta_k (a scalar field, or one channel of a colour):

- the autodiff derivative of the image, by forward mode (``jax.jvp``) through the fixed-length
  path loop: the estimator glasspt differentiates everywhere, lobe weights and light choices
  detached (stop-gradient);
- the central difference (img(theta + h e_k) - img(theta - h e_k)) / 2h of the *same* estimator
  under common random numbers: the same seed, light choices made with the base materials, every
  vertex's lobe weights frozen at the values the base point's path used (what the derivative
  holds fixed), and no Russian roulette.

Where a sample path keeps its discrete structure between the renders, the estimator is then a
smooth function of theta and the two must agree. Where it does not (a ray hits another surface
as ior bends it: the edges seen through glass; refraction turns into total internal
reflection; a sampled direction falls below the surface; a light sample starts or stops
counting; another tangent frame maps the random numbers), the finite difference sees a jump
that the derivative of the estimator lacks by design (the edge term of a boundary integral).
Those pixels are found by hashing every path's discrete outcomes (``Renderer.signatures``) at
theta + {-2h, -h, h, 2h} and comparing with the base point; they are counted, reported, and left
out of the comparison.

Tolerance, per pixel value: rounding plus truncation plus ``REL`` (1e-3) of the larger value.
Each image value has a rounding error of about ``ROUND * eps * |img|``, eps = 2^-24 and
ROUND = 64 allowing for the sums over a path and its samples, so the difference carries
``ROUND * eps * (|img+| + |img-|) / 2h``. A central difference errs by c h^2; the difference
with step 2h errs by 4 c h^2, so |fd(2h) - fd(h)| / 3 estimates the truncation error. For the
loss ``L = 0.5 * mean(img^2)`` over the compared pixels, rounding errors add in quadrature and
the truncation estimate comes from the loss's own two differences.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass, field

import jax
import jax.numpy as jnp
import numpy as np

from .errors import UsageError
from .params import entry_names, get_vector, parse_params, set_vector, vector_size

EPS32 = 2.0**-24
ROUND = 64.0
REL = 1e-3


@dataclass
class EntryResult:
    name: str
    value: float
    step: float
    loss_ad: float
    loss_fd: float
    loss_tol: float
    pixels_agree: int  # pixel values (pixel, channel) that agree, among the smooth pixels
    pixels: int  # pixel values compared: those of the smooth pixels
    changed_pixels: int  # pixels where some sample path changed its discrete structure
    total_pixels: int
    loss_ad_all: float  # the loss derivatives over every pixel, changed ones included
    loss_fd_all: float
    worst: list[tuple[int, int, int, float, float]] = field(default_factory=list)  # (y, x, c, ad, fd)

    @property
    def loss_ok(self) -> bool:
        return abs(self.loss_ad - self.loss_fd) <= self.loss_tol

    @property
    def pixel_fraction(self) -> float:
        return self.pixels_agree / self.pixels if self.pixels else 1.0


@dataclass
class GradcheckReport:
    entries: list[EntryResult]
    min_pixel_fraction: float

    @property
    def passed(self) -> bool:
        return all(e.loss_ok and e.pixel_fraction >= self.min_pixel_fraction for e in self.entries)


def image_function(renderer, params, spp: int, seed: int, frozen_w=None):
    """theta -> (H, W, 3) render, with light choices made with the base materials and, given
    ``frozen_w`` (:meth:`Renderer.lobe_weights`), every vertex's lobe weights held fixed."""
    base = renderer.materials

    def f(theta):
        return renderer.render_jax(set_vector(base, params, theta), spp, seed, select=base,
                                   frozen_w=frozen_w)

    return f, get_vector(base, params)


def default_step(value: float, field_name: str) -> float:
    """Central-difference step: relative 1e-3 for ior and alpha, absolute 1e-3 for colours."""
    if field_name in ("ior", "alpha"):
        return 1e-3 * max(1.0, abs(value))
    return 1e-3


def compare_entry(name: str, value: float, h: float, img0: np.ndarray, ad: np.ndarray,
                  plus: np.ndarray, minus: np.ndarray, plus2: np.ndarray, minus2: np.ndarray,
                  changed: np.ndarray) -> EntryResult:
    """Compare the autodiff image derivative ``ad`` (H, W, 3) with the central difference of
    ``plus`` and ``minus`` (renders at value +- h), on the pixels not in ``changed`` (H, W).
    ``plus2`` and ``minus2`` are the renders at +- 2h, whose central difference estimates the
    truncation error."""
    fd = (plus - minus) / (2.0 * h)
    fd_2h = (plus2 - minus2) / (4.0 * h)
    round_err = ROUND * EPS32 * (np.abs(plus) + np.abs(minus)) / (2.0 * h)
    # Central differences err by c h^2: fd_2h - fd = 3 c h^2, so fd's own error is a third of it.
    trunc_err = np.abs(fd_2h - fd) / 3.0
    tol = round_err + trunc_err + REL * np.maximum(np.abs(ad), np.abs(fd))
    smooth = np.broadcast_to(~changed[..., None], ad.shape)
    agree = (np.abs(ad - fd) <= tol) & smooth
    loss_fd_px = (0.5 * plus**2 - 0.5 * minus**2) / (2.0 * h)
    loss_fd_2h_px = (0.5 * plus2**2 - 0.5 * minus2**2) / (4.0 * h)
    loss_ad = float(np.sum(np.where(smooth, img0 * ad, 0.0)) / img0.size)
    loss_fd = float(np.sum(np.where(smooth, loss_fd_px, 0.0)) / img0.size)
    loss_fd_2h = float(np.sum(np.where(smooth, loss_fd_2h_px, 0.0)) / img0.size)
    # Rounding errors of different pixels are independent: they add in quadrature in the mean.
    # Truncation errors are not: the loss's own is estimated from its two steps, as per pixel.
    loss_round = float(np.sqrt(np.sum(np.where(smooth, img0 * round_err, 0.0) ** 2)) / img0.size)
    loss_trunc = abs(loss_fd_2h - loss_fd) / 3.0
    loss_tol = loss_round + loss_trunc + REL * max(abs(loss_ad), abs(loss_fd))
    excess = np.where(smooth, np.abs(ad - fd) - tol, -np.inf)
    bad = np.argsort(-excess, axis=None)[:5]
    w = img0.shape[1]
    worst = [(int(i // (w * 3)), int(i // 3 % w), int(i % 3), float(ad.flat[i]), float(fd.flat[i]))
             for i in bad if excess.flat[i] > 0.0]
    return EntryResult(name, value, h, loss_ad, loss_fd, loss_tol, int(agree.sum()), int(smooth.sum()),
                       int(changed.sum()), int(changed.size), float(np.mean(img0 * ad)),
                       float(np.mean(loss_fd_px)), worst)


def run_gradcheck(scene, names: list[str], width=None, height=None, spp: int = 4, seed: int = 0,
                  max_depth=None, backend=None, min_pixel_fraction: float = 0.99,
                  progress=None) -> GradcheckReport:
    """Check every entry of the parameters ``names`` (e.g. ``["glass.ior", "glass.Kt"]``).

    Pixels where a sample path's discrete structure differs between the base point and either
    finite-difference render (:meth:`Renderer.signatures`) are counted and left out of the
    comparison: the autodiff estimator's derivative does not include their jumps by design.
    """
    from .integrator.render import Renderer

    params = parse_params(names, scene.materials)
    depth = scene.settings.max_depth if max_depth is None else max_depth
    r = Renderer(scene, width=width, height=height, max_depth=depth, backend=backend,
                 rr_depth=depth + 1, lanes=0)
    base = r.materials
    frozen = r.lobe_weights(base, spp, seed, select=base)
    f, theta0 = image_function(r, params, spp, seed, frozen)
    ad_f, _ = image_function(r, params, spp, seed)

    def sig(theta):
        return r.signatures(set_vector(base, params, theta), spp, seed, select=base, frozen_w=frozen)

    img0 = np.asarray(f(theta0), np.float64)
    sig0 = sig(theta0)
    n = vector_size(params)
    labels = entry_names(params)
    fields = [p.field for p in params for _ in range(p.size)]
    results = []
    for k in range(n):
        e = jnp.zeros(n, jnp.float32).at[k].set(1.0)
        _, tangent = jax.jvp(ad_f, (theta0,), (e,))
        ad = np.asarray(tangent, np.float64)
        value = float(theta0[k])
        h = default_step(value, fields[k])
        plus = np.asarray(f(theta0 + h * e), np.float64)
        minus = np.asarray(f(theta0 - h * e), np.float64)
        plus2 = np.asarray(f(theta0 + 2 * h * e), np.float64)
        minus2 = np.asarray(f(theta0 - 2 * h * e), np.float64)
        changed = np.zeros(sig0.shape, bool)
        for step in (-2 * h, -h, h, 2 * h):
            changed |= sig(theta0 + step * e) != sig0
        results.append(compare_entry(labels[k], value, h, img0, ad, plus, minus, plus2, minus2, changed))
        if progress is not None:
            progress(k + 1, n)
    return GradcheckReport(results, min_pixel_fraction)


def add_gradcheck_parser(sub) -> None:
    g = sub.add_parser("gradcheck", help="autodiff derivatives against central finite differences")
    g.add_argument("scene", help="scene file (TOML)")
    g.add_argument("--param", action="append", required=True, metavar="MATERIAL.FIELD",
                   help="a material parameter to check (repeat for several), e.g. red_glass.ior")
    g.add_argument("--width", type=int, default=32)
    g.add_argument("--height", type=int, default=32)
    g.add_argument("--spp", type=int, default=4)
    g.add_argument("--seed", type=int, default=0)
    g.add_argument("--max-depth", type=int)
    g.add_argument("--min-pixels", type=float, default=0.99,
                   help="fraction of pixel values that must agree (default 0.99)")
    g.set_defaults(func=cmd_gradcheck)


def cmd_gradcheck(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from .api import load_scene

    for flag, v in (("--width", args.width), ("--height", args.height), ("--spp", args.spp)):
        if v <= 0:
            raise UsageError(f"{flag}: expected a positive integer, got {v}")
    if not 0.0 < args.min_pixels <= 1.0:
        raise UsageError(f"--min-pixels: expected a fraction in (0, 1], got {args.min_pixels}")
    scene = load_scene(args.scene)
    parse_params(args.param, scene.materials)  # report bad names before any work
    bar = tqdm(total=0, desc="gradcheck", unit="entry", file=sys.stderr, leave=False)

    def progress(done, total):
        bar.total = total
        bar.update(done - bar.n)

    try:
        rep = run_gradcheck(scene, args.param, args.width, args.height, args.spp, args.seed,
                            args.max_depth, min_pixel_fraction=args.min_pixels, progress=progress)
    finally:
        bar.close()
    print(f"{'parameter':<24} {'value':>9} {'step':>8} {'dL autodiff':>13} {'dL finite diff':>14} "
          f"{'tol':>9} {'loss':>5} {'structure changed':>18} {'pixels agree':>13}")
    for e in rep.entries:
        changed = f"{e.changed_pixels} ({100 * e.changed_pixels / e.total_pixels:.1f}%)"
        print(f"{e.name:<24} {e.value:>9.4g} {e.step:>8.1e} {e.loss_ad:>13.6g} {e.loss_fd:>14.6g} "
              f"{e.loss_tol:>9.2g} {'ok' if e.loss_ok else 'FAIL':>5} {changed:>18} "
              f"{100 * e.pixel_fraction:>12.2f}%")
        for y, x, c, a, f in e.worst[:3]:
            print(f"    worst pixel (y={y}, x={x}, channel {c}): autodiff {a:.5g}, finite diff {f:.5g}")
    print("dL is over the pixels whose sample paths kept their discrete structure; over all pixels "
          "(the changed ones include jumps autodiff does not see):")
    for e in rep.entries:
        print(f"    {e.name:<24} autodiff {e.loss_ad_all:.6g}, finite diff {e.loss_fd_all:.6g}")
    verdict = "PASS" if rep.passed else "FAIL"
    print(f"{verdict}: loss derivatives within tolerance and >= {100 * rep.min_pixel_fraction:.1f}% of "
          f"pixel values agreeing, for every parameter" if rep.passed else
          f"{verdict}: see the rows marked FAIL or below {100 * rep.min_pixel_fraction:.1f}% agreement")
    return 0 if rep.passed else 1
