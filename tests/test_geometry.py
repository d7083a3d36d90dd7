"""Tests of glasspt.geometry: analytic primitives, gradients, and the mesh backends on the bunny."""

from __future__ import annotations

from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from glasspt.geometry import (
    MeshBackend,
    embree_available,
    intersect_quad,
    intersect_quads,
    intersect_sphere,
    intersect_spheres,
    intersect_triangle,
    make_backend,
    quad_normal,
    sphere_normal,
    triangle_hit_details,
)
from glasspt.geometry.bvh import STACK_SIZE, BVHBackend, build_bvh
from glasspt.geometry.closest import UNROLLED_MAX
from glasspt.geometry.rays import rays_toward_box

ROOT = Path(__file__).resolve().parents[1]
BUNNY = ROOT / "scenes" / "stanford-bunny.obj"

f32 = np.float32


def a(*x):
    return jnp.asarray(np.array(x, dtype=f32))


def all_finite(tree) -> bool:
    return all(bool(jnp.all(jnp.isfinite(x))) for x in jax.tree_util.tree_leaves(tree))


# ---------------------------------------------------------------------------------------------
# spheres


class TestSphere:
    c0 = a(0, 0, 0)

    def test_known_hit_and_non_unit_direction(self):
        assert float(intersect_sphere(a(0, 0, -5), a(0, 0, 1), self.c0, 1.0)) == pytest.approx(4.0)
        # t is in units of |d|
        assert float(intersect_sphere(a(0, 0, -5), a(0, 0, 2), self.c0, 1.0)) == pytest.approx(2.0)
        t = intersect_sphere(a(3, 1, -5), a(0, 0, 1), a(3, 1, 2), 2.0)
        assert float(t) == pytest.approx(5.0)

    def test_misses(self):
        assert float(intersect_sphere(a(0, 2, -5), a(0, 0, 1), self.c0, 1.0)) == np.inf
        # sphere behind the ray
        assert float(intersect_sphere(a(0, 0, 5), a(0, 0, 1), self.c0, 1.0)) == np.inf
        # zero direction
        assert float(intersect_sphere(a(0, 0, -5), a(0, 0, 0), self.c0, 1.0)) == np.inf

    def test_inside_returns_far_root(self):
        assert float(intersect_sphere(self.c0, a(0, 0, 1), self.c0, 1.0)) == pytest.approx(1.0)
        # just inside the surface (a pre-offset refracted ray): the far side
        t = intersect_sphere(a(0, 0, -1 + 1e-4), a(0, 0, 1), self.c0, 1.0)
        assert float(t) == pytest.approx(2.0 - 1e-4, rel=1e-5)
        # just outside, leaving: miss
        assert float(intersect_sphere(a(0, 0, 1 + 1e-4), a(0, 0, 1), self.c0, 1.0)) == np.inf

    def test_tangent_ray(self):
        t = intersect_sphere(a(0, 1, -5), a(0, 0, 1), self.c0, 1.0)
        assert float(t) == pytest.approx(5.0)
        assert float(intersect_sphere(a(0, 1.0001, -5), a(0, 0, 1), self.c0, 1.0)) == np.inf

    def test_small_distant_sphere_is_accurate(self):
        # b'^2 - a c cancels catastrophically here in float32; the pbrt-v4 form does not.
        t = intersect_sphere(a(0, 0, 0), a(0, 0, 1), a(0, 0, 1e4), 1e-2)
        assert np.isfinite(float(t))
        assert float(t) == pytest.approx(1e4 - 1e-2, abs=2e-3)
        t = intersect_sphere(a(0, 0, 0), a(0, 0, 1), a(0, 0.009, 1e4), 1e-2)
        assert np.isfinite(float(t))

    @pytest.mark.parametrize(
        "o, d",
        [
            ((0, 1, -5), (0, 0, 1)),  # tangent
            ((0, 2, -5), (0, 0, 1)),  # miss
            ((0, 0, 0), (0, 0, 1)),  # from the centre (f = 0)
            ((0, 0, -5), (0, 0, 1)),  # through the centre
            ((0, 0, -1), (0, 1, 0)),  # tangent at the origin itself (q = 0)
            ((0, 0, -5), (0, 0, 0)),  # zero direction
        ],
    )
    def test_gradients_finite(self, o, d):
        g = jax.grad(lambda o, d, c, r: jnp.where(jnp.isfinite(t := intersect_sphere(o, d, c, r)), t, 0.0),
                     argnums=(0, 1, 2, 3))(a(*o), a(*d), self.c0, jnp.float32(1.0))
        assert all_finite(g)

    def test_gradient_values(self):
        o, d, c, r = a(0.3, 0.2, -5), a(0, 0, 1), a(0, 0, 0), jnp.float32(1.0)
        g = jax.grad(intersect_sphere, argnums=(0, 2, 3))(o, d, c, r)
        # t = oz_dist - sqrt(r^2 - x^2 - y^2): dt/dr = -r/sqrt(r^2 - rho^2)
        s = np.sqrt(1 - 0.13)
        np.testing.assert_allclose(np.asarray(g[2]), -1 / s, rtol=1e-4)
        np.testing.assert_allclose(np.asarray(g[1]), [-0.3 / s, -0.2 / s, 1.0], rtol=1e-4)
        np.testing.assert_allclose(np.asarray(g[0]), [0.3 / s, 0.2 / s, -1.0], rtol=1e-4)

    def test_normal(self):
        n = sphere_normal(a(0, 0, 2), a(0, 0, 1), 1.0)
        np.testing.assert_allclose(np.asarray(n), [0, 0, 1], atol=1e-7)
        assert all_finite(jax.grad(lambda p: sphere_normal(p, p, 1.0)[0])(a(1, 2, 3)))

    def test_many_spheres(self):
        centers = jnp.asarray(np.array([[0, 0, 10], [0, 0, 5], [0, 3, 2]], f32))
        radii = jnp.asarray(np.array([1, 1, 0.5], f32))
        t, i = intersect_spheres(a(0, 0, 0), a(0, 0, 1), centers, radii)
        assert int(i) == 1 and float(t) == pytest.approx(4.0)
        t, i = intersect_spheres(a(0, 0, 0), a(1, 0, 0), centers, radii)
        assert int(i) == -1 and float(t) == np.inf
        t, i = intersect_spheres(a(0, 0, 0), a(1, 0, 0), jnp.zeros((0, 3)), jnp.zeros((0,)))
        assert int(i) == -1 and float(t) == np.inf
        ts, ids = jax.jit(jax.vmap(intersect_spheres, in_axes=(0, 0, None, None)))(
            jnp.zeros((2, 3)), jnp.asarray(np.array([[0, 0, 1], [0, 1, 0]], f32)), centers, radii
        )
        assert ids.tolist() == [1, -1]

    @pytest.mark.parametrize("count", [UNROLLED_MAX, UNROLLED_MAX + 1])
    def test_written_out_and_vmapped_candidates_agree(self, count):
        # Up to UNROLLED_MAX spheres each test is written out, above it they are vmapped: both
        # must pick the same sphere (ties to the lowest index: the last two spheres coincide)
        # at the same t as testing each sphere on its own.
        rng = np.random.default_rng(count)
        centers = rng.uniform(-3, 3, (count, 3)).astype(f32)
        centers[-1] = centers[-2]
        radii = rng.uniform(0.2, 0.8, count).astype(f32)
        radii[-1] = radii[-2]
        o = rng.uniform(-4, 4, (64, 3)).astype(f32)
        d = centers[rng.integers(0, count, 64)] - o
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        d[:4] = centers[-1] - o[:4]  # aimed at the coinciding pair
        d[:4] /= np.linalg.norm(d[:4], axis=1, keepdims=True)
        ts, ids = jax.jit(jax.vmap(intersect_spheres, in_axes=(0, 0, None, None)))(o, d, centers, radii)
        each = jax.vmap(jax.vmap(intersect_sphere, in_axes=(None, None, 0, 0)), in_axes=(0, 0, None, None))(
            o, d, centers, radii)
        each = np.asarray(each)
        assert ids.tolist() == [int(np.argmin(row)) if np.isfinite(row.min()) else -1 for row in each]
        # The same formula compiled into other fusions may round differently; the root's
        # cancellation (b' against sqrt(disc)) turns a few ulps of its inputs into up to ~10 of t.
        np.testing.assert_allclose(np.asarray(ts), each.min(axis=1), rtol=1e-5)
        assert (np.asarray(ids[:4]) == count - 2).all()


# ---------------------------------------------------------------------------------------------
# quads


class TestQuad:
    corner, e1, e2 = a(-1, -1, 0), a(2, 0, 0), a(0, 2, 0)

    def test_hit_front_and_back(self):
        t, u, v = intersect_quad(a(0.5, 0.5, -1), a(0, 0, 1), self.corner, self.e1, self.e2)
        assert (float(t), float(u), float(v)) == pytest.approx((1.0, 0.75, 0.75))
        t, u, v = intersect_quad(a(0.5, -0.5, 2), a(0, 0, -1), self.corner, self.e1, self.e2)
        assert (float(t), float(u), float(v)) == pytest.approx((2.0, 0.75, 0.25))
        np.testing.assert_allclose(np.asarray(quad_normal(self.e1, self.e2)), [0, 0, 1])

    def test_non_rectangular_parallelogram(self):
        e2 = a(1, 2, 0)  # sheared
        t, u, v = intersect_quad(a(1.5, 0.0, -1), a(0, 0, 1), self.corner, self.e1, e2)
        # p - corner = (2.5, 1) = u (2,0) + v (1,2) -> v = 0.5, u = 1.0
        assert (float(t), float(u), float(v)) == pytest.approx((1.0, 1.0, 0.5))
        t, _, _ = intersect_quad(a(-0.9, 0.9, -1), a(0, 0, 1), self.corner, self.e1, e2)
        assert float(t) == np.inf  # inside the bounding square, outside the parallelogram

    def test_misses_and_parallel(self):
        for o, d in [((1.5, 0, -1), (0, 0, 1)), ((0, 0, 1), (0, 0, 1)), ((0, 0, -1), (1, 0, 0)),
                     ((-2, 0, 0), (1, 0, 0))]:
            t, u, v = intersect_quad(a(*o), a(*d), self.corner, self.e1, self.e2)
            assert float(t) == np.inf and float(u) == 0 and float(v) == 0

    def test_gradients_finite(self):
        def f(o, d, c, e1, e2):
            t, u, v = intersect_quad(o, d, c, e1, e2)
            return jnp.where(jnp.isfinite(t), t, 0.0) + u + v

        for o, d in [((0.5, 0.5, -1), (0, 0, 1)), ((-2, 0, 0), (1, 0, 0)), ((1.0, 0.3, -1), (0, 0, 1))]:
            g = jax.grad(f, argnums=(0, 1, 2, 3, 4))(a(*o), a(*d), self.corner, self.e1, self.e2)
            assert all_finite(g)

    def test_many_quads(self):
        corners = jnp.stack([self.corner + a(0, 0, 3), self.corner + a(0, 0, 1)])
        e1 = jnp.stack([self.e1, self.e1])
        e2 = jnp.stack([self.e2, self.e2])
        t, i = intersect_quads(a(0, 0, 0), a(0, 0, 1), corners, e1, e2)
        assert int(i) == 1 and float(t) == pytest.approx(1.0)
        t, i = intersect_quads(a(0, 0, 0), a(0, 0, -1), corners, e1, e2)
        assert int(i) == -1 and float(t) == np.inf
        t, i = intersect_quads(a(0, 0, 0), a(0, 0, 1), jnp.zeros((0, 3)), jnp.zeros((0, 3)), jnp.zeros((0, 3)))
        assert int(i) == -1 and float(t) == np.inf


# ---------------------------------------------------------------------------------------------
# triangles


class TestTriangle:
    v0, v1, v2 = a(0, 0, 0), a(1, 0, 0), a(0, 1, 0)

    def test_hit_barycentrics_both_sides(self):
        t, b1, b2 = intersect_triangle(a(0.2, 0.3, -2), a(0, 0, 1), self.v0, self.v1, self.v2)
        assert (float(t), float(b1), float(b2)) == pytest.approx((2.0, 0.2, 0.3))
        t, b1, b2 = intersect_triangle(a(0.2, 0.3, 3), a(0, 0, -1), self.v0, self.v1, self.v2)
        assert (float(t), float(b1), float(b2)) == pytest.approx((3.0, 0.2, 0.3))

    def test_misses(self):
        for o, d in [((0.6, 0.6, -1), (0, 0, 1)),  # outside (b1 + b2 > 1)
                     ((0.2, 0.2, 1), (0, 0, 1)),  # behind
                     ((0.2, 0.2, 0), (1, 0, 0)),  # parallel, in the plane
                     ((0.2, 0.2, 1), (1, 1, 0)),  # parallel, off the plane
                     ((0.2, 0.2, 1), (0, 0, 0))]:  # zero direction
            t, b1, b2 = intersect_triangle(a(*o), a(*d), self.v0, self.v1, self.v2)
            assert float(t) == np.inf and float(b1) == 0 and float(b2) == 0

    def test_degenerate_triangle_misses(self):
        t, _, _ = intersect_triangle(a(0.2, 0, -1), a(0, 0, 1), self.v0, self.v1, a(2, 0, 0))
        assert float(t) == np.inf

    def test_edge_hit(self):
        t, b1, b2 = intersect_triangle(a(0.5, 0.5, -1), a(0, 0, 1), self.v0, self.v1, self.v2)
        assert float(t) == pytest.approx(1.0)

    def test_gradients(self):
        def t_of(o, d, v0, v1, v2):
            t, b1, b2 = intersect_triangle(o, d, v0, v1, v2)
            return jnp.where(jnp.isfinite(t), t, 0.0) + b1 + b2

        cases = [((0.2, 0.3, -2), (0, 0, 1)), ((0.2, 0.2, 0), (1, 0, 0)), ((0.6, 0.6, -1), (0, 0, 1)),
                 ((0.5, 0.5, -1), (0, 0, 1)), ((0.2, 0.2, 1), (0, 0, 0))]
        for o, d in cases:
            g = jax.grad(t_of, argnums=(0, 1, 2, 3, 4))(a(*o), a(*d), self.v0, self.v1, self.v2)
            assert all_finite(g), (o, d, g)
        # value check: plane z = h(v) through the vertices; moving v2 up by dz moves the hit
        # point's plane height by b2 dz, so dt/dv2_z = b2 / d_z
        g = jax.grad(lambda v2: intersect_triangle(a(0.2, 0.3, -2), a(0, 0, 1), self.v0, self.v1, v2)[0])(self.v2)
        np.testing.assert_allclose(np.asarray(g), [0, 0, 0.3], atol=1e-6)

    def test_hit_details(self):
        tri = jnp.stack([self.v0, self.v1, self.v2])
        normals = jnp.asarray(np.array([[0, 0, 1], [1, 0, 1], [0, 1, 1]], f32))
        o, d = a(0.2, 0.3, -2), a(0, 0, 1)
        t, p, ng, ns = triangle_hit_details(o, d, tri, normals, True)
        assert float(t) == pytest.approx(2.0)
        np.testing.assert_allclose(np.asarray(p), [0.2, 0.3, 0], atol=1e-6)
        np.testing.assert_allclose(np.asarray(ng), [0, 0, 1], atol=1e-7)  # winding, not flipped
        expect = 0.5 * np.array([0, 0, 1]) + 0.2 * np.array([1, 0, 1]) + 0.3 * np.array([0, 1, 1])
        np.testing.assert_allclose(np.asarray(ns), expect / np.linalg.norm(expect), rtol=1e-6)
        _, _, _, ns_flat = triangle_hit_details(o, d, tri, normals, False)
        np.testing.assert_allclose(np.asarray(ns_flat), [0, 0, 1], atol=1e-7)
        # reversed winding flips the geometric normal (the caller flips toward the ray)
        _, _, ng_r, _ = triangle_hit_details(o, d, tri[::-1], normals, False)
        np.testing.assert_allclose(np.asarray(ng_r), [0, 0, -1], atol=1e-7)
        # traced per-triangle smooth flag under vmap; zero normals for the flat one are fine
        tris = jnp.stack([tri, tri])
        nrm = jnp.stack([normals, jnp.zeros((3, 3))])
        out = jax.jit(jax.vmap(triangle_hit_details, in_axes=(None, None, 0, 0, 0)))(
            o, d, tris, nrm, jnp.array([True, False]))
        np.testing.assert_allclose(np.asarray(out[3][0]), np.asarray(ns), rtol=1e-6)
        np.testing.assert_allclose(np.asarray(out[3][1]), [0, 0, 1], atol=1e-7)

    def test_hit_details_gradients(self):
        tri = jnp.stack([self.v0, self.v1, self.v2])
        normals = jnp.asarray(np.array([[0, 0, 1], [1, 0, 1], [0, 1, 1]], f32))

        def loss(o, d, tri, normals, smooth):
            t, p, ng, ns = triangle_hit_details(o, d, tri, normals, smooth)
            return jnp.where(jnp.isfinite(t), t, 0.0) + jnp.sum(p) + jnp.sum(ng * ns)

        for o, d in [((0.2, 0.3, -2), (0, 0, 1)), ((0.2, 0.2, 0), (1, 0, 0)), ((2.0, 2.0, -1), (0, 0, 1))]:
            for smooth in (True, False, jnp.array(True)):
                g = jax.grad(loss, argnums=(0, 1, 2, 3))(a(*o), a(*d), tri, normals, smooth)
                assert all_finite(g)
        # t gradient agrees with intersect_triangle's where both hit
        g1 = jax.grad(lambda tri: triangle_hit_details(a(0.2, 0.3, -2), a(0, 0.1, 1), tri, normals, True)[0])(tri)
        g2 = jax.grad(lambda tri: intersect_triangle(a(0.2, 0.3, -2), a(0, 0.1, 1), *tri)[0])(tri)
        np.testing.assert_allclose(np.asarray(g1), np.asarray(g2), rtol=1e-5, atol=1e-7)


# ---------------------------------------------------------------------------------------------
# mesh backends on the bunny


def _np_closest(o: np.ndarray, d: np.ndarray, tris: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Independent float64 numpy Möller–Trumbore reference: (t, index) per ray."""
    v0 = tris[:, 0].astype(np.float64)
    e1 = tris[:, 1] - v0
    e2 = tris[:, 2] - v0
    ts, ids = [], []
    for oi, di in zip(o.astype(np.float64), d.astype(np.float64), strict=True):
        p = np.cross(di, e2)
        det = np.einsum("ij,ij->i", e1, p)
        ok = np.abs(det) > 1e-12 * np.linalg.norm(e1, axis=1) * np.linalg.norm(e2, axis=1)
        inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
        tv = oi - v0
        u = np.einsum("ij,ij->i", tv, p) * inv
        q = np.cross(tv, e1)
        v = (q @ di) * inv
        t = np.einsum("ij,ij->i", e2, q) * inv
        hit = ok & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 0)
        t = np.where(hit, t, np.inf)
        i = int(np.argmin(t))
        ts.append(t[i])
        ids.append(i if np.isfinite(t[i]) else -1)
    return np.array(ts), np.array(ids)


def _ray_t(o, d, tris, ids):
    """float64 plane-hit t of ray k with triangle ids[k] (inf for -1)."""
    out = np.full(len(ids), np.inf)
    for k, i in enumerate(ids):
        if i < 0:
            continue
        v0, v1, v2 = tris[i].astype(np.float64)
        n = np.cross(v1 - v0, v2 - v0)
        out[k] = np.dot(v0 - o[k], n) / np.dot(d[k], n)
    return out


@pytest.fixture(scope="module")
def bunny():
    import trimesh

    m = trimesh.load(BUNNY, force="mesh", process=False)
    tris = np.ascontiguousarray(np.asarray(m.vertices)[np.asarray(m.faces)], dtype=f32)
    o, d = rays_toward_box(tris, 2000, seed=0)
    # axis-aligned rays (zero direction components) through the bunny's box
    rng = np.random.default_rng(1)
    lo, hi = tris.reshape(-1, 3).min(0), tris.reshape(-1, 3).max(0)
    oa, da = [], []
    for k in range(120):
        ax, s = k % 3, 1.0 if (k // 3) % 2 == 0 else -1.0
        p = lo + rng.random(3) * (hi - lo)
        p[ax] = (lo[ax] - 0.05) if s > 0 else (hi[ax] + 0.05)
        dd = np.zeros(3)
        dd[ax] = s
        oa.append(p)
        da.append(dd)
    o = np.concatenate([o, np.array(oa, f32)])
    d = np.concatenate([d, np.array(da, f32)])
    return dict(tris=tris, o=o, d=d)


@pytest.fixture(scope="module")
def truth(bunny):
    """Brute-force ground truth (JAX, chunked), checked once against a numpy reference."""
    br = make_backend("brute", bunny["tris"])
    f = jax.jit(lambda o, d: jax.lax.map(lambda od: br.closest_t(*od), (o, d), batch_size=256))
    t, ids = f(bunny["o"], bunny["d"])
    return np.asarray(t), np.asarray(ids)


@pytest.fixture(scope="module")
def backends(bunny):
    out = {}
    out["bvh"] = make_backend("bvh", bunny["tris"])
    if embree_available():
        out["embree"] = make_backend("embree", bunny["tris"])
    return out


def _check_against_truth(name, ids, o, d, tris, t_true, ids_true, max_unexplained=0):
    ids = np.asarray(ids)
    assert ids.shape == ids_true.shape and ids.dtype == np.int32
    bad = np.nonzero(ids != ids_true)[0]
    unexplained = []
    for k in bad:
        t_a = _ray_t(o[k : k + 1], d[k : k + 1], tris, [ids[k]])[0]
        t_b = t_true[k]
        if np.isfinite(t_a) and np.isfinite(t_b) and abs(t_a - t_b) <= 1e-5 * max(abs(t_b), 1e-6):
            continue  # a tie (shared edge / vertex): equally close triangles
        unexplained.append((int(k), int(ids[k]), int(ids_true[k]), float(t_a), float(t_b)))
    assert len(unexplained) <= max_unexplained, f"{name}: {unexplained[:10]}"
    hit = ids >= 0
    t_hit = _ray_t(o[hit], d[hit], tris, ids[hit])
    np.testing.assert_allclose(t_hit, _ray_t(o[hit], d[hit], tris, ids_true[hit]), rtol=1e-4, atol=1e-7)
    return bad.size


def test_brute_matches_numpy_reference(bunny, truth):
    sel = np.r_[0:60, 2000:2060]
    t_np, ids_np = _np_closest(bunny["o"][sel], bunny["d"][sel], bunny["tris"])
    t, ids = truth
    np.testing.assert_array_equal(ids[sel], ids_np)
    hit = ids_np >= 0
    np.testing.assert_allclose(t[sel][hit], t_np[hit], rtol=1e-5)
    assert 0.3 < np.mean(ids >= 0) < 0.9


def test_bvh_build_structure(bunny, backends):
    tris = bunny["tris"]
    b = build_bvh(tris, max_leaf=4, n_bins=12)
    leaf = b.prim_count > 0
    assert b.prim_count.max() <= 4 and b.depth < STACK_SIZE
    assert sorted(b.prim_ids.tolist()) == list(range(len(tris)))
    assert b.prim_count[leaf].sum() == len(tris)
    lo, hi = tris.min(1), tris.max(1)
    start, cnt = b.prim_start[leaf], b.prim_count[leaf]
    owner = np.repeat(np.nonzero(leaf)[0], cnt)
    slots = np.concatenate([np.arange(s, s + c) for s, c in zip(start, cnt, strict=True)])
    prims = b.prim_ids[slots]
    assert np.all(lo[prims] >= b.bbox_min[owner]) and np.all(hi[prims] <= b.bbox_max[owner])
    inner = np.nonzero(~leaf)[0]
    for kid in (b.left[inner], b.right[inner]):
        assert np.all(b.bbox_min[kid] >= b.bbox_min[inner]) and np.all(b.bbox_max[kid] <= b.bbox_max[inner])


def test_bvh_matches_brute(bunny, truth, backends):
    f = jax.jit(jax.vmap(backends["bvh"].closest_t))
    t, ids = f(bunny["o"], bunny["d"])
    _check_against_truth("bvh", ids, bunny["o"], bunny["d"], bunny["tris"], *truth)
    # same Möller–Trumbore formula; XLA may fuse/contract it differently, so not bit for bit
    same = np.asarray(ids) == truth[1]
    np.testing.assert_allclose(np.asarray(t)[same], truth[0][same], rtol=1e-6)


@pytest.mark.skipif(not embree_available(), reason="embreex not installed")
def test_embree_matches_brute(bunny, truth, backends):
    f = jax.jit(jax.vmap(backends["embree"].closest_prim))
    ids = f(bunny["o"], bunny["d"])
    # Embree's watertight test may differ from Möller–Trumbore on a ray grazing an edge.
    _check_against_truth("embree", ids, bunny["o"], bunny["d"], bunny["tris"], *truth, max_unexplained=2)


@pytest.mark.parametrize("kind", ["bvh", "embree"])
def test_occlusion_query_matches_the_closest_hit(bunny, truth, backends, kind):
    """``occluded(o, d, tfar)`` is ``t_closest < tfar``: with ``tfar`` half and 1.5x the true
    distance of every ray that hits, +inf, and -1 (never occluded)."""
    if kind not in backends:
        pytest.skip("embreex not installed")
    be = backends[kind]
    t_true, ids = truth
    hit = ids >= 0
    o, d = jnp.asarray(bunny["o"]), jnp.asarray(bunny["d"])
    f = jax.jit(jax.vmap(be.occluded))
    t_fin = np.where(hit, t_true, 1.0).astype(f32)
    for tfar, expect in ((0.5 * t_fin, np.zeros_like(hit)), (1.5 * t_fin, hit),
                         (np.full(len(ids), np.inf, f32), hit), (np.full(len(ids), -1.0, f32), np.zeros_like(hit))):
        got = np.asarray(f(o, d, jnp.asarray(tfar)))
        assert got.dtype == bool
        # Embree's watertight test may disagree with Möller–Trumbore on rays grazing an edge
        assert np.sum(got != expect) <= (2 if kind == "embree" else 0), kind


@pytest.fixture(scope="module")
def small_mesh(bunny):
    """A few hundred bunny triangles, to exercise transformations without long compiles."""
    tris = bunny["tris"][::100].copy()
    o, d = rays_toward_box(tris, 64, seed=3)
    # aim 48 of the 64 rays at triangle centroids so that most of them hit
    rng = np.random.default_rng(4)
    tgt = tris[rng.integers(0, len(tris), 48)].mean(axis=1)
    d[:48] = tgt - o[:48]
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    br = make_backend("brute", tris)
    ids = np.asarray(jax.jit(jax.vmap(br.closest_prim))(o, d))
    assert (ids >= 0).sum() > 10
    kinds = ["bvh"] + (["embree"] if embree_available() else [])
    return dict(tris=tris, o=o, d=d, ids=ids, backends={k: make_backend(k, tris) for k in kinds})


@pytest.mark.parametrize("kind", ["bvh", "embree"])
def test_backend_transformations(small_mesh, kind):
    if kind not in small_mesh["backends"]:
        pytest.skip("embreex not installed")
    be: MeshBackend = small_mesh["backends"][kind]
    assert isinstance(be, MeshBackend) and be.name == kind and be.num_triangles == len(small_mesh["tris"])
    o, d, ids = jnp.asarray(small_mesh["o"]), jnp.asarray(small_mesh["d"]), small_mesh["ids"]
    # unbatched, jitted
    assert int(jax.jit(be.closest_prim)(o[5], d[5])) == ids[5]
    # nested vmap (8 x 8)
    nested = jax.jit(jax.vmap(jax.vmap(be.closest_prim)))(o.reshape(8, 8, 3), d.reshape(8, 8, 3))
    np.testing.assert_array_equal(np.asarray(nested).reshape(-1), ids)

    # vmap over rays of a fori_loop that re-traces from the same ray (the integrator's shape),
    # with the backend passed through jit as a pytree argument
    @jax.jit
    def loop(be, o, d):
        def one(o, d):
            return jax.lax.fori_loop(0, 2, lambda i, acc: acc + be.closest_prim(o, d), jnp.int32(0))

        return jax.vmap(one)(o, d)

    np.testing.assert_array_equal(np.asarray(loop(be, o, d)), 2 * ids)
    # one origin, many directions (only d batched)
    o0 = o[0]
    got = jax.jit(jax.vmap(be.closest_prim, in_axes=(None, 0)))(o0, d)
    br = make_backend("brute", small_mesh["tris"])
    want = jax.jit(jax.vmap(br.closest_prim, in_axes=(None, 0)))(o0, d)
    np.testing.assert_array_equal(np.asarray(got), np.asarray(want))


@pytest.mark.parametrize("kind", ["bvh", "embree", "brute"])
def test_backend_under_grad(small_mesh, kind):
    """Gradients flow to the vertices through triangle_hit_details, not through the backend."""
    if kind == "embree" and not embree_available():
        pytest.skip("embreex not installed")
    tris = jnp.asarray(small_mesh["tris"])
    be = small_mesh["backends"].get(kind) or make_backend(kind, small_mesh["tris"])
    o, d = jnp.asarray(small_mesh["o"]), jnp.asarray(small_mesh["d"])

    def loss(tris):
        def one(o, d):
            i = be.closest_prim(jax.lax.stop_gradient(o), jax.lax.stop_gradient(d))
            t, p, ng, ns = triangle_hit_details(o, d, tris[jnp.maximum(i, 0)], jnp.zeros((3, 3)), False)
            return jnp.where((i >= 0) & jnp.isfinite(t), t, 0.0)

        return jnp.sum(jax.vmap(one)(o, d))

    g = jax.jit(jax.grad(loss))(tris)
    assert all_finite(g) and float(jnp.abs(g).sum()) > 0


def test_bvh_plain_vmap_matches_wavefront(small_mesh):
    tris = small_mesh["tris"]
    plain = BVHBackend.from_vertices(tris, lanes=0)
    narrow = BVHBackend.from_vertices(tris, lanes=7)  # lanes << rays: many refills
    o, d = small_mesh["o"], small_mesh["d"]
    for be in (plain, narrow):
        np.testing.assert_array_equal(np.asarray(jax.jit(jax.vmap(be.closest_prim))(o, d)), small_mesh["ids"])


def test_bvh_degenerate_centroids():
    """Many triangles sharing one centroid force median splits; depth stays bounded."""
    rng = np.random.default_rng(0)
    base = np.array([[-1, -1.5, 0], [1, -1.5, 0], [0, 1.5, 0]], f32)  # bbox centre at 0
    scales = rng.uniform(0.5, 2.0, size=300).astype(f32)
    tris = (base[None] * scales[:, None, None]).astype(f32)  # coplanar, one shared centroid
    bvh = build_bvh(tris, max_leaf=4)
    assert bvh.depth < STACK_SIZE and bvh.prim_count.max() <= 4
    be = make_backend("bvh", tris)
    o, d = rays_toward_box(tris, 50, seed=5)
    ids = np.asarray(jax.jit(jax.vmap(be.closest_prim))(o, d))
    t_b, ids_b = jax.jit(jax.vmap(make_backend("brute", tris).closest_t))(o, d)
    # every triangle is coplanar -> every hit is a tie in t; compare hit/miss and t only
    np.testing.assert_array_equal(ids >= 0, np.asarray(ids_b) >= 0)
    hit = ids >= 0
    np.testing.assert_allclose(_ray_t(o[hit], d[hit], tris, ids[hit]), np.asarray(t_b)[hit], rtol=1e-5)


def test_make_backend_selection_and_empty():
    tri = np.array([[[0, 0, 0], [1, 0, 0], [0, 1, 0]]], f32)
    assert make_backend("auto", tri).name == "brute"
    big = np.repeat(tri, 65, axis=0) + np.arange(65, dtype=f32)[:, None, None]
    expect = "embree" if (embree_available() and jax.default_backend() == "cpu") else "bvh"
    assert make_backend("auto", big).name == expect
    assert make_backend("auto", big, device="cpu").name == expect
    with pytest.raises(ValueError):
        make_backend("optix", tri)
    with pytest.raises(ValueError):
        make_backend("bvh", np.zeros((4, 3), f32))
    o, d = jnp.zeros((3, 3)), jnp.tile(jnp.array([0.0, 0.0, 1.0]), (3, 1))
    kinds = ["brute", "bvh", "auto"] + (["embree"] if embree_available() else [])
    for kind in kinds:
        be = make_backend(kind, np.zeros((0, 3, 3), f32))
        assert be.num_triangles == 0
        assert np.asarray(jax.jit(jax.vmap(be.closest_prim))(o, d)).tolist() == [-1, -1, -1]
    # a single triangle, from both sides
    for kind in ["brute", "bvh"] + (["embree"] if embree_available() else []):
        be = make_backend(kind, tri)
        oo = jnp.asarray(np.array([[0.2, 0.2, -1], [0.2, 0.2, 1], [2, 2, -1]], f32))
        dd = jnp.asarray(np.array([[0, 0, 1], [0, 0, -1], [0, 0, 1]], f32))
        assert np.asarray(jax.jit(jax.vmap(be.closest_prim))(oo, dd)).tolist() == [0, 0, -1], kind


@pytest.mark.parametrize("kind", ["embree", "bvh", "brute"])
def test_inactive_and_nonfinite_rays_miss(kind):
    """Finished paths trace the inactive ray (o = d = 0); a NaN ray must miss too (and, for
    Embree, never reach it: its traversal of NaN rays is slow)."""
    if kind == "embree" and not embree_available():
        pytest.skip("embreex not installed")
    tri = np.array([[[-1, -1, 1], [1, -1, 1], [0, 1, 1]]], f32)
    be = make_backend(kind, tri)
    o = jnp.asarray(np.array([[0, 0, 0], [np.nan, 0, 0], [0, 0, 0], [0, 0, 0]], f32))
    d = jnp.asarray(np.array([[0, 0, 0], [0, 0, 1], [0, 0, np.inf], [0, 0, 1]], f32))
    ids = np.asarray(jax.jit(jax.vmap(be.closest_prim))(o, d))
    assert ids.tolist()[:3] == [-1, -1, -1] and ids[3] == 0
    occluded = np.asarray(jax.jit(jax.vmap(be.occluded))(o, d, jnp.full(4, jnp.inf)))
    assert occluded.tolist() == [False, False, False, True]
