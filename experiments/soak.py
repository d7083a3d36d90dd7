"""Soak test: count NaN and Inf in renders and forward-mode tangents over many paths and materials.

    python experiments/soak.py [--paths 1e8] [--seed 0] [--size 32] [--out results/soak.json]

(with ``PYTHONPATH=.`` where the virtual environment's editable install is another checkout's:
a script's ``sys.path`` starts at ``experiments/``; the report names the package it imported.)

The budget of ``--paths`` camera paths is split evenly over these cases (``--only`` keeps the
cases whose name contains one of its strings):

- ``scene:NAME``: every bundled scene ``scenes/*.toml`` as it is (its camera, its materials);
- ``random:NAME``: the scenes with glass (a material with some Kt channel > 0), every render a
  new material table drawn at random within and at the edges of what the renderer takes:
  Kd, Ks grey 0, grey 1 or channels each exactly 0, exactly 1 or uniform; alpha exactly 0,
  exactly 1e8 or log-uniform in [1e-3, 1e8]; ior exactly 1, 1 +- 1e-6..1e-2, uniform in (1, 3),
  exactly 3, or uniform in [0.5, 1); a glass material's Kt all 1, all 0 (the material becomes
  opaque) or channels each exactly 0, exactly 1 or uniform. Emission stays as in the scene (so
  there is light), a material that is opaque in the scene stays opaque (Kt = 0: a dielectric
  must not touch another shape, which the room's walls do) and every value is in the scene
  loader's ranges (Kd, Ks, Kt in [0, 1], alpha >= 0, ior > 0; fresnel = "exact" keeps Kt > 0);
- ``inside:NAME``: the glass scenes with the camera inside one of their glass spheres (each
  render the next one), at its centre on even renders and at a random point within 0.8 radii on
  odd ones, looking out in a uniformly random direction (fov 90), with the scene's materials;
- ``inside-random:NAME``: the same cameras with random material tables (the sphere holding the
  camera stays glass);
- ``jvp-scene:NAME`` (every bundled scene), ``jvp-random:NAME`` and ``jvp-inside-random:NAME``
  (the glass scenes): ``jax.jvp`` of the render with respect to the whole material table, a
  tangent of ones on every field (Kd, Ks, alpha, Kt, ior, emission) of every material at once;
  both the values and the tangents are checked.

Every render is ``Renderer.render_pixels_refill_jax`` (lane refill, the forward-mode
renderer) over the whole ``--size`` x ``--size`` film, at most ``--render-paths`` paths (whole
passes of the film) per render; a jvp render counts its paths once. A pixel's value is the mean
of its paths, so one non-finite path makes its pixel non-finite: the counts are of non-finite
pixel channels (NaN and Inf apart, values and tangents apart), and 0 means no path gave one.
Each render's seed and table come from ``SeedSequence([--seed, crc32(case), render])``, so a
case is the same with or without ``--only``. One line per case shows its counts, its paths/s
(compile excluded), its wall time (compile included) and the running totals.

The first render of each compiled function (one per scene, values or jvp) traces one pass of
the film; its time, compile included, is ``compile_s``, and ``render_s`` / ``timed_paths`` /
``render_paths_per_s`` are the case's other renders. The report (JSON, written atomically after
every case) holds each case's paths, renders, counts and times, and, for a render with a
non-finite value, its seed, spp, camera, material table and the first pixels affected.
Exit status 1 if any non-finite value was found.
"""

from __future__ import annotations

import argparse
import copy
import json
import math
import subprocess
import sys
import time
import zlib
from dataclasses import dataclass
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import glasspt
from glasspt.core.arrays import DeviceMaterials
from glasspt.integrator.camera import camera_frame
from glasspt.integrator.render import Renderer, enable_compilation_cache
from glasspt.io.atomic import atomic_path
from glasspt.scene.types import Camera

ROOT = Path(__file__).resolve().parent.parent
FIELDS = DeviceMaterials._fields
MAX_FAILURES_KEPT = 10  # per case, in the report
INSIDE_FOV = 90.0


@dataclass
class Case:
    name: str
    scene: str  # stem of scenes/NAME.toml
    camera: str  # "scene" | "inside"
    materials: str  # "scene" | "random"
    tangents: bool


@dataclass
class Prepared:
    """One scene's renderer and what the cases need of it."""

    renderer: Renderer
    base: dict[str, np.ndarray]  # the scene's material table (host copies)
    dielectric: np.ndarray  # (M,) bool: some Kt channel > 0 in the scene
    exact_fresnel: np.ndarray  # (M,) bool: fresnel = "exact" (must stay a dielectric)
    glass_spheres: list[tuple[np.ndarray, float, int, str]]  # centre, radius, material row, label


def parse_count(s: str) -> int:
    x = float(s)
    if not math.isfinite(x) or x < 1:
        raise argparse.ArgumentTypeError(f"must be a count >= 1 (got {s})")
    return int(x)


def prepare(path: Path, size: int) -> Prepared:
    scene = glasspt.load_scene(path)
    r = Renderer(scene, width=size, height=size)
    m = scene.materials
    base = {f: np.array(getattr(r.materials, f), np.float32) for f in FIELDS}
    dielectric = np.max(base["Kt"], axis=1) > 0 if len(m.names) else np.zeros(0, bool)
    fresnel = list(m.fresnel) or [scene.settings.fresnel] * len(m.names)
    exact = np.array([f == "exact" for f in fresnel], bool)
    s = scene.spheres
    spheres = [(np.asarray(s.center[i], np.float64), float(s.radius[i]), int(s.material[i]),
                f"sphere {i} ({m.names[int(s.material[i])]})")
               for i in range(len(s.radius)) if dielectric[int(s.material[i])]]
    return Prepared(r, base, dielectric, exact, spheres)


def cases_for(scenes: dict[str, Prepared]) -> list[Case]:
    glass = [n for n, p in scenes.items() if p.dielectric.any()]
    inside = [n for n in glass if scenes[n].glass_spheres]
    out = [Case(f"scene:{n}", n, "scene", "scene", False) for n in scenes]
    out += [Case(f"random:{n}", n, "scene", "random", False) for n in glass]
    out += [Case(f"inside:{n}", n, "inside", "scene", False) for n in inside]
    out += [Case(f"inside-random:{n}", n, "inside", "random", False) for n in inside]
    out += [Case(f"jvp-scene:{n}", n, "scene", "scene", True) for n in scenes]
    out += [Case(f"jvp-random:{n}", n, "scene", "random", True) for n in glass]
    out += [Case(f"jvp-inside-random:{n}", n, "inside", "random", True) for n in inside]
    return out


# ---------------------------------------------------------------------------------------------
# Random material tables
# ---------------------------------------------------------------------------------------------

def draw_colour(rng: np.random.Generator) -> np.ndarray:
    """Grey 0, grey 1, or each channel exactly 0, exactly 1 or uniform in [0, 1)."""
    mode = rng.choice(3, p=[0.25, 0.25, 0.5])
    if mode == 0:
        return np.zeros(3)
    if mode == 1:
        return np.ones(3)
    kind = rng.choice(3, size=3, p=[0.2, 0.2, 0.6])
    return np.where(kind == 0, 0.0, np.where(kind == 1, 1.0, rng.uniform(0.0, 1.0, 3)))


def draw_alpha(rng: np.random.Generator) -> float:
    mode = rng.choice(3, p=[0.15, 0.15, 0.7])
    return 0.0 if mode == 0 else 1e8 if mode == 1 else float(10.0 ** rng.uniform(-3.0, 8.0))


def draw_ior(rng: np.random.Generator) -> float:
    mode = rng.choice(5, p=[0.2, 0.1, 0.35, 0.05, 0.3])
    if mode == 0:
        return 1.0
    if mode == 1:
        return 1.0 + float(rng.choice([-1.0, 1.0])) * float(10.0 ** rng.uniform(-6.0, -2.0))
    if mode == 2:
        return 3.0 - float(rng.uniform(0.0, 2.0))  # (1, 3]
    if mode == 3:
        return 3.0
    return float(rng.uniform(0.5, 1.0))


def draw_kt(rng: np.random.Generator, may_be_opaque: bool) -> np.ndarray:
    """A glass material's Kt: all 1, all 0 (opaque; only where allowed) or channels each exactly
    0, exactly 1 or uniform, redrawn until some channel is > 0 where it must stay a dielectric."""
    while True:
        mode = rng.choice(3, p=[0.15, 0.10, 0.75])
        if mode == 0:
            return np.ones(3)
        if mode == 1:
            kt = np.zeros(3)
        else:
            kind = rng.choice(3, size=3, p=[0.25, 0.25, 0.5])
            kt = np.where(kind == 0, 0.0, np.where(kind == 1, 1.0, rng.uniform(0.0, 1.0, 3)))
        if may_be_opaque or kt.max() > 0:
            return kt


def random_table(rng: np.random.Generator, prep: Prepared, keep_glass: int | None) -> dict[str, np.ndarray]:
    """A material table for ``prep``'s scene; row ``keep_glass`` (the camera's sphere) stays glass."""
    base = prep.base
    n = len(base["ior"])
    t = {f: np.array(base[f], np.float32) for f in FIELDS}
    for i in range(n):
        t["Kd"][i] = draw_colour(rng)
        t["Ks"][i] = draw_colour(rng)
        t["alpha"][i] = draw_alpha(rng)
        t["ior"][i] = draw_ior(rng)
        if prep.dielectric[i]:
            t["Kt"][i] = draw_kt(rng, may_be_opaque=not (prep.exact_fresnel[i] or i == keep_glass))
        # emission as in the scene; an opaque material keeps Kt = 0
    check_table(t, prep)
    return t


def check_table(t: dict[str, np.ndarray], prep: Prepared) -> None:
    """The scene loader's rules, which the renderer relies on (a bug here is the script's)."""
    for f in FIELDS:
        assert np.all(np.isfinite(t[f])), f
    for f in ("Kd", "Ks", "Kt"):
        assert np.all((t[f] >= 0) & (t[f] <= 1)), f
    assert np.all(t["alpha"] >= 0) and np.all(t["ior"] > 0)
    assert np.array_equal(t["emission"], prep.base["emission"])
    now_glass = np.max(t["Kt"], axis=1) > 0
    assert not np.any(now_glass & ~prep.dielectric), "an opaque material became a dielectric"
    assert not np.any(prep.exact_fresnel & ~now_glass), "fresnel = exact needs Kt > 0"


def device_table(t: dict[str, np.ndarray]) -> DeviceMaterials:
    return DeviceMaterials(*(jnp.asarray(t[f], jnp.float32) for f in FIELDS))


def table_json(t: dict[str, np.ndarray], names: list[str]) -> dict:
    """The table as {material: {field: value}}, float32 values written exactly (repr of float)."""
    return {name: {f: (t[f][i].tolist() if t[f].ndim == 2 else float(t[f][i])) for f in FIELDS}
            for i, name in enumerate(names)}


# ---------------------------------------------------------------------------------------------
# Cameras inside glass
# ---------------------------------------------------------------------------------------------

def inside_camera(rng: np.random.Generator, prep: Prepared, k: int) -> tuple[Camera, int, str]:
    centre, radius, row, label = prep.glass_spheres[k % len(prep.glass_spheres)]
    eye = centre.copy()
    if k % 2 == 1:  # a random point within 0.8 radii of the centre
        u = rng.normal(size=3)
        eye = centre + 0.8 * radius * rng.uniform() ** (1.0 / 3.0) * u / np.linalg.norm(u)
    d = rng.normal(size=3)
    d /= np.linalg.norm(d)
    up = np.array([0.0, 1.0, 0.0]) if abs(d[1]) < 0.99 else np.array([1.0, 0.0, 0.0])
    return Camera(eye, eye + d, up, INSIDE_FOV), row, label


# ---------------------------------------------------------------------------------------------
# Rendering and counting
# ---------------------------------------------------------------------------------------------

def counts(a: np.ndarray) -> tuple[int, int]:
    return int(np.isnan(a).sum()), int(np.isinf(a).sum())


def first_bad(a: np.ndarray, width: int, limit: int = 8) -> list[dict]:
    bad = np.argwhere(~np.isfinite(a))[:limit]
    return [{"pixel": int(p), "x": int(p) % width, "y": int(p) // width, "channel": int(c),
             "value": repr(float(a[p, c]))} for p, c in bad]


def run_case(case: Case, prep: Prepared, budget: int, args, seed_base: int, compiled: set) -> dict:
    r = prep.renderer
    npix = r.npix
    ids = jnp.arange(npix, dtype=jnp.int32)
    spp_max = max(1, args.render_paths // npix)
    lanes = min(args.lanes, spp_max * npix)
    names = list(r.scene.materials.names)
    ones = jax.tree_util.tree_map(jnp.ones_like, r.materials)
    res = {"name": case.name, "scene": case.scene, "camera": case.camera, "materials": case.materials,
           "tangents": case.tangents, "paths": 0, "renders": 0, "nan_values": 0, "inf_values": 0,
           "nan_tangents": 0, "inf_tangents": 0, "negative_values": 0, "wall_s": 0.0,
           "compile_s": None, "render_s": 0.0, "timed_paths": 0, "failures": []}
    t_case = time.perf_counter()
    k = 0
    last_note = t_case
    while res["paths"] < budget:
        spp = int(min(spp_max, -(-(budget - res["paths"]) // npix)))
        first_use = (case.scene, case.tangents) not in compiled
        if first_use:  # the compile, with one pass: timed apart from the renders after it
            spp = 1
            compiled.add((case.scene, case.tangents))
        ss = np.random.SeedSequence([seed_base, zlib.crc32(case.name.encode()), k])
        seed = int(ss.generate_state(1)[0])
        rng = np.random.default_rng(ss)
        rr, cam_info, keep = r, "scene", None
        if case.camera == "inside":
            cam, keep, label = inside_camera(rng, prep, k)
            rr = copy.copy(r)
            rr.frame = camera_frame(cam, r.width, r.height)
            cam_info = {"inside": label, "eye": cam.eye.tolist(), "target": cam.target.tolist(),
                        "up": cam.up.tolist(), "fov": cam.fov}
        table = random_table(rng, prep, keep) if case.materials == "random" else prep.base
        mats = device_table(table)

        def render(m, rr=rr, spp=spp, seed=seed):
            return rr.render_pixels_refill_jax(m, ids, jnp.int32(spp), jnp.uint32(seed), lanes=lanes)

        t0 = time.perf_counter()
        if case.tangents:
            val, tan = jax.jvp(render, (mats,), (ones,))
            val, tan = np.asarray(val), np.asarray(tan)
        else:
            val, tan = np.asarray(render(mats)), None
        dt = time.perf_counter() - t0
        if first_use:
            res["compile_s"] = dt
        else:
            res["render_s"] += dt
            res["timed_paths"] += spp * npix
        nv, iv = counts(val)
        nt, it = counts(tan) if tan is not None else (0, 0)
        res["negative_values"] += int((val < 0).sum())
        for key, c in (("nan_values", nv), ("inf_values", iv), ("nan_tangents", nt), ("inf_tangents", it)):
            res[key] += c
        if nv + iv + nt + it and len(res["failures"]) < MAX_FAILURES_KEPT:
            fail = {"render": k, "seed": seed, "spp": spp, "lanes": lanes, "size": [r.width, r.height],
                    "nan_values": nv, "inf_values": iv, "nan_tangents": nt, "inf_tangents": it,
                    "camera": cam_info, "materials": table_json(table, names),
                    "bad_values": first_bad(val, r.width)}
            if tan is not None:
                fail["bad_tangents"] = first_bad(tan, r.width)
            res["failures"].append(fail)
            print(f"  NON-FINITE in {case.name} render {k} (seed {seed}, spp {spp}): NaN v/t {nv}/{nt}, "
                  f"Inf v/t {iv}/{it}; its material table is in the report", flush=True)
        res["paths"] += spp * npix
        res["renders"] += 1
        k += 1
        if time.perf_counter() - last_note > 60.0:
            last_note = time.perf_counter()
            print(f"  ... {case.name}: {res['renders']} renders, {res['paths']:,} of {budget:,} paths, "
                  f"{last_note - t_case:.0f} s", flush=True)
    res["wall_s"] = time.perf_counter() - t_case
    res["paths_per_s"] = res["paths"] / res["wall_s"]
    res["render_paths_per_s"] = res["timed_paths"] / res["render_s"] if res["render_s"] > 0 else None
    return res


def total_of(results: list[dict]) -> dict:
    keys = ("paths", "renders", "nan_values", "inf_values", "nan_tangents", "inf_tangents", "negative_values",
            "wall_s")
    return {k: sum(c[k] for c in results) for k in keys}


def git(*cmd: str) -> str | None:
    try:
        return subprocess.run(["git", *cmd], cwd=ROOT, capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return None


def write_report(path: Path, report: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp:
        Path(tmp).write_text(json.dumps(report, indent=1))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--paths", type=parse_count, default=10**8, help="camera paths in all (default 1e8)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--size", type=int, default=32, help="film width and height (default 32)")
    ap.add_argument("--out", type=Path, default=ROOT / "results" / "soak.json")
    ap.add_argument("--only", action="append", default=[], metavar="TEXT",
                    help="run only the cases whose name contains TEXT (may be repeated)")
    ap.add_argument("--render-paths", type=parse_count, default=1 << 15,
                    help="paths per render at most, whole passes of the film (default 32768)")
    ap.add_argument("--lanes", type=parse_count, default=8192, help="lane-refill lanes (default 8192)")
    args = ap.parse_args()
    if args.size < 1:
        ap.error("--size must be >= 1")
    enable_compilation_cache()

    t_all = time.perf_counter()
    files = sorted((ROOT / "scenes").glob("*.toml"))
    scenes = {p.stem: prepare(p, args.size) for p in files}
    cases = [c for c in cases_for(scenes) if not args.only or any(s in c.name for s in args.only)]
    if not cases:
        ap.error(f"--only {args.only}: no case matches")
    npix = args.size * args.size
    per_case = -(-args.paths // len(cases))
    per_case = -(-per_case // npix) * npix  # whole passes of the film
    print(f"{len(cases)} cases over {len(scenes)} scenes, {per_case:,} paths each "
          f"({per_case * len(cases):,} in all), film {args.size}x{args.size}, seed {args.seed}", flush=True)

    package = Path(glasspt.__file__).resolve().parent
    if ROOT not in package.parents:  # e.g. a worktree run with another checkout's editable install
        print(f"warning: glasspt is imported from {package}, not from this checkout ({ROOT}); "
              f"run with PYTHONPATH={ROOT} to soak this checkout's code", flush=True)
    report = {"command": " ".join([Path(sys.argv[0]).name] + sys.argv[1:]), "git_commit": git("rev-parse", "HEAD"),
              "glasspt_package": str(package),
              "git_dirty": bool(git("status", "--porcelain", "--untracked-files=no")),
              "jax": jax.__version__, "device": str(jax.devices()[0]), "seed": args.seed, "size": args.size,
              "paths_requested": args.paths, "paths_per_case": per_case, "render_paths": args.render_paths,
              "lanes": args.lanes, "status": "running", "cases": []}
    results: list[dict] = report["cases"]
    compiled: set = set()
    for i, case in enumerate(cases):
        res = run_case(case, scenes[case.scene], per_case, args, args.seed, compiled)
        results.append(res)
        tot = total_of(results)
        bad = tot["nan_values"] + tot["inf_values"] + tot["nan_tangents"] + tot["inf_tangents"]
        tang = f"{res['nan_tangents']}/{res['inf_tangents']}" if case.tangents else "-"
        rate = f"{res['render_paths_per_s']:>8,.0f}" if res["render_paths_per_s"] else "       -"
        print(f"[{i + 1:>2}/{len(cases)}] {case.name:<32} {res['paths']:>11,} paths {res['renders']:>4} renders  "
              f"NaN/Inf values {res['nan_values']}/{res['inf_values']}  tangents {tang}  "
              f"{rate} paths/s {res['wall_s']:>7.1f} s | total {tot['paths']:,} paths, "
              f"{bad} non-finite, {time.perf_counter() - t_all:.0f} s", flush=True)
        report["total"] = tot
        report["wall_s"] = time.perf_counter() - t_all
        write_report(args.out, report)

    tot = report["total"]
    bad_cases = [c["name"] for c in results
                 if c["nan_values"] + c["inf_values"] + c["nan_tangents"] + c["inf_tangents"]]
    report["status"] = "done"
    report["nonfinite_cases"] = bad_cases
    report["wall_s"] = time.perf_counter() - t_all
    write_report(args.out, report)
    print(f"total: {tot['paths']:,} paths in {report['wall_s']:.0f} s; NaN values {tot['nan_values']}, "
          f"Inf values {tot['inf_values']}, NaN tangents {tot['nan_tangents']}, Inf tangents {tot['inf_tangents']}"
          f" (negative values {tot['negative_values']}); report {args.out}")
    if bad_cases:
        print(f"NON-FINITE values in {len(bad_cases)} case(s): {', '.join(bad_cases)} "
              "(the material tables that gave them are in the report)")
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
