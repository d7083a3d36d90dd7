"""Efficiency on the glass pixels of integrator variants, measured side by side.

    python experiments/glass_efficiency.py scenes/scene1.toml \\
        --variants roulette=throughput roulette=eta --size 128 --spp 64 --rounds 6

Each variant is the scene's renderer with some :class:`~glasspt.integrator.path.TraceConfig`
fields replaced (``FIELD=VALUE``, several joined by ``,``). The variants are rendered in
alternating rounds (V1, V2, ..., V1, V2, ...), each render with its own seed, after an untimed
warm-up (compilation) of each. Per variant: samples/s (median and range over rounds), the
variance of one render on the glass pixels (mean over the pixels where half of 8 pilot paths
hit a dielectric, of the per-pixel variance over the rounds' independent renders), the mean
seconds per render, and the efficiency 1 / (variance x seconds); ratios are to the first
variant, with a standard error from a paired bootstrap over the glass pixels (time's spread not
included: see the samples/s range). Writes the numbers to ``--json`` when given.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import glasspt  # noqa: E402
from glasspt.integrator.render import Renderer  # noqa: E402
from glasspt.reference.against import efficiency, glass_pixels  # noqa: E402


def parse_variant(text: str) -> dict:
    out = {}
    for item in text.split(","):
        k, v = item.split("=", 1)
        out[k] = int(v) if v.lstrip("-").isdigit() else v
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scene")
    ap.add_argument("--variants", nargs="+", required=True, help="FIELD=VALUE[,FIELD=VALUE] per variant")
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--spp", type=int, default=64)
    ap.add_argument("--rounds", type=int, default=6)
    ap.add_argument("--max-depth", type=int)
    ap.add_argument("--json")
    args = ap.parse_args()

    scene = glasspt.load_scene(args.scene)
    base = Renderer(scene, width=args.size, height=args.size, max_depth=args.max_depth)
    renderers = []
    for v in args.variants:
        r = Renderer(scene, width=args.size, height=args.size, max_depth=args.max_depth)
        r.cfg = r.cfg._replace(**parse_variant(v))
        r.render(args.spp, 1_000_003)  # compile
        renderers.append(r)
    mask = glass_pixels(base)
    times = [[] for _ in renderers]
    images = [[] for _ in renderers]
    for k in range(args.rounds):
        for j, r in enumerate(renderers):
            t0 = time.perf_counter()
            img, _ = r.render(args.spp, k)
            times[j].append(time.perf_counter() - t0)
            images[j].append(img)
        print(f"round {k + 1}/{args.rounds}: " + ", ".join(f"{t[-1]:.2f} s" for t in times), file=sys.stderr)
    npix = args.size * args.size
    # Per-pixel variances (P,) of each variant: the ratios' errors come from a bootstrap over the
    # glass pixels that resamples the same pixels for every variant (their renders share seeds,
    # so their noise is correlated and a pixel's variances move together).
    var_px = [np.stack(im)[:, mask, :].astype(np.float64).var(axis=0, ddof=1).mean(axis=-1) for im in images]
    rng = np.random.default_rng(0)
    boot = rng.integers(0, len(var_px[0]), size=(400, len(var_px[0])))
    rows = []
    for v, t, im in zip(args.variants, times, images, strict=True):
        e = efficiency(np.stack(im), t, mask)
        sps = [npix * args.spp / x for x in t]
        rows.append({"variant": v, "samples_per_s": sps, "seconds": t, "variance": e.variance,
                     "variance_rel_se": e.variance_rel_se, "mean": e.mean, "efficiency": e.value})
    b = rows[0]
    print(f"{args.scene}: {args.size}x{args.size}, {args.spp} spp, depth {base.cfg.max_depth}, {args.rounds} rounds, "
          f"{int(mask.sum())} glass pixels")
    print(f"{'variant':<34} {'samples/s':>10} {'(min-max)':>19} {'glass var':>10} {'+-':>6} {'mean':>7} "
          f"{'eff':>9} {'eff ratio':>15} {'speed ratio':>11}")
    for j, r in enumerate(rows):
        ratio = r["efficiency"] / b["efficiency"]
        var_ratio_boot = var_px[0][boot].mean(axis=1) / var_px[j][boot].mean(axis=1)
        rel = float(np.std(var_ratio_boot) / np.mean(var_ratio_boot))
        r["efficiency_ratio"], r["efficiency_ratio_se"] = ratio, ratio * rel
        r["speed_ratio"] = statistics.median(r["samples_per_s"]) / statistics.median(b["samples_per_s"])
        sps = r["samples_per_s"]
        print(f"{r['variant']:<34} {statistics.median(sps):>10,.0f} {min(sps):>9,.0f}-{max(sps):<9,.0f} "
              f"{r['variance']:>10.4g} {100 * r['variance_rel_se']:>5.1f}% {r['mean']:>7.4f} {r['efficiency']:>9.4g} "
              f"{ratio:>8.3f} +-{ratio * rel:.3f} {r['speed_ratio']:>11.3f}")
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps({"scene": args.scene, "size": args.size, "spp": args.spp,
                                               "rounds": args.rounds, "max_depth": base.cfg.max_depth,
                                               "glass_pixels": int(mask.sum()), "rows": rows}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
