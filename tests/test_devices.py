"""Sample batches dealt to 2 host devices, and to 2 processes joined by jax.distributed on
127.0.0.1, give exactly (``array_equal``) the single-device image for the same seed: every batch
runs the same compiled function wherever it runs and the accumulator's integer sum does not
depend on the order (see glasspt/integrator/devices.py). The differentiable pixel render the
fit uses, sharded over 2 devices, agrees with one device up to float32 rounding, values and
forward-mode tangents.

Host devices come from ``XLA_FLAGS=--xla_force_host_platform_device_count=2``, which only acts
before JAX starts (and glasspt edits XLA_FLAGS at import), so those renders run in a subprocess.
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from scale_scene import write_scale_scene

from glasspt.cli import main
from glasspt.io import read_exr_rgb

ROOT = Path(__file__).resolve().parent.parent

TWO_DEVICES = r"""
import json, sys
import numpy as np
import glasspt, jax
from glasspt.integrator.render import Renderer
scene = glasspt.load_scene(sys.argv[1])
out = {"devices": len(jax.devices())}
for backend in ("embree", "bvh"):
    one = Renderer(scene, width=8, height=8, backend=backend, batch_paths=64 * 2)
    two = one.with_devices("all")  # same backend: device 0's executable is shared
    a, _ = one.render(6, 11)
    b, st = two.render(6, 11)
    out[backend] = {"equal": bool(np.array_equal(a, b)), "rounds": st.batches,
                    "used": len(two.device_plan.devices), "mean": float(a.mean())}
# the fit's path: render_pixels_jax splits each batch's passes over the devices (shard_map) under
# jit, jvp and vmap; the same paths summed in another order, so equal up to float32 rounding
import jax.numpy as jnp
r1 = Renderer(glasspt.load_scene(sys.argv[2]), width=8, height=8, max_depth=3, rr_depth=4)  # no mesh
r2 = r1.with_devices("all")
ids = jnp.arange(0, 64, 2, dtype=jnp.int32)
sel = jax.lax.stop_gradient(r1.materials)
def px(r, kt):
    return r.render_pixels_jax(r1.materials._replace(Kt=r1.materials.Kt * kt), ids, 6, 2, select=sel)
cols = [jax.jit(jax.vmap(lambda t, r=r: jax.jvp(lambda k: px(r, k), (jnp.float32(1.0),), (t,))))(jnp.ones(2))
        for r in (r1, r2)]
out["pixels"] = [np.asarray(c[0][0]).tolist() for c in cols]
out["tangents"] = [np.asarray(c[1][0]).tolist() for c in cols]
print(json.dumps(out))
"""


def _env(extra_flags: str = "") -> dict:
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    env["XLA_FLAGS"] = (env.get("XLA_FLAGS", "") + " " + extra_flags).strip()
    return env


@pytest.mark.slow
def test_two_host_devices_equal_one(tmp_path):
    (tmp_path / "mesh").mkdir()
    scene = write_scale_scene(tmp_path / "mesh", mesh=True)
    plain = write_scale_scene(tmp_path)
    res = subprocess.run([sys.executable, "-c", TWO_DEVICES, str(scene), str(plain)], cwd=ROOT, capture_output=True,
                         text=True, timeout=600, env=_env("--xla_force_host_platform_device_count=2"))
    assert res.returncode == 0, res.stderr[-2000:]
    out = json.loads(res.stdout.strip().splitlines()[-1])
    assert out["devices"] == 2
    for backend in ("embree", "bvh"):
        r = out[backend]
        # 3 batches of 2 passes on 2 devices: 2 rounds, and the image is not empty
        assert r["used"] == 2 and r["rounds"] == 2 and r["mean"] > 0, r
        assert r["equal"], backend
    # 6 passes over 2 devices: 3 each. Each pixel sums 6 float32 path values in another order:
    # the difference is below 6 * 2^-24 of the sum of |values|; rtol 1e-5 is 20x that bound.
    a, b = (np.array(x) for x in out["pixels"])
    assert np.abs(a).max() > 0
    np.testing.assert_allclose(b, a, rtol=1e-5, atol=1e-6)
    ta, tb = (np.array(x) for x in out["tangents"])
    assert np.abs(ta).max() > 0
    np.testing.assert_allclose(tb, ta, rtol=1e-5, atol=1e-6)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow
def test_two_processes_equal_one(tmp_path):
    # the settings of test_progressive's CLI test, so that the single-process render below shares
    # its compiled function (Embree and the BVH on several devices are covered above)
    scene = write_scale_scene(tmp_path)
    common = [str(scene), "--batch-paths", "512"]
    port = _free_port()
    procs = [
        subprocess.Popen(
            [sys.executable, "-m", "glasspt.cli", "render", *common, "-o", str(tmp_path / f"p{i}.exr"),
             "--coordinator", f"127.0.0.1:{port}", "--num-processes", "2", "--process-id", str(i)],
            cwd=ROOT, env=_env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        for i in range(2)
    ]
    logs = [p.communicate(timeout=600) for p in procs]
    for p, (_, err) in zip(procs, logs, strict=True):
        assert p.returncode == 0, err[-2000:]
    assert "x 2 processes" in logs[0][0]
    assert not (tmp_path / "p1.exr").exists()  # only process 0 writes
    assert main(["render", *common, "-o", str(tmp_path / "single.exr")]) == 0
    assert np.array_equal(read_exr_rgb(tmp_path / "p0.exr"), read_exr_rgb(tmp_path / "single.exr"))


def test_device_and_process_arguments_are_one_line_errors(tmp_path, capsys):
    scene = write_scale_scene(tmp_path)
    cases = [
        (["--devices", "3"], "--devices: 3 requested, 1 local device(s) available"),
        (["--devices", "many"], "--devices: expected 'all' or a positive integer, got 'many'"),
        (["--coordinator", "nohost"], "--coordinator, --num-processes and --process-id go together"),
        (["--coordinator", "bad", "--num-processes", "2", "--process-id", "0"], "--coordinator: expected HOST:PORT"),
        (["--coordinator", "127.0.0.1:1", "--num-processes", "2", "--process-id", "2"],
         "--process-id: must be in 0..1 (got 2)"),
    ]
    for extra, message in cases:
        assert main(["render", str(scene), "-o", str(tmp_path / "x.exr"), *extra]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("glasspt: error: ") and message in err[0], (extra, err)
    assert not (tmp_path / "x.exr").exists()
