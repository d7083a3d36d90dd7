"""Millions of triangles: load, build, memory, rays/s and a render, for the bunny and the bunny
subdivided to 4.5 million triangles, on each mesh backend.

Usage: .venv/bin/python experiments/scale_mesh.py [--levels 0,1,2,3] [--rays 200000]
       [--backends embree,bvh] [--out out/scale]

The subdivided meshes (each triangle split into 4 at its edge midpoints, trimesh's
``subdivide``; level 3 = 69,451 x 64 = 4.4 M triangles before hole filling) are written as binary
PLY files under ``--out`` (not committed), with a scene that is ``bunny_room.toml`` with the
bunny replaced. Each (level, backend) runs in a fresh process, so load time and memory are
those of a cold start:

- ``load``: ``glasspt.load_scene`` (read, repair, place), seconds, and resident memory after it;
- ``build``: ``Renderer(...)`` (device arrays of the scene and the backend's acceleration
  structure), seconds, resident memory after it and peak resident memory;
- ``Mrays/s``: ``jit(vmap(backend.closest_prim))`` on ``--rays`` rays from a sphere around
  the mesh toward uniform points of its bounding box (compile excluded, best of 2), and for the
  BVH the mean number of nodes a ray pops;
- ``samples/s``: a 128x128, 4 spp render of the scene (compile excluded).

Results go to ``--out``/scale_mesh.json and are printed as a markdown table.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]


def rss_mib() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    return float("nan")


def peak_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def make_mesh(level: int, out: Path) -> Path:
    """The bunny subdivided ``level`` times, as binary PLY (level 0: the bundled OBJ)."""
    if level == 0:
        return ROOT / "scenes" / "stanford-bunny.obj"
    path = out / f"bunny_sub{level}.ply"
    if not path.exists():
        import trimesh

        m = trimesh.load(ROOT / "scenes" / "stanford-bunny.obj", force="mesh", process=False)
        v, f = np.asarray(m.vertices), np.asarray(m.faces)
        for _ in range(level):
            v, f = trimesh.remesh.subdivide(v, f)
        trimesh.Trimesh(v, f, process=False).export(path)
    return path


def make_scene(mesh: Path, out: Path, level: int) -> Path:
    text = (ROOT / "scenes" / "bunny_room.toml").read_text()
    text = text.replace('file = "stanford-bunny.obj"', f'file = "{mesh.resolve()}"')
    assert str(mesh.resolve()) in text
    path = out / f"bunny_room_sub{level}.toml"
    path.write_text(text)
    return path


def measure(scene_path: str, backend: str, n_rays: int) -> dict:
    """One cold run (call in a fresh process)."""
    import jax

    import glasspt
    from glasspt.geometry.rays import rays_toward_box
    from glasspt.integrator.render import Renderer

    res: dict = {"backend": backend}
    t0 = time.perf_counter()
    scene = glasspt.load_scene(scene_path)
    res["load_s"] = time.perf_counter() - t0
    res["triangles"] = int(scene.triangles.vertices.shape[0])
    res["rss_after_load_mib"] = rss_mib()
    t0 = time.perf_counter()
    r = Renderer(scene, width=128, height=128, backend=backend)
    res["build_s"] = time.perf_counter() - t0
    res["rss_after_build_mib"] = rss_mib()
    res["peak_after_build_mib"] = peak_mib()

    tris = np.asarray(scene.triangles.vertices, np.float32)
    o, d = rays_toward_box(tris, n_rays)
    be = r.mesh_backend
    if backend == "bvh":
        f = jax.jit(jax.vmap(lambda a, b: be.traverse(a, b)[1:]))
    else:
        f = jax.jit(jax.vmap(be.closest_prim))
    oj, dj = jax.device_put(o), jax.device_put(d)
    exe = f.lower(oj, dj).compile()
    best = np.inf
    for _ in range(2):
        t0 = time.perf_counter()
        out = jax.block_until_ready(exe(oj, dj))
        best = min(best, time.perf_counter() - t0)
    prim = np.asarray(out[0] if backend == "bvh" else out)
    res["mrays_per_s"] = n_rays / best / 1e6
    res["hit_fraction"] = float(np.mean(prim >= 0))
    if backend == "bvh":
        res["mean_steps"] = float(np.mean(np.asarray(out[1])))
        res["bvh_depth"] = be.depth
    r.render(4, 0)  # compile
    _, st = r.render(4, 1)
    res["samples_per_s"] = st.samples_per_s
    res["peak_mib"] = peak_mib()
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--levels", default="0,1,2,3")
    ap.add_argument("--backends", default="embree,bvh")
    ap.add_argument("--rays", type=int, default=200_000)
    ap.add_argument("--out", default=str(ROOT / "out" / "scale"))
    ap.add_argument("--child", nargs=3, metavar=("SCENE", "BACKEND", "RAYS"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        print(json.dumps(measure(args.child[0], args.child[1], int(args.child[2]))))
        return
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    for level in [int(x) for x in args.levels.split(",")]:
        t0 = time.perf_counter()
        mesh = make_mesh(level, out)
        gen_s = time.perf_counter() - t0
        scene = make_scene(mesh, out, level)
        for backend in args.backends.split(","):
            p = subprocess.run([sys.executable, __file__, "--child", str(scene), backend, str(args.rays)],
                               capture_output=True, text=True)
            if p.returncode != 0:
                print(p.stderr[-3000:], file=sys.stderr)
                raise SystemExit(f"level {level} {backend} failed")
            row = json.loads(p.stdout.strip().splitlines()[-1])
            row.update(level=level, mesh=mesh.name, mesh_mib=mesh.stat().st_size / 2**20, generate_s=gen_s)
            rows.append(row)
            print(json.dumps(row), flush=True)
            (out / "scale_mesh.json").write_text(json.dumps(rows, indent=1))
    print("\n| triangles | backend | load s | build s | RSS after build MiB | peak MiB | Mrays/s | "
          "BVH steps/ray | samples/s |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        steps = f"{r['mean_steps']:.1f}" if "mean_steps" in r else "—"
        print(f"| {r['triangles']:,} | {r['backend']} | {r['load_s']:.1f} | {r['build_s']:.1f} | "
              f"{r['rss_after_build_mib']:,.0f} | {r['peak_mib']:,.0f} | {r['mrays_per_s']:.3f} | {steps} | "
              f"{r['samples_per_s']:,.0f} |")


if __name__ == "__main__":
    main()
