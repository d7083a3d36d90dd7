"""``glasspt fit``: the command line of :func:`glasspt.fit`."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def add_fit_parser(sub) -> None:
    f = sub.add_parser("fit", help="recover material parameters (ior, Kt, ...) from a target EXR")
    f.add_argument("scene", help="scene file (TOML): the known scene, its materials the starting point")
    f.add_argument("--target", required=True, help="target image (EXR: RGB, RGBA or Y) of the scene's film size")
    f.add_argument("--fit", action="append", required=True, metavar="MATERIAL.FIELD",
                   help="a parameter to fit (repeat for several), e.g. red_glass.ior")
    f.add_argument("--init", action="append", default=[], metavar="MATERIAL.FIELD=VALUE",
                   help="initial value (a colour takes 1 or 3 comma-separated numbers); "
                        "an ior given here is not scanned")
    f.add_argument("--range", action="append", default=[], metavar="MATERIAL.FIELD=LO,HI",
                   help="search range (default: ior (1, 3), colours (0, 1))")
    f.add_argument("--mask", help="per-pixel weights in [0, 1] (EXR or PNG); default: the pixels "
                                  "whose paths reach the fitted materials")
    f.add_argument("--spp", type=int, default=32, help="samples per pixel of each fit render (default 32)")
    f.add_argument("--seed", type=int, default=0, help="random seed of the solve (default 0)")
    f.add_argument("--width", type=int, help="film width (default: the scene's)")
    f.add_argument("--height", type=int, help="film height (default: the scene's)")
    f.add_argument("--max-depth", type=int, help="maximum number of bounces (default: the scene's)")
    f.add_argument("--backend", choices=("auto", "brute", "embree", "bvh"), help="mesh intersection backend")
    f.add_argument("--devices", help="local devices to split each render over: 'all' or a count "
                                     "(default: GLASSPT_DEVICES, else one)")
    f.add_argument("--method", default="gauss-newton", choices=("gauss-newton", "levenberg-marquardt"),
                   help="optimistix solver for the parameters other than ior before the polish "
                        "(default gauss-newton; the polish is always gauss-newton)")
    f.add_argument("--scan-points", type=int, default=16, help="ior values scanned before the solve (default 16)")
    f.add_argument("--scan-spp", type=int,
                   help="spp of the coarse ior scan (default --spp; the refining scans render 4x that)")
    f.add_argument("--max-steps", type=int, default=40, help="solver steps at most (default 40)")
    f.add_argument("--roi-threshold", type=float, default=0.5,
                   help="without --mask: fit pixels where at least this fraction of paths reach "
                        "a fitted material (default 0.5)")
    f.add_argument("--polish-spp", type=int, default=8192,
                   help="spp of the residuals of the polish (4 Gauss-Newton steps of every parameter with "
                        "fresh seeds, averaged), which gives the estimate and the standard errors "
                        "(default 8192; 0: none)")
    f.add_argument("--polish-jacobian-spp", type=int,
                   help="spp of the polish's Jacobians (default an eighth of --polish-spp, at least --spp)")
    f.add_argument("--unweighted", action="store_true",
                   help="plain least squares (default: each pixel weighted by its inverse render variance)")
    f.add_argument("--out", help="output folder (default out/fit_SCENE)")
    f.set_defaults(func=cmd_fit)


def cmd_fit(args: argparse.Namespace) -> int:
    from ..cli import check_output
    from ..errors import UsageError
    from ..scene import load_scene
    from . import fit
    from .inputs import parse_inits, parse_ranges
    from ..params import parse_params

    if args.polish_spp < 0:
        raise UsageError(f"--polish-spp: expected a non-negative integer, got {args.polish_spp}")
    if args.polish_jacobian_spp is not None and args.polish_jacobian_spp <= 0:
        raise UsageError(f"--polish-jacobian-spp: expected a positive integer, got {args.polish_jacobian_spp}")
    for flag, v in (("--spp", args.spp), ("--scan-points", args.scan_points), ("--scan-spp", args.scan_spp),
                    ("--max-steps", args.max_steps),
                    ("--width", args.width), ("--height", args.height)):
        if v is not None and v <= 0:
            raise UsageError(f"{flag}: expected a positive integer, got {v}")
    if args.seed < 0:
        raise UsageError(f"--seed: expected a non-negative integer, got {args.seed}")
    scene = load_scene(args.scene)
    params = parse_params(args.fit, scene.materials, flag="--fit")
    inits = parse_inits(args.init, params)
    ranges_by_entry = parse_ranges(args.range, params)  # checked here, passed by name below
    del ranges_by_entry
    ranges = {}
    for item in args.range:
        name, _, text = item.partition("=")
        lo, hi = (float(x) for x in text.replace(",", " ").split())
        ranges[name.strip()] = (lo, hi)
    out = Path(args.out) if args.out else Path("out") / f"fit_{Path(args.scene).stem}"
    check_output("--out", out, folder=True)

    def progress(line: str) -> None:
        print(line, file=sys.stderr, flush=True)

    res = fit(scene, args.target, args.fit, init=inits, ranges=ranges, mask=args.mask, spp=args.spp,
              seed=args.seed, width=args.width, height=args.height, max_depth=args.max_depth,
              backend=args.backend, devices=args.devices, scan_points=args.scan_points, scan_spp=args.scan_spp,
              max_steps=args.max_steps,
              roi_threshold=args.roi_threshold, method=args.method, weighted=not args.unweighted,
              polish_spp=args.polish_spp or None, polish_jacobian_spp=args.polish_jacobian_spp,
              out_dir=out, progress=progress)
    print(res.table())
    print(f"{res.pixels_fitted} pixels fitted; {len(res.iterations)} steps ({res.stop_reason}); "
          f"{res.renders} renders and {res.jacobians} Jacobians in {res.wall_s:.1f} s")
    print(f"loss {res.loss:.6g} at the solution, {res.check_loss:.6g} with a fresh seed at {res.check_spp} spp")
    print(f"wrote {out}/ (summary.json, history.json, convergence.png, fitted.exr/png, residual.exr/png)")
    return 0
