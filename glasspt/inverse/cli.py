"""``glasspt fit``: the command line of :func:`glasspt.fit` (settings: :class:`FitConfig`)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from .config import FitConfig

_DEFAULT = FitConfig()


def add_fit_parser(sub) -> None:
    f = sub.add_parser("fit", help="recover material parameters (ior, Kt, ...) from a target image")
    f.add_argument("scene", help="scene file (TOML, or glTF 2.0 .gltf/.glb): the known scene, its materials "
                                 "the starting point")
    f.add_argument("--approximate", action="store_true",
                   help="glTF: map what glasspt cannot express as closely as it can (listed) instead of failing")
    f.add_argument("--target",
                   help="target image of the scene's film size, seen through the scene's camera (required unless "
                        "--view is given): EXR (RGB, RGBA, Y; half or float), PNG (8/16-bit grey, grey+alpha, RGB, "
                        "RGBA) or TIFF (8/16-bit or float); read at full depth")
    f.add_argument("--view", action="append", default=[], metavar="CAMERA.toml:TARGET[:MASK]",
                   help="another view of the scene: a camera file (a [camera] table as in a scene file), its "
                        "target image and optional mask (repeat for several; fitted together with --target)")
    f.add_argument("--fit-gain", action="store_true",
                   help="fit each view's gain per channel (exposure times white balance) with the materials")
    f.add_argument("--target-noise", metavar="A,B",
                   help="the targets' own noise: variance A * value + B in linear target units (a camera's "
                        "Poisson-Gaussian model), added to each pixel's render variance in its weight")
    f.add_argument("--target-encoding", choices=("auto", "linear", "srgb"), default=_DEFAULT.target_encoding,
                   help="how the target's values map to linear light: srgb decodes the sRGB curve (IEC 61966-2-1); "
                        "auto (default): srgb for integer files (PNG, 8/16-bit TIFF), linear for float ones "
                        "(EXR, float TIFF). Alpha is never decoded")
    f.add_argument("--saturation", metavar="X|none",
                   help="leave out pixels where some channel's stored value (integer codes / top code, float "
                        "values as stored) is >= X, as clipped (default: 1.0, the top code, for integer files; "
                        "none for float files); 'none' leaves none out")
    f.add_argument("--fit", action="append", required=True, metavar="MATERIAL.FIELD",
                   help="a parameter to fit (repeat for several), e.g. red_glass.ior")
    f.add_argument("--init", action="append", default=[], metavar="MATERIAL.FIELD=VALUE",
                   help="initial value (a colour takes 1 or 3 comma-separated numbers); an ior given here is "
                        "where its global search starts")
    f.add_argument("--range", action="append", default=[], metavar="MATERIAL.FIELD=LO,HI",
                   help="search range (default: ior (1, 3), colours (0, 1))")
    f.add_argument("--mask", help="per-pixel weights in [0, 1]: an image file as --target (its alpha if it has a "
                                  "non-opaque one, else its first channel; not decoded), or 'alpha': the target's "
                                  "alpha channel; default: the pixels whose paths reach the fitted materials")
    f.add_argument("--seed", type=int, default=_DEFAULT.seed, help="seed of every render of the fit (default 0)")
    f.add_argument("--width", type=int, help="film width (default: the scene's)")
    f.add_argument("--height", type=int, help="film height (default: the scene's)")
    f.add_argument("--max-depth", type=int, help="maximum number of bounces (default: the scene's)")
    f.add_argument("--backend", choices=("auto", "brute", "embree", "bvh"), help="mesh intersection backend")
    f.add_argument("--devices", help="local devices to split each render over: 'all' or a count "
                                     "(default: GLASSPT_DEVICES, else one)")
    f.add_argument("--step-paths", type=int, default=_DEFAULT.step_paths,
                   help=f"paths of each loop step's residual render (default {_DEFAULT.step_paths:,})")
    f.add_argument("--max-pixels", type=int, default=_DEFAULT.max_pixels,
                   help=f"pixels per render; larger objects are drawn as a fresh subset each step "
                        f"(default {_DEFAULT.max_pixels})")
    f.add_argument("--jacobian-fraction", type=float, default=_DEFAULT.jacobian_fraction,
                   help="Jacobian spp as a share of the residuals' (default 0.25)")
    f.add_argument("--average", type=int, default=_DEFAULT.average,
                   help=f"late loop iterates averaged into the estimate (default {_DEFAULT.average})")
    f.add_argument("--max-steps", type=int, default=_DEFAULT.max_steps,
                   help=f"loop steps at most (default {_DEFAULT.max_steps})")
    f.add_argument("--scan-points", type=int, default=_DEFAULT.scan_points,
                   help=f"ior candidates of the global step's first level (default {_DEFAULT.scan_points})")
    f.add_argument("--scan-spp", type=int, default=_DEFAULT.scan_spp,
                   help=f"first spp of each global-step level (default {_DEFAULT.scan_spp}; it doubles until "
                        "the best basin stands out of the noise)")
    f.add_argument("--scan-max-spp", type=int, default=_DEFAULT.scan_max_spp,
                   help=f"most spp of a global-step level (default {_DEFAULT.scan_max_spp})")
    f.add_argument("--no-global-step", action="store_true",
                   help="start the loop at the initial values, with no search for each ior's basin")
    f.add_argument("--roi-threshold", type=float, default=_DEFAULT.roi_threshold,
                   help="without --mask: fit pixels where at least this fraction of paths reach "
                        "a fitted material (default 0.5)")
    f.add_argument("--unweighted", action="store_true",
                   help="plain least squares (default: each pixel weighted by its inverse render variance)")
    f.add_argument("--out", help="output folder (default out/fit_SCENE)")
    f.add_argument("--write-scene", metavar="OUT.toml",
                   help="TOML scene: write it again with the fitted values in its materials")
    f.add_argument("--write-gltf", metavar="OUT.glb",
                   help="glTF scene: write it again (.glb or .gltf) with the fitted values in its materials")
    f.set_defaults(func=cmd_fit)


def cmd_fit(args: argparse.Namespace) -> int:
    from ..errors import UsageError
    from ..io.atomic import check_output
    from ..params import parse_params
    from ..scene import load_scene
    from ..scene.export import check_writable_gltf, write_gltf_values, write_toml_values
    from ..scene.gltf import GLTF_SUFFIXES
    from . import fit
    from .inputs import parse_assignments, parse_inits, parse_ranges
    from .views import parse_view

    if args.target is None and not args.view:
        raise UsageError("fit: give --target or at least one --view")
    if args.target is None and args.mask is not None:
        raise UsageError("--mask: belongs to --target; give a view's mask as CAMERA.toml:TARGET:MASK")
    views = [parse_view(v) for v in args.view]
    noise: tuple[float, float] | None = None
    if args.target_noise is not None:
        try:
            a, b = (float(x) for x in args.target_noise.replace(",", " ").split())
        except ValueError:
            raise UsageError(f"--target-noise {args.target_noise!r}: expected A,B (two numbers)") from None
        noise = (a, b)
    for flag, v in (("--width", args.width), ("--height", args.height), ("--max-depth", args.max_depth)):
        if v is not None and v <= 0:
            raise UsageError(f"{flag}: expected a positive integer, got {v}")
    config = FitConfig(step_paths=args.step_paths, max_pixels=args.max_pixels,
                       jacobian_fraction=args.jacobian_fraction, average=args.average, max_steps=args.max_steps,
                       scan_points=args.scan_points, scan_spp=args.scan_spp, scan_max_spp=args.scan_max_spp,
                       global_step=not args.no_global_step, roi_threshold=args.roi_threshold,
                       weighted=not args.unweighted, seed=args.seed, target_encoding=args.target_encoding,
                       saturation=args.saturation)
    scene = load_scene(args.scene, approximate=args.approximate)
    scene.print_notes()
    params = parse_params(args.fit, scene.materials, flag="--fit")
    inits = parse_inits(args.init, params)
    parse_ranges(args.range, params)  # checked here (one-line errors), passed by name below
    ranges = {name: tuple(float(x) for x in text.replace(",", " ").split())
              for name, text in parse_assignments(args.range, "--range").items()}
    out = Path(args.out) if args.out else Path("out") / f"fit_{Path(args.scene).stem}"
    check_output("--out", out, folder=True)
    is_gltf = Path(args.scene).suffix.lower() in GLTF_SUFFIXES
    fields: dict[str, list[str]] = {}
    for p in params:
        fields.setdefault(p.material, []).append(p.field)
    if args.write_scene:
        if is_gltf:
            raise UsageError("--write-scene: the scene is a glTF file; use --write-gltf")
        check_output("--write-scene", Path(args.write_scene))
    if args.write_gltf:
        if not is_gltf:
            raise UsageError("--write-gltf: the scene is not a glTF file (.gltf/.glb); use --write-scene")
        if Path(args.write_gltf).suffix.lower() not in GLTF_SUFFIXES:
            raise UsageError(f"--write-gltf: expected a path ending in .glb or .gltf, got {args.write_gltf!r}")
        check_writable_gltf(args.scene, fields)
        check_output("--write-gltf", Path(args.write_gltf))

    def progress(line: str) -> None:
        print(line, file=sys.stderr, flush=True)

    res = fit(scene, args.target, args.fit, init=inits, ranges=ranges, mask=args.mask, views=views,
              fit_gain=args.fit_gain, target_noise=noise, config=config,
              width=args.width, height=args.height, max_depth=args.max_depth, backend=args.backend,
              devices=args.devices, out_dir=out, progress=progress)
    print(res.table())
    print(f"{res.pixels_fitted} pixels fitted ({res.extra['pixels_per_step']} per step, {res.extra['spp']} spp); "
          f"{len(res.iterations)} loop steps ({res.stop_reason}); {res.paths / 1e6:.1f}M paths in {res.wall_s:.1f} s")
    print(f"loss {res.loss:.6g} over the averaged steps, {res.check_loss:.6g} at the estimate with a fresh seed "
          f"at {res.check_spp} spp")
    images = "fitted_VIEW.exr/png, residual_VIEW.exr/png" if len(res.view_names) > 1 else \
        "fitted.exr/png, residual.exr/png"
    print(f"wrote {out}/ (summary.json, history.json, convergence.png, {images})")
    if args.write_scene:
        print(f"wrote {write_toml_values(args.scene, args.write_scene, res.material_values())}")
    if args.write_gltf:
        print(f"wrote {write_gltf_values(args.scene, args.write_gltf, res.material_values())}")
    return 0
