"""Autodiff derivatives of a render against central finite differences (``glasspt gradcheck``).

For each parameter entry theta_k (a scalar field, or one channel of a colour):

- the autodiff derivative of the image, by forward mode (``jax.jvp``) through the fixed-length
  path loop;
- the central difference (img(theta + h e_k) - img(theta - h e_k)) / 2h with common random
  numbers: the same seed, the same lobe and light choices (made with the base point's
  materials), and no Russian roulette, so that at fixed random numbers the estimator is a
  continuous function of theta except where a ray's hit changes surface.

Both are compared for the image loss ``L = 0.5 * mean(img^2)`` and per pixel. The tolerance
comes from float32 rounding and the step (for the loss, the pixels' independent rounding
errors add in quadrature). Each image value has a rounding error of about
``ROUND * eps * |img|``, where eps = 2^-24 and ROUND = 64 allows for the sums over a path and
its samples. Dividing by 2h, the difference carries ``ROUND * eps * (|img+| + |img-|) / 2h``. The
truncation error of a central difference is O(h^2), far smaller at the default step. A pixel
agrees when the two derivatives differ by less than that tolerance plus ``rel`` (1e-3) of the
larger one.

What the autodiff derivative misses, and so where they can disagree beyond tolerance: the
motion of edges seen through glass (or in a reflection) as ior changes. Directions are attached
(differentiable functions of ior and alpha), but a ray that changes which surface it hits
contributes a jump that only the finite difference sees. The report lists the worst pixels.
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
    pixels_agree: int
    pixels: int
    worst: list[tuple[int, int, int, float, float]] = field(default_factory=list)  # (y, x, c, ad, fd)

    @property
    def loss_ok(self) -> bool:
        return abs(self.loss_ad - self.loss_fd) <= self.loss_tol

    @property
    def pixel_fraction(self) -> float:
        return self.pixels_agree / self.pixels


@dataclass
class GradcheckReport:
    entries: list[EntryResult]
    min_pixel_fraction: float

    @property
    def passed(self) -> bool:
        return all(e.loss_ok and e.pixel_fraction >= self.min_pixel_fraction for e in self.entries)


def image_function(renderer, params, spp: int, seed: int):
    """theta -> (H, W, 3) render, with lobe and light choices fixed at the base materials."""
    base = renderer.materials

    def f(theta):
        return renderer.render_jax(set_vector(base, params, theta), spp, seed, select=base)

    return f, get_vector(base, params)


def default_step(value: float, field_name: str) -> float:
    """Central-difference step: relative 1e-3 for ior and alpha, absolute 1e-3 for colours."""
    if field_name in ("ior", "alpha"):
        return 1e-3 * max(1.0, abs(value))
    return 1e-3


def run_gradcheck(scene, names: list[str], width=None, height=None, spp: int = 4, seed: int = 0,
                  max_depth=None, backend=None, min_pixel_fraction: float = 0.99,
                  progress=None) -> GradcheckReport:
    from .integrator.render import Renderer

    params = parse_params(names, scene.materials)
    depth = scene.settings.max_depth if max_depth is None else max_depth
    r = Renderer(scene, width=width, height=height, max_depth=depth, backend=backend,
                 rr_depth=depth + 1, lanes=0)
    f, theta0 = image_function(r, params, spp, seed)
    img0 = np.asarray(f(theta0), np.float64)
    n = vector_size(params)
    labels = entry_names(params)
    fields = [p.field for p in params for _ in range(p.size)]
    results = []
    for k in range(n):
        e = jnp.zeros(n, jnp.float32).at[k].set(1.0)
        _, tangent = jax.jvp(f, (theta0,), (e,))
        ad = np.asarray(tangent, np.float64)
        value = float(theta0[k])
        h = default_step(value, fields[k])
        plus = np.asarray(f(theta0 + h * e), np.float64)
        minus = np.asarray(f(theta0 - h * e), np.float64)
        fd = (plus - minus) / (2.0 * h)
        round_err = ROUND * EPS32 * (np.abs(plus) + np.abs(minus)) / (2.0 * h)
        tol = round_err + REL * np.maximum(np.abs(ad), np.abs(fd))
        agree = np.abs(ad - fd) <= tol
        loss_ad = float(np.mean(img0 * ad))
        loss_fd = float((0.5 * np.mean(plus**2) - 0.5 * np.mean(minus**2)) / (2.0 * h))
        # Rounding errors of different pixels are independent: they add in quadrature in the mean.
        loss_round = float(np.sqrt(np.sum((img0 * round_err) ** 2)) / img0.size)
        loss_tol = loss_round + REL * max(abs(loss_ad), abs(loss_fd))
        bad = np.argsort(-(np.abs(ad - fd) - tol), axis=None)[:5]
        worst = [(int(i // (img0.shape[1] * 3)), int(i // 3 % img0.shape[1]), int(i % 3),
                  float(ad.flat[i]), float(fd.flat[i])) for i in bad if not agree.flat[i]]
        results.append(EntryResult(labels[k], value, h, loss_ad, loss_fd, loss_tol,
                                   int(agree.sum()), int(agree.size), worst))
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
          f"{'tol':>9} {'loss':>5} {'pixels agree':>13}")
    for e in rep.entries:
        print(f"{e.name:<24} {e.value:>9.4g} {e.step:>8.1e} {e.loss_ad:>13.6g} {e.loss_fd:>14.6g} "
              f"{e.loss_tol:>9.2g} {'ok' if e.loss_ok else 'FAIL':>5} {100 * e.pixel_fraction:>12.2f}%")
        for y, x, c, a, f in e.worst[:3]:
            print(f"    worst pixel (y={y}, x={x}, channel {c}): autodiff {a:.5g}, finite diff {f:.5g}")
    verdict = "PASS" if rep.passed else "FAIL"
    print(f"{verdict}: loss derivatives within tolerance and >= {100 * rep.min_pixel_fraction:.1f}% of "
          f"pixel values agreeing, for every parameter" if rep.passed else
          f"{verdict}: see the rows marked FAIL or below {100 * rep.min_pixel_fraction:.1f}% agreement")
    return 0 if rep.passed else 1
