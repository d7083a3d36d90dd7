"""Random test rays aimed at a triangle soup (for backend tests and benchmarks)."""

from __future__ import annotations

import numpy as np


def rays_toward_box(tris: np.ndarray, n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """``n`` rays (origins, unit directions), each (n, 3) float32, for the (T, 3, 3) soup ``tris``.

    Origins are uniform on the sphere of 1.5x the bounding box's half-diagonal about its centre;
    each direction points at a uniform random point of the bounding box, so most rays hit.
    """
    pts = tris.reshape(-1, 3)
    lo, hi = pts.min(0), pts.max(0)
    c, r = 0.5 * (lo + hi), 0.5 * np.linalg.norm(hi - lo)
    rng = np.random.default_rng(seed)
    u = rng.normal(size=(n, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    o = c + 1.5 * r * u
    d = lo + rng.random((n, 3)) * (hi - lo) - o
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    return o.astype(np.float32), d.astype(np.float32)
