"""glasspt against Mitsuba 3: every reference scene compared tile by tile, and the speed of both.

    python experiments/reference_mitsuba.py            # everything
    python experiments/reference_mitsuba.py --cases room,bunny --no-speed      # a subset

Writes ``docs/img/reference/CASE.png`` (both mean images, pixel z, tile z; ``--out``) and
``results/reference/results.json`` (every comparison's statistics, the speed table, versions
and date; ``--results``), and prints the README's tables. Needs ``pip install -e
'.[reference]'``; the speed runs use Mitsuba's ``llvm_ad_rgb`` (Debian: ``apt-get install
libllvm19``).
"""

from __future__ import annotations

import argparse
import datetime
import json
import platform
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import glasspt  # noqa: E402
from glasspt.inverse.report import write_json  # noqa: E402
from glasspt.reference.figure import write_comparison_png  # noqa: E402
from glasspt.reference.speed import time_glasspt, time_mitsuba, with_models  # noqa: E402
from glasspt.reference.suite import ALL_CASES, run_case  # noqa: E402


def versions() -> dict:
    import drjit
    import jax
    import mitsuba

    return {"glasspt": glasspt.__version__ if hasattr(glasspt, "__version__") else "0.1.0",
            "jax": jax.__version__, "mitsuba": mitsuba.__version__, "drjit": drjit.__version__,
            "python": platform.python_version(), "machine": platform.machine()}


CASE_HEADER = ("| case | tiles x channels | max abs z | threshold | failing | image z (R, G, B) | relMSE "
               "| relMSE from noise | verdict |\n|---|---|---|---|---|---|---|---|---|")
SPEED_HEADER = ("| scene | size | spp | max depth | glasspt samples/s | Mitsuba llvm_ad_rgb samples/s "
                "| glasspt / Mitsuba |\n|---|---|---|---|---|---|---|")


def case_row(s: dict) -> str:
    iz = ", ".join(f"{x:+.2f}" for x in s["image_z"])
    return (f"| `{s['case']}` | {s['tests']} | {s['max_abs_z']:.2f} | {s['z_threshold']:.2f} | {s['failing_tiles']} "
            f"| {iz} | {s['rel_mse']:.4g} | {s['rel_mse_noise']:.4g} | {'agree' if s['agrees'] else 'DISAGREE'} |")


def speed_row(r: dict) -> str:
    return (f"| `{r['scene']}` | {r['size']}x{r['size']} | {r['spp']} | {r['max_depth']} "
            f"| {r['glasspt']['samples_per_s']:,.0f} | {r['mitsuba']['samples_per_s']:,.0f} | {r['ratio']:.2f} |")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cases", default="all", help="comma-separated case names, or 'all'")
    ap.add_argument("--size", type=int, default=64)
    ap.add_argument("--spp", type=int, default=64, help="samples per pixel of each replicate")
    ap.add_argument("--replicates", type=int, default=32, help="independent renders per renderer")
    ap.add_argument("--tile", type=int, default=8)
    ap.add_argument("--variant", default="llvm_ad_rgb", help="Mitsuba variant of the comparisons")
    ap.add_argument("--speed-size", type=int, default=256)
    ap.add_argument("--speed-spp", type=int, default=16)
    ap.add_argument("--no-speed", action="store_true")
    ap.add_argument("--out", default=str(ROOT / "docs" / "img" / "reference"), help="folder of the pictures")
    ap.add_argument("--results", default=str(ROOT / "results" / "reference" / "results.json"),
                    help="the JSON of the numbers (a subset rerun replaces only its own rows)")
    ap.add_argument("--tables", action="store_true", help="only print the tables of the saved --results")
    args = ap.parse_args()

    out = Path(args.out)
    results_path = Path(args.results)
    if args.tables:
        saved = json.loads(results_path.read_text())
        print(CASE_HEADER, *map(case_row, saved["cases"]), "", SPEED_HEADER, *map(speed_row, saved["speed"]),
              sep="\n")
        return 0
    out.mkdir(parents=True, exist_ok=True)
    results_path.parent.mkdir(parents=True, exist_ok=True)
    names = list(ALL_CASES) if args.cases == "all" else args.cases.split(",")
    results = {"date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
               "versions": versions(), "settings": vars(args), "cases": [], "speed": []}
    if args.cases != "all" and results_path.exists():  # a subset rerun replaces only its own rows
        old = json.loads(results_path.read_text())
        results["cases"] = [c for c in old.get("cases", []) if c["case"] not in names]
        results["speed"] = old.get("speed", []) if args.no_speed else []

    print(CASE_HEADER)
    for name in names:
        r = run_case(name, size=args.size, spp=args.spp, replicates=args.replicates, variant=args.variant,
                     tile=args.tile)
        s = r.summary()
        s["glasspt_samples_per_s"] = r.glasspt.samples_per_s
        s["mitsuba_samples_per_s"] = r.mitsuba.samples_per_s
        results["cases"].append(s)
        write_comparison_png(out / f"{name}.png", r.glasspt.images, r.mitsuba.images, r.comparison, name)
        write_json(results_path, results)
        print(case_row(s), flush=True)

    if not args.no_speed:
        print("\n" + SPEED_HEADER)
        for scene_name in ("scene1", "scene2"):
            scene = with_models(glasspt.load_scene(ROOT / "scenes" / f"{scene_name}.toml"), "beckmann", "exact")
            depth = scene.settings.max_depth
            g = time_glasspt(scene, args.speed_size, args.speed_spp, depth)
            m = time_mitsuba(scene, args.speed_size, args.speed_spp, depth)
            row = {"scene": scene_name, "size": args.speed_size, "spp": args.speed_spp, "max_depth": depth,
                   "glasspt": vars(g), "mitsuba": vars(m), "ratio": g.samples_per_s / m.samples_per_s}
            results["speed"].append(row)
            write_json(results_path, results)
            print(speed_row(row), flush=True)
    print(json.dumps(results["versions"]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
