"""Command line: ``glasspt render | bench | gradcheck | fit``.

Every error a user can cause (a bad scene, a bad argument, an unreadable image) is printed as one
line ``glasspt: error: ...`` on stderr with exit code 2, never as a traceback.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from .errors import GlassptError, UsageError
from .io.atomic import check_output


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


def _positive_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a positive number of seconds, got {text!r}") from None
    if not v > 0 or v == float("inf"):
        raise argparse.ArgumentTypeError(f"expected a positive number of seconds, got {text!r}")
    return v


def cmd_render(args: argparse.Namespace) -> int:
    distributed = (args.coordinator, args.num_processes, args.process_id)
    if any(x is not None for x in distributed):
        if any(x is None for x in distributed):
            raise UsageError("--coordinator, --num-processes and --process-id go together")
        from .integrator.devices import initialize_distributed

        initialize_distributed(args.coordinator, args.num_processes, args.process_id)

    import jax

    from .api import load_scene
    from .integrator.render import Renderer
    from .render_job import RenderJob, default_checkpoint_path, run_render_job

    scene = load_scene(args.scene, approximate=args.approximate)
    scene.print_notes()
    out = Path(args.output) if args.output else Path("out") / (Path(args.scene).stem + ".exr")
    if out.suffix.lower() != ".exr":
        raise UsageError(f"-o/--output: expected a path ending in .exr, got {str(out)!r}")
    keep_checkpoint = args.checkpoint or args.resume or args.time_limit or args.preview_every
    checkpoint: Path | None
    if args.checkpoint:
        checkpoint = Path(args.checkpoint)
    else:
        checkpoint = default_checkpoint_path(out) if keep_checkpoint else None
    if jax.process_index() == 0:  # the process that writes
        check_output("-o/--output", out)
        check_output("-o/--output", out.with_suffix(".png"))
        if checkpoint is not None:
            check_output("--checkpoint", checkpoint)
    spp = args.spp or scene.settings.spp
    seed = scene.settings.seed if args.seed is None else args.seed
    r = Renderer(scene, width=args.width, height=args.height, max_depth=args.max_depth,
                 mis=args.mis, backend=args.backend, devices=args.devices, batch_paths=args.batch_paths)
    job = RenderJob(r, spp, seed, out, exposure=args.exposure, time_limit=args.time_limit,
                    preview_every=args.preview_every, checkpoint=checkpoint, resume=args.resume,
                    header={"glasspt_scene": str(args.scene)})
    lead = r.device_plan.process_index == 0
    bar, update = _progress_bar(spp, f"render {Path(args.scene).name}") if lead else (None, None)
    try:
        res = run_render_job(job, progress=update)
    finally:
        if bar is not None:
            bar.close()
    if not lead:
        return 130 if res.stopped == "interrupted" else 0
    done = res.accumulator.samples_done
    plan = r.device_plan
    where = f"{len(plan.devices)} device(s)" + (f" x {plan.process_count} processes" if plan.process_count > 1 else "")
    stats = res.stats
    if done == 0:
        print("glasspt: interrupted before the first batch finished; nothing written", file=sys.stderr)
        return 130
    wrote = f"{out} and {out.with_suffix('.png')}" + (f" (checkpoint {job.checkpoint})" if job.checkpoint else "")
    print(
        f"wrote {wrote}: {r.width}x{r.height}, {done} of {spp} spp, backend {r.backend_name}, {where}; "
        f"compile {stats.compile_s:.1f} s, render {stats.render_s:.2f} s, "
        f"{stats.samples_per_s:,.0f} samples/s" + (" on this process" if plan.process_count > 1 else "")
    )
    if res.stopped == "time limit":
        print(f"stopped at the time limit after {done} of {spp} spp; --resume continues", file=sys.stderr)
    if res.stopped == "interrupted":
        print(f"glasspt: interrupted; kept {done} of {spp} spp, --resume continues", file=sys.stderr)
        return 130
    return 0


def cmd_bench(args: argparse.Namespace) -> int:
    from .bench import run_bench

    run_bench(args)
    return 0


def cmd_convert(args: argparse.Namespace) -> int:
    from .api import load_scene
    from .io.atomic import check_output
    from .reference.mitsuba_xml import write_mitsuba_xml

    out = Path(args.output)
    if out.suffix.lower() != ".xml":
        raise UsageError(f"output: expected a path ending in .xml, got {str(out)!r}")
    scene = load_scene(args.scene, approximate=args.approximate)
    scene.print_notes()
    check_output("output", out)
    written = write_mitsuba_xml(scene, out, width=args.width, height=args.height, max_depth=args.max_depth,
                                spp=args.spp, aligned=not args.nearest)
    print(f"wrote {written[0]}" + (f" and {len(written) - 1} mesh file(s) in {written[1].parent}/"
                                   if len(written) > 1 else ""))
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="glasspt", description="Differentiable path tracing of glass in JAX.")
    sub = p.add_subparsers(dest="command", required=True)

    r = sub.add_parser("render", help="render a scene to EXR + PNG preview")
    r.add_argument("scene", help="scene file (TOML, or glTF 2.0 .gltf/.glb)")
    r.add_argument("--approximate", action="store_true",
                   help="glTF: map what glasspt cannot express as closely as it can (listed) instead of failing")
    r.add_argument("-o", "--output", help="output EXR path (default out/SCENE.exr); the PNG goes beside it")
    _add_film_args(r)
    r.add_argument("--mis", choices=("power", "balance", "nee", "bsdf"), help="light transport strategy")
    r.add_argument("--exposure", type=float, default=0.0, help="PNG preview exposure in stops")
    r.add_argument("--time-limit", type=_positive_float, metavar="SECONDS",
                   help="stop after the batch that passes this many seconds, keeping the samples done")
    r.add_argument("--preview-every", type=_positive_float, metavar="SECONDS",
                   help="write the EXR, PNG and checkpoint of the samples so far at this interval")
    r.add_argument("--checkpoint", metavar="PATH",
                   help="checkpoint file (default OUT.ckpt.npz; written with --time-limit, --preview-every, "
                        "--resume, or when a render is cut short)")
    r.add_argument("--resume", action="store_true",
                   help="continue from the checkpoint to exactly the image of an uninterrupted render")
    r.add_argument("--batch-paths", type=_positive_int, metavar="N",
                   help="camera paths per batch (whole passes; default 524,288): smaller batches make "
                        "previews, stops and device rounds finer")
    r.add_argument("--devices", default=None, metavar="all|N",
                   help="local devices to deal sample batches to (default: one)")
    r.add_argument("--coordinator", metavar="HOST:PORT", help="multi-process render: process 0's address")
    r.add_argument("--num-processes", type=_positive_int, help="multi-process render: number of processes")
    r.add_argument("--process-id", type=_nonneg_int, help="multi-process render: this process's index")
    r.set_defaults(func=cmd_render)

    b = sub.add_parser("bench", help="samples/s, compile time and peak memory per mesh backend, or "
                                     "against Mitsuba 3 (--against mitsuba)")
    b.add_argument("scene", help="scene file (TOML)")
    _add_film_args(b)
    b.add_argument("--backends", default="all", help="comma-separated backends, or 'all' (default)")
    b.add_argument("--repeats", type=_positive_int, default=3, help="timed renders per backend (best is kept)")
    b.add_argument("--against", choices=("mitsuba",),
                   help="time glasspt against another renderer on the same scene, in alternating rounds, "
                        "and compare their efficiency on the glass pixels")
    b.add_argument("--rounds", type=_positive_int, default=3,
                   help="--against: alternating rounds (each a render in both; default 3)")
    b.add_argument("--variant", default="llvm_ad_rgb", choices=("llvm_ad_rgb", "scalar_rgb"),
                   help="--against mitsuba: Mitsuba's variant (default llvm_ad_rgb, which needs libLLVM 19)")
    b.add_argument("--json", metavar="PATH", help="--against: also write the numbers to this JSON file")
    b.set_defaults(func=cmd_bench)

    c = sub.add_parser("convert", help="write a scene in another renderer's format (Mitsuba 3 XML)")
    c.add_argument("scene", help="scene file (TOML, glTF 2.0 .gltf/.glb, or Mitsuba XML)")
    c.add_argument("--to", required=True, choices=("mitsuba",), help="the format to write")
    c.add_argument("output", help="output file (OUT.xml; meshes go to OUT_meshes/ beside it)")
    c.add_argument("--width", type=_positive_int, help="film width (default: the scene's)")
    c.add_argument("--height", type=_positive_int, help="film height (default: the scene's)")
    c.add_argument("--max-depth", type=_positive_int, help="scattering events (Mitsuba gets one more segment)")
    c.add_argument("--spp", type=_positive_int, help="the sampler's sample count (default: the scene's spp)")
    c.add_argument("--nearest", action="store_true",
                   help="write Mitsuba's nearest models where glasspt's have no equivalent (Phong, Schlick, "
                        "Lambert under a Schlick lobe) instead of failing")
    c.add_argument("--approximate", action="store_true",
                   help="glTF / XML input: map what glasspt cannot express as closely as it can (listed)")
    c.set_defaults(func=cmd_convert)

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
