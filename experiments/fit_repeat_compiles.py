"""What a second fit of one problem compiles: seconds, XLA compiles and memory maps per fit.

    python experiments/fit_repeat_compiles.py [--fits 3] [--size 16]

Fits the tests' small scene (a glass sphere before a red/blue backdrop, tests/test_fit.py) at
``--size`` x ``--size`` several times in one process, each from ior 1.45 without the global
step, same seed and settings (so the same fitted pixels), on a 256-spp target. Prints each
fit's wall seconds, the functions JAX compiled during it (``jax.log_compiles``) and the
process's memory maps after it (``/proc/self/maps``; Linux caps a process at
``vm.max_map_count``, 65530 by default, and the compile that crosses it aborts).
"""

from __future__ import annotations

import argparse
import collections
import logging
import sys
import tempfile
import time
from pathlib import Path

import jax

import glasspt
from glasspt.integrator.render import Renderer, enable_compilation_cache

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tests"))
from test_fit import SCENE  # noqa: E402


def memory_maps() -> int:
    with open("/proc/self/maps") as f:
        return sum(1 for _ in f)


class _Compiles(logging.Handler):
    def __init__(self) -> None:
        super().__init__()
        self.names: collections.Counter[str] = collections.Counter()

    def emit(self, record: logging.LogRecord) -> None:
        msg = record.getMessage()
        if msg.startswith("Compiling "):
            self.names[msg.split()[1]] += 1


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--fits", type=int, default=3)
    ap.add_argument("--size", type=int, default=16)
    args = ap.parse_args()
    enable_compilation_cache()
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "small.toml"
        path.write_text(SCENE.replace("width = 16", f"width = {args.size}")
                        .replace("height = 16", f"height = {args.size}"))
        scene = glasspt.load_scene(path)
    target, _ = Renderer(scene).render(256, seed=1)
    compiles = _Compiles()
    logging.getLogger("jax").addHandler(compiles)
    logging.getLogger("jax").propagate = False
    jax.config.update("jax_log_compiles", True)
    print(f"before the first fit: {memory_maps()} memory maps")
    for i in range(args.fits):
        compiles.names.clear()
        t0 = time.perf_counter()
        glasspt.fit(scene, target, ["glass.ior", "glass.Kt"], init={"glass.ior": 1.45}, global_step=False,
                    step_paths=64 * 100, seed=0)
        seconds = time.perf_counter() - t0
        big = {k: v for k, v in compiles.names.items() if "solver_step" in k or "lambda" in k or "_fn" in k}
        print(f"fit {i + 1}: {seconds:.1f} s, {sum(compiles.names.values())} compiles "
              f"(of the renders and solver step: {big or 'none'}), {memory_maps()} memory maps")


if __name__ == "__main__":
    main()
