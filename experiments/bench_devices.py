"""Samples/s from 1 to 2 host devices, and from 1 to 2 processes (jax.distributed on 127.0.0.1).

Usage: .venv/bin/python experiments/bench_devices.py [--scene scenes/scene1.toml] [--size 128]
       [--spp 64] [--batch-paths 65536]

- devices: one process started with ``XLA_FLAGS=--xla_force_host_platform_device_count=2``
  renders with ``devices=1`` and ``devices="all"`` (the same renderer, each warmed up by a first
  render so compilation is excluded; best of 2);
- processes: one process, then two processes joined through a coordinator on 127.0.0.1, each
  rendering its share; each process warms up with a first render, then times a second one by
  the wall clock (round agreements included). Two processes' samples/s is all samples over the
  slower process's time.

Every run also checks that its image equals the single-device one bit for bit. Results are
printed as JSON lines and as a markdown table.
"""

from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _renderer(args, devices=None):
    import glasspt
    from glasspt.integrator.render import Renderer

    scene = glasspt.load_scene(args.scene)
    return Renderer(scene, width=args.size, height=args.size, batch_paths=args.batch_paths, devices=devices)


def child_devices(args) -> dict:
    import hashlib

    import numpy as np

    r1 = _renderer(args)
    r2 = r1.with_devices("all")
    out = {"local_devices": len(r2.device_plan.devices)}
    images = {}
    for name, r in (("1 device", r1), ("2 devices", r2)):
        r.render(args.spp, 0)  # compile on every device
        best = min(_timed(r, args.spp) for _ in range(2))
        images[name] = r.render(args.spp, 0)[0]
        out[name] = args.spp * r.npix / best
    out["equal"] = bool(np.array_equal(images["1 device"], images["2 devices"]))
    out["digest"] = hashlib.sha256(images["1 device"].tobytes()).hexdigest()
    return out


def _timed(r, spp) -> float:
    t0 = time.perf_counter()
    r.render_progressive(spp, 0)
    return time.perf_counter() - t0


def child_process(args) -> dict:
    import hashlib

    if args.num_processes > 1:
        from glasspt.integrator.devices import initialize_distributed

        initialize_distributed(f"127.0.0.1:{args.port}", args.num_processes, args.process_id)
    r = _renderer(args)
    r.render(args.spp, 0)
    t0 = time.perf_counter()
    res = r.render_progressive(args.spp, 0)
    wall = time.perf_counter() - t0
    return {"wall_s": wall, "digest": hashlib.sha256(res.image.tobytes()).hexdigest(), "npix": r.npix}


def _run(cmd, env=None) -> subprocess.Popen:
    return subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _result(p: subprocess.Popen) -> dict:
    out, err = p.communicate()
    if p.returncode != 0:
        raise SystemExit(err[-3000:])
    return json.loads(out.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scene", default=str(ROOT / "scenes" / "scene1.toml"))
    ap.add_argument("--size", type=int, default=128)
    ap.add_argument("--spp", type=int, default=64)
    ap.add_argument("--batch-paths", type=int, default=1 << 16)
    ap.add_argument("--child", choices=("devices", "process"), help=argparse.SUPPRESS)
    ap.add_argument("--port", type=int, default=0, help=argparse.SUPPRESS)
    ap.add_argument("--num-processes", type=int, default=1, help=argparse.SUPPRESS)
    ap.add_argument("--process-id", type=int, default=0, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child == "devices":
        print(json.dumps(child_devices(args)))
        return
    if args.child == "process":
        print(json.dumps(child_process(args)))
        return

    base = [sys.executable, __file__, "--scene", args.scene, "--size", str(args.size), "--spp", str(args.spp),
            "--batch-paths", str(args.batch_paths)]
    env2 = dict(os.environ)
    env2["XLA_FLAGS"] = (env2.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2").strip()
    dev = _result(_run(base + ["--child", "devices"], env2))
    print(json.dumps(dev), flush=True)

    one = _result(_run(base + ["--child", "process"]))
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    procs = [_run(base + ["--child", "process", "--port", str(port), "--num-processes", "2", "--process-id", str(i)])
             for i in range(2)]
    two = [_result(p) for p in procs]
    paths = args.spp * one["npix"]
    rate1 = paths / one["wall_s"]
    rate2 = paths / max(t["wall_s"] for t in two)
    equal = one["digest"] == two[0]["digest"] == dev["digest"]
    print(json.dumps({"1 process": rate1, "2 processes": rate2, "equal": equal}), flush=True)
    print(f"\nscene {Path(args.scene).name}, {args.size}x{args.size}, {args.spp} spp, batches of "
          f"{args.batch_paths:,} paths\n")
    print("| run | samples/s | ratio | image equal to 1 device |")
    print("|---|---|---|---|")
    print(f"| 1 host device | {dev['1 device']:,.0f} | 1.00 | — |")
    print(f"| 2 host devices | {dev['2 devices']:,.0f} | {dev['2 devices'] / dev['1 device']:.2f} | {dev['equal']} |")
    print(f"| 1 process | {rate1:,.0f} | 1.00 | — |")
    print(f"| 2 processes | {rate2:,.0f} | {rate2 / rate1:.2f} | {equal} |")


if __name__ == "__main__":
    main()
