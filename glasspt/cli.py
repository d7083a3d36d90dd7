"""Command line: ``glasspt render | bench | gradcheck | fit``.

Every error a user can cause (a bad scene, a bad argument, an unreadable image) is printed as one
line ``glasspt: error: ...`` on stderr with exit code 2, never as a traceback.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from .errors import GlassptError, UsageError


def _positive_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}") from None
    if v <= 0:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {v}")
    return v


def _nonneg_int(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a non-negative integer, got {text!r}") from None
    if v < 0:
        raise argparse.ArgumentTypeError(f"expected a non-negative integer, got {v}")
    return v


def _add_film_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--width", type=_positive_int, help="film width in pixels (default: the scene's)")
    p.add_argument("--height", type=_positive_int, help="film height in pixels (default: the scene's)")
    p.add_argument("--spp", type=_positive_int, help="samples per pixel (default: the scene's)")
    p.add_argument("--seed", type=_nonneg_int, help="random seed (default: the scene's)")
    p.add_argument("--max-depth", type=_nonneg_int, help="maximum number of bounces")
    p.add_argument("--backend", choices=("auto", "brute", "embree", "bvh"), help="mesh intersection backend")


def _progress_bar(total: int, desc: str):
    from tqdm import tqdm

    bar = tqdm(total=total, desc=desc, unit="spp", file=sys.stderr, leave=False, dynamic_ncols=True)

    def update(done: int, _total: int) -> None:
        bar.update(done - bar.n)

    return bar, update


def cmd_render(args: argparse.Namespace) -> int:
    from .api import load_scene
    from .integrator.render import Renderer
    from .io import write_exr, write_png

    scene = load_scene(args.scene)
    out = Path(args.output) if args.output else Path("out") / (Path(args.scene).stem + ".exr")
    if out.suffix.lower() != ".exr":
        raise UsageError(f"-o/--output: expected a path ending in .exr, got {str(out)!r}")
    spp = args.spp or scene.settings.spp
    seed = scene.settings.seed if args.seed is None else args.seed
    r = Renderer(scene, width=args.width, height=args.height, max_depth=args.max_depth,
                 mis=args.mis, backend=args.backend)
    bar, update = _progress_bar(spp, f"render {Path(args.scene).name}")
    try:
        img, stats = r.render(spp, seed, progress=update)
    finally:
        bar.close()
    out.parent.mkdir(parents=True, exist_ok=True)
    meta = {"glasspt_scene": str(args.scene), "glasspt_spp": str(spp), "glasspt_seed": str(seed)}
    write_exr(out, img, extra_header=meta)
    png = out.with_suffix(".png")
    write_png(png, img, exposure=args.exposure)
    print(
        f"wrote {out} and {png}: {r.width}x{r.height}, {spp} spp, backend {r.backend_name}; "
        f"compile {stats.compile_s:.1f} s, render {stats.render_s:.2f} s, "
        f"{stats.samples_per_s:,.0f} samples/s"
    )
    return 0


def cmd_bench(args: argparse.Namespace) -> int:
    from .bench import run_bench

    run_bench(args)
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="glasspt", description="Differentiable path tracing of glass in JAX.")
    sub = p.add_subparsers(dest="command", required=True)

    r = sub.add_parser("render", help="render a scene to EXR + PNG preview")
    r.add_argument("scene", help="scene file (TOML)")
    r.add_argument("-o", "--output", help="output EXR path (default out/SCENE.exr); the PNG goes beside it")
    _add_film_args(r)
    r.add_argument("--mis", choices=("power", "balance", "nee", "bsdf"), help="light transport strategy")
    r.add_argument("--exposure", type=float, default=0.0, help="PNG preview exposure in stops")
    r.set_defaults(func=cmd_render)

    b = sub.add_parser("bench", help="samples/s, compile time and peak memory per mesh backend")
    b.add_argument("scene", help="scene file (TOML)")
    _add_film_args(b)
    b.add_argument("--backends", default="all", help="comma-separated backends, or 'all' (default)")
    b.add_argument("--repeats", type=_positive_int, default=3, help="timed renders per backend (best is kept)")
    b.set_defaults(func=cmd_bench)

    from .gradcheck import add_gradcheck_parser

    add_gradcheck_parser(sub)
    from .inverse.cli import add_fit_parser

    add_fit_parser(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except GlassptError as e:
        print(f"glasspt: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("glasspt: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
