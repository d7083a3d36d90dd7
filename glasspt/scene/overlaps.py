"""Which dielectric shapes of a scene meet or nest: the check behind the rule that they must not.

The renderer has no stack of media: a segment is attenuated by the dielectric whose *back* face
ends it, and a refraction takes the far side of the surface it hits to be air (see
:mod:`glasspt.integrator.path`). Two dielectrics that overlap, touch, or lie one inside the
other are therefore rendered with wrong media, silently; the loader rejects them instead.

A solid is a sphere (centre, radius) or a triangle soup (a mesh, or a box's 12 triangles), all
in world space, float64. For each pair whose bounds overlap the tests are exact up to float64
rounding of float32 inputs:

- sphere / sphere: ``|c1 - c2| <= r1 + r2`` (squared; exact for float32 inputs);
- sphere / triangles: the sphere's surface meets a triangle when the triangle's nearest point
  lies within ``r`` of the centre and its farthest vertex does not; with no such triangle, the
  mesh is inside when a triangle is, and the sphere is inside when the mesh's winding number
  about the centre is >= 1/2;
- triangles / triangles: candidate pairs from a bounding-box subdivision, then an exact
  triangle-triangle test (non-coplanar pairs: an edge of one meets the other; coplanar pairs:
  in the plane); with no meeting pair, one is inside the other when the winding number of a
  vertex of each connected component of one, about the other, is >= 1/2.

Surfaces that only touch count as meeting.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh

__all__ = ["Solid", "find_overlap", "pair_relation", "triangles_meet"]

_LEAF_PAIRS = 1 << 16  # triangle pairs tested at once, below which a box is not split further
_MAX_DEPTH = 24  # box subdivisions at most


@dataclass(frozen=True)
class Solid:
    """One dielectric shape: entry ``index`` of the scene's shapes, of type ``kind``."""

    index: int
    kind: str  # "sphere" | "box" | "mesh"
    name: str | None = None
    center: np.ndarray | None = None  # (3,) for a sphere
    radius: float = 0.0
    triangles: np.ndarray | None = None  # (T, 3, 3) for a mesh or box

    @property
    def what(self) -> str:
        """``sphere "red sphere"``, or ``sphere`` when unnamed."""
        return f'{self.kind} "{self.name}"' if self.name else self.kind

    @property
    def label(self) -> str:
        """``shapes[3] (sphere "red sphere")``."""
        return f"shapes[{self.index}] ({self.what})"

    @property
    def sphere_center(self) -> np.ndarray:
        """``center``, for a sphere (a solid without triangles has one)."""
        if self.center is None:
            raise ValueError(f"{self.label}: a solid without triangles needs a center")
        return self.center

    @property
    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        if self.triangles is None:
            return self.sphere_center - self.radius, self.sphere_center + self.radius
        v = self.triangles.reshape(-1, 3)
        return v.min(0), v.max(0)


def find_overlap(solids: list[Solid]) -> tuple[Solid, Solid, str] | None:
    """The first pair (in file order) that meets or nests, with :func:`pair_relation`'s word."""
    for j in range(len(solids)):
        for i in range(j):
            how = pair_relation(solids[i], solids[j])
            if how is not None:
                return solids[i], solids[j], how
    return None


def pair_relation(a: Solid, b: Solid) -> str | None:
    """``"overlaps"`` (the surfaces meet), ``"is inside"`` / ``"contains"`` (b relative to a),
    or None (apart)."""
    (alo, ahi), (blo, bhi) = a.bounds, b.bounds
    if np.any(ahi < blo) or np.any(bhi < alo):
        return None
    ta, tb = a.triangles, b.triangles
    if ta is None:
        return _spheres(a, b) if tb is None else _sphere_triangles(a.sphere_center, a.radius, tb)
    if tb is None:
        return _flip(_sphere_triangles(b.sphere_center, b.radius, ta))
    return _triangles(ta, tb)


def _flip(how: str | None) -> str | None:
    if how is None:
        return None
    return {"is inside": "contains", "contains": "is inside"}.get(how, how)


def _spheres(a: Solid, b: Solid) -> str | None:
    d2 = float(np.sum((a.sphere_center - b.sphere_center) ** 2))
    if d2 > (a.radius + b.radius) ** 2:
        return None
    if d2 < (a.radius - b.radius) ** 2:
        return "is inside" if b.radius < a.radius else "contains"
    return "overlaps"


def _sphere_triangles(c: np.ndarray, r: float, tri: np.ndarray) -> str | None:
    """b = the triangles, relative to the sphere (c, r)."""
    near = _point_triangle_distance(c, tri)
    far = np.sqrt(np.max(np.sum((tri - c) ** 2, axis=-1), axis=-1))
    if np.any((near <= r) & (far >= r)):
        return "overlaps"
    if np.any(far < r):
        return "is inside"
    return "contains" if _winding_number(c[None], tri)[0] >= 0.5 else None


def _triangles(a: np.ndarray, b: np.ndarray) -> str | None:
    """b relative to a."""
    if _any_triangles_meet(a, b):
        return "overlaps"
    if np.any(_winding_number(_component_points(b), a) >= 0.5):
        return "is inside"
    if np.any(_winding_number(_component_points(a), b) >= 0.5):
        return "contains"
    return None


# --------------------------------------------------------------------------------------------
# points and triangles


def _point_triangle_distance(p: np.ndarray, tri: np.ndarray) -> np.ndarray:
    """(T,) distance from the point ``p`` (3,) to each closed triangle of ``tri`` (T, 3, 3)."""
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    n = np.cross(b - a, c - a)
    n2 = np.sum(n * n, axis=-1)
    h = np.sum((p - a) * n, axis=-1)
    q = p - (h / np.where(n2 > 0, n2, 1.0))[:, None] * n  # p projected on the plane
    inside = (n2 > 0) & np.all(
        [np.sum(np.cross(e1 - e0, q - e0) * n, axis=-1) >= 0 for e0, e1 in ((a, b), (b, c), (c, a))], axis=0)
    plane = np.abs(h) / np.sqrt(np.where(n2 > 0, n2, 1.0))
    edges = np.min([_point_segment_distance(p, e0, e1) for e0, e1 in ((a, b), (b, c), (c, a))], axis=0)
    return np.where(inside, plane, edges)


def _point_segment_distance(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    d = b - a
    d2 = np.sum(d * d, axis=-1)
    s = np.clip(np.sum((p - a) * d, axis=-1) / np.where(d2 > 0, d2, 1.0), 0.0, 1.0)
    return np.linalg.norm(p - (a + s[:, None] * d), axis=-1)


def _winding_number(points: np.ndarray, tri: np.ndarray, chunk: int = 1 << 18) -> np.ndarray:
    """(P,) generalized winding number of the triangles about each point: the sum of their
    signed solid angles over 4 pi (Van Oosterom and Strackee 1983): 1 inside a closed outward
    mesh, 0 outside."""
    out = np.zeros(len(points))
    step = max(1, chunk // max(len(tri), 1))
    for k in range(0, len(points), step):
        r = tri[None] - points[k:k + step, None, None]  # (P, T, 3 corners, 3)
        a, b, c = r[..., 0, :], r[..., 1, :], r[..., 2, :]
        la, lb, lc = (np.linalg.norm(x, axis=-1) for x in (a, b, c))
        num = np.sum(a * np.cross(b, c), axis=-1)
        den = (la * lb * lc + np.sum(a * b, axis=-1) * lc + np.sum(a * c, axis=-1) * lb
               + np.sum(b * c, axis=-1) * la)
        out[k:k + step] = np.sum(2.0 * np.arctan2(num, den), axis=-1) / (4.0 * np.pi)
    return out


def _component_points(tri: np.ndarray) -> np.ndarray:
    """One vertex of each connected component (triangles sharing a vertex position)."""
    mesh = trimesh.Trimesh(tri.reshape(-1, 3), np.arange(3 * len(tri)).reshape(-1, 3), process=True)
    labels = trimesh.graph.connected_component_labels(mesh.face_adjacency, node_count=len(mesh.faces))
    _, first = np.unique(labels, return_index=True)
    return mesh.vertices[mesh.faces[first, 0]]


# --------------------------------------------------------------------------------------------
# triangle pairs


def _any_triangles_meet(a: np.ndarray, b: np.ndarray) -> bool:
    """Whether a triangle of ``a`` (A, 3, 3) meets (crosses or touches) one of ``b``."""
    alo, ahi, blo, bhi = a.min(1), a.max(1), b.min(1), b.max(1)
    lo, hi = np.maximum(alo.min(0), blo.min(0)), np.minimum(ahi.max(0), bhi.max(0))
    ia = np.flatnonzero(np.all((alo <= hi) & (ahi >= lo), axis=1))
    ib = np.flatnonzero(np.all((blo <= hi) & (bhi >= lo), axis=1))
    stack = [(ia, ib, lo, hi, 0)]
    while stack:
        ia, ib, lo, hi, depth = stack.pop()
        if len(ia) == 0 or len(ib) == 0:
            continue
        if len(ia) * len(ib) <= _LEAF_PAIRS or depth >= _MAX_DEPTH:
            if _leaf_meets(a, b, ia, ib, (alo, ahi, blo, bhi)):
                return True
            continue
        halves = []
        for sub_lo, sub_hi in _split(lo, hi):
            sa = ia[np.all((alo[ia] <= sub_hi) & (ahi[ia] >= sub_lo), axis=1)]
            sb = ib[np.all((blo[ib] <= sub_hi) & (bhi[ib] >= sub_lo), axis=1)]
            halves.append((sa, sb, sub_lo, sub_hi, depth + 1))
        if any(len(h[0]) == len(ia) and len(h[1]) == len(ib) for h in halves):  # splitting gains nothing
            if _leaf_meets(a, b, ia, ib, (alo, ahi, blo, bhi)):
                return True
            continue
        stack.extend(halves)
    return False


def _split(lo: np.ndarray, hi: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
    """The two halves of the box [lo, hi] across its longest axis."""
    axis = np.arange(3) == int(np.argmax(hi - lo))
    mid = 0.5 * (lo + hi)
    return [(lo, np.where(axis, mid, hi)), (np.where(axis, mid, lo), hi)]


def _leaf_meets(a, b, ia, ib, boxes, chunk: int = _LEAF_PAIRS) -> bool:
    """The exact test on the pairs of ``ia`` x ``ib`` whose triangle bounds overlap."""
    alo, ahi, blo, bhi = boxes
    step = max(1, chunk // len(ib))
    for k in range(0, len(ia), step):
        pa = np.repeat(ia[k:k + step], len(ib))
        pb = np.tile(ib, len(pa) // len(ib))
        keep = np.all((alo[pa] <= bhi[pb]) & (ahi[pa] >= blo[pb]), axis=1)
        if np.any(keep) and np.any(triangles_meet(a[pa[keep]], b[pb[keep]])):
            return True
    return False


def _orient3d(a, b, c, d) -> np.ndarray:
    """Signed volume (times 6) of the tetrahedron (a, b, c, d): > 0 when d lies on the side of
    the plane (a, b, c) that its normal (b - a) x (c - a) points to."""
    return np.sum(np.cross(b - a, c - a) * (d - a), axis=-1)


def triangles_meet(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """(N,) whether closed triangles ``p[i]`` and ``q[i]`` (N, 3, 3) share a point."""
    sp = np.stack([_orient3d(q[:, 0], q[:, 1], q[:, 2], p[:, k]) for k in range(3)], axis=1)
    sq = np.stack([_orient3d(p[:, 0], p[:, 1], p[:, 2], q[:, k]) for k in range(3)], axis=1)
    apart = np.all(sp > 0, 1) | np.all(sp < 0, 1) | np.all(sq > 0, 1) | np.all(sq < 0, 1)
    coplanar = np.all(sp == 0, 1)
    meet = np.zeros(len(p), bool)
    crossing = ~apart & ~coplanar
    if np.any(crossing):
        meet[crossing] = _edges_meet_triangle(p[crossing], q[crossing]) | _edges_meet_triangle(q[crossing], p[crossing])
    if np.any(coplanar):
        meet[coplanar] = _coplanar_meet(p[coplanar], q[coplanar])
    return meet


def _edges_meet_triangle(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Whether an edge of ``p`` that is not in ``q``'s plane meets the closed triangle ``q``."""
    out = np.zeros(len(p), bool)
    a, b, c = q[:, 0], q[:, 1], q[:, 2]
    for i, j in ((0, 1), (1, 2), (2, 0)):
        s, e = p[:, i], p[:, j]
        ds, de = _orient3d(a, b, c, s), _orient3d(a, b, c, e)
        spans = (ds * de <= 0) & ~((ds == 0) & (de == 0))
        v = np.stack([_orient3d(s, e, a, b), _orient3d(s, e, b, c), _orient3d(s, e, c, a)], axis=1)
        through = np.all(v >= 0, 1) | np.all(v <= 0, 1)
        out |= spans & through
    return out


def _coplanar_meet(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Whether coplanar closed triangles meet, in the plane of the two axes that ``q``'s normal
    is least along."""
    n = np.abs(np.cross(q[:, 1] - q[:, 0], q[:, 2] - q[:, 0]))
    drop = np.argmax(n, axis=1)
    keep = np.array([[1, 2], [0, 2], [0, 1]])[drop]
    rows = np.arange(len(p))[:, None, None]
    p2 = p[rows, np.arange(3)[None, :, None], keep[:, None, :]]
    q2 = q[rows, np.arange(3)[None, :, None], keep[:, None, :]]
    out = _point_in_triangle_2d(p2[:, 0], q2) | _point_in_triangle_2d(q2[:, 0], p2)
    for i, j in ((0, 1), (1, 2), (2, 0)):
        for k, m in ((0, 1), (1, 2), (2, 0)):
            out |= _segments_meet_2d(p2[:, i], p2[:, j], q2[:, k], q2[:, m])
    return out


def _orient2d(a, b, c) -> np.ndarray:
    return (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (b[:, 1] - a[:, 1]) * (c[:, 0] - a[:, 0])


def _point_in_triangle_2d(x: np.ndarray, t: np.ndarray) -> np.ndarray:
    o = np.stack([_orient2d(t[:, 0], t[:, 1], x), _orient2d(t[:, 1], t[:, 2], x), _orient2d(t[:, 2], t[:, 0], x)], 1)
    return np.all(o >= 0, 1) | np.all(o <= 0, 1)


def _segments_meet_2d(a, b, c, d) -> np.ndarray:
    """Whether the closed segments ab and cd share a point (collinear overlaps included)."""
    d1, d2, d3, d4 = _orient2d(c, d, a), _orient2d(c, d, b), _orient2d(a, b, c), _orient2d(a, b, d)
    proper = (d1 * d2 < 0) & (d3 * d4 < 0)

    def on(s, e, x, o):  # x collinear with s e (o == 0) and within its bounds
        return (o == 0) & np.all((np.minimum(s, e) <= x) & (x <= np.maximum(s, e)), axis=1)

    return proper | on(c, d, a, d1) | on(c, d, b, d2) | on(a, b, c, d3) | on(a, b, d, d4)
