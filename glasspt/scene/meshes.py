"""Loading, repairing and placing triangle meshes (OBJ, PLY, STL, ... through trimesh).

Pipeline for one ``[[shapes]] type = "mesh"`` entry (see :func:`load_mesh`):

1. read the file with trimesh (without its own processing), concatenating the parts of a
   multi-object file; keep the vertex normals the file carried, per face corner;
2. repair, in the file's own coordinates: merge duplicate vertices, drop degenerate and
   duplicate faces, close every hole (boundary loop) with a fan of triangles about a new vertex
   at the loop's centroid, then make the winding consistent and outward
   (:func:`trimesh.repair.fix_normals`);
3. place it: ``p_world = R @ (S @ p) + t`` with ``S = diag(scale)``,
   ``R = Rz @ Ry @ Rx`` (rotate about X first, then Y, then Z; angles in degrees, about the
   origin) and ``t = translate``. Normals are transformed by the inverse transpose and
   renormalised; a mirroring scale (odd number of negative factors) reverses the winding so
   normals still point out.

Every failure is a :class:`~glasspt.errors.SceneError` at the field ``shapes[i].file``.
"""

from __future__ import annotations

import logging
import os
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import networkx as nx
import numpy as np
import trimesh

from glasspt.errors import SceneError

from .types import MeshInfo

__all__ = [
    "PlacedMesh",
    "RepairedMesh",
    "close_holes",
    "load_mesh",
    "place_mesh",
    "place_mesh_affine",
    "read_and_repair",
    "repair",
    "rotation_matrix",
]

_log = logging.getLogger(__name__)

_AREA_EPS = 1e-20  # |cross| (twice the area) below this, in file units^2, is degenerate


@dataclass(frozen=True)
class RepairedMesh:
    """A repaired mesh in the file's own coordinates (float64).

    ``corner_normals[f, k]`` is the unit shading normal at corner ``k`` of face ``f``: the
    file's normal where the file had them, otherwise trimesh's (angle-weighted) vertex normal of
    the repaired mesh.
    """

    vertices: np.ndarray  # (V, 3) float64
    faces: np.ndarray  # (F, 3) int64, outward winding
    corner_normals: np.ndarray  # (F, 3, 3) float64
    watertight: bool
    holes_filled: int
    had_vertex_normals: bool


@dataclass(frozen=True)
class PlacedMesh:
    """A mesh in world space, ready for :class:`~glasspt.scene.types.Triangles`."""

    vertices: np.ndarray  # (T, 3, 3) float32
    normals: np.ndarray  # (T, 3, 3) float32, unit, outward
    smooth: bool
    info: MeshInfo


def rotation_matrix(degrees: np.ndarray | Sequence[float]) -> np.ndarray:
    """``Rz @ Ry @ Rx`` for angles ``[rx, ry, rz]`` in degrees (right-handed, counter-clockwise
    looking down each axis towards the origin): applied to a column vector it rotates about X
    first, then Y, then Z. Returns a (3, 3) float64 matrix."""
    rx, ry, rz = np.radians(np.asarray(degrees, dtype=np.float64))
    cx, sx, cy, sy, cz, sz = np.cos(rx), np.sin(rx), np.cos(ry), np.sin(ry), np.cos(rz), np.sin(rz)
    mx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    my = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    mz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return mz @ my @ mx


# --------------------------------------------------------------------------------------------
# reading


def _cached_vertex_normals(mesh: trimesh.Trimesh) -> np.ndarray | None:
    """The vertex normals a file loader gave trimesh, or None if trimesh would compute them.

    trimesh keeps loaded normals only in its cache; there is no public query for "were these
    loaded", hence the private attribute (guarded, so a trimesh change only loses file normals).
    """
    try:
        n = mesh._cache.cache.get("vertex_normals")
    except AttributeError:  # pragma: no cover - depends on trimesh internals
        return None
    if n is None:
        return None
    n = np.asarray(n, dtype=np.float64)
    if n.shape != mesh.vertices.shape:
        return None
    return n


def _read(file: Path, scene_file: str, field: str) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Read a mesh file: (vertices (V,3), faces (F,3), per-corner file normals (F,3,3) or None)."""
    if not file.exists():
        raise SceneError(scene_file, field, f"mesh file not found: {file}")
    if not file.is_file():
        raise SceneError(scene_file, field, f"not a file: {file}")
    try:
        loaded = trimesh.load(str(file), process=False)
    except Exception as e:  # trimesh raises many types for unreadable files
        msg = " ".join(str(e).split()) or type(e).__name__
        raise SceneError(scene_file, field, f"cannot read mesh {file.name}: {msg}") from None

    if isinstance(loaded, trimesh.Scene):
        parts = [g for g in loaded.dump() if isinstance(g, trimesh.Trimesh)]
    elif isinstance(loaded, trimesh.Trimesh):
        parts = [loaded]
    else:
        parts = []
    parts = [p for p in parts if len(p.faces) > 0]
    if not parts:
        raise SceneError(scene_file, field, f"mesh {file.name} has no triangle faces")

    verts, faces, normals = [], [], []  # normals: (F, 3, 3) corner normals of the parts that have them
    offset = 0
    all_normals = True
    for p in parts:
        v = np.asarray(p.vertices, dtype=np.float64)
        f = np.asarray(p.faces, dtype=np.int64)
        n = _cached_vertex_normals(p)
        all_normals &= n is not None
        verts.append(v)
        faces.append(f + offset)
        if n is not None:
            normals.append(n[f])
        offset += len(v)
    v = np.concatenate(verts)
    f = np.concatenate(faces)
    if f.ndim != 2 or f.shape[1] != 3 or f.min() < 0 or f.max() >= len(v):
        raise SceneError(scene_file, field, f"mesh {file.name} has invalid face indices")
    if not np.all(np.isfinite(v)):
        raise SceneError(scene_file, field, f"mesh {file.name} has non-finite (NaN/Inf) vertex coordinates")
    cn = np.concatenate(normals) if all_normals else None
    if cn is not None:
        length = np.linalg.norm(cn, axis=-1)
        if not np.all(np.isfinite(cn)) or np.any(length < 1e-12):
            _log.warning("%s: unusable vertex normals in file (NaN or zero); computing them", file)
            cn = None
        else:
            cn = cn / length[..., None]
    return v, f, cn


# --------------------------------------------------------------------------------------------
# repair


def _merge_vertices(v: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Merge vertices with identical coordinates (after rounding to trimesh's merge tolerance)
    and drop unreferenced ones; face order is kept."""
    used = np.unique(f)
    digits = max(0, int(-np.log10(trimesh.tol.merge)))
    key = np.round(v[used], digits) + 0.0  # + 0.0 folds -0.0 into 0.0
    _, first, inverse = np.unique(key, axis=0, return_index=True, return_inverse=True)
    remap = np.zeros(len(v), dtype=np.int64)
    remap[used] = inverse.reshape(-1)
    return v[used][first], remap[f]


def _valid_faces(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    """Mask of faces to keep: not degenerate (repeated vertex or ~zero area) and not a duplicate
    of an earlier face (same vertex set)."""
    repeated = (f[:, 0] == f[:, 1]) | (f[:, 1] == f[:, 2]) | (f[:, 0] == f[:, 2])
    tri = v[f]
    area2 = np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    keep = ~repeated & (area2 > _AREA_EPS)
    idx = np.flatnonzero(keep)
    _, first = np.unique(np.sort(f[idx], axis=1), axis=0, return_index=True)
    out = np.zeros(len(f), dtype=bool)
    out[idx[first]] = True
    return out


def close_holes(v: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, np.ndarray, int]:
    """Close every hole of a triangle mesh.

    Boundary edges are the edges used by exactly one face. They are grouped into holes (the
    connected components of the boundary-edge graph), and each hole is closed with a fan of
    triangles about a new vertex at the centroid of its boundary vertices. Each fan triangle
    traverses its boundary edge opposite to the face that owns it, ``(b, a, centre)`` for a face
    edge ``a -> b``, so its winding agrees with that neighbour.

    Returns (vertices, faces, number of holes closed); the input faces come first, in order.
    """
    edges = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])  # directed
    lo_hi = np.sort(edges, axis=1)
    key = lo_hi[:, 0] * np.int64(len(v)) + lo_hi[:, 1]  # one int64 per undirected edge (V < 3e9)
    _, inverse, counts = np.unique(key, return_inverse=True, return_counts=True)
    boundary = edges[counts[inverse.reshape(-1)] == 1]
    if len(boundary) == 0:
        return v, f, 0

    graph = nx.Graph()
    graph.add_edges_from(map(tuple, boundary.tolist()))
    component = {}
    holes = 0
    new_vertices = []
    for comp in nx.connected_components(graph):
        if len(comp) < 3:  # pragma: no cover - a boundary component always has >= 3 vertices
            continue
        ids = np.fromiter(comp, dtype=np.int64)
        centre_index = len(v) + holes
        new_vertices.append(v[ids].mean(axis=0))
        for i in ids.tolist():
            component[i] = centre_index
        holes += 1
    if holes == 0:  # pragma: no cover
        return v, f, 0
    centres = np.array([component.get(a, -1) for a in boundary[:, 0].tolist()], dtype=np.int64)
    ok = centres >= 0
    fan = np.stack([boundary[ok, 1], boundary[ok, 0], centres[ok]], axis=1)
    return np.concatenate([v, np.asarray(new_vertices)]), np.concatenate([f, fan]), holes


def _corner_permutation(before: np.ndarray, after: np.ndarray) -> np.ndarray:
    """For faces re-ordered in place (flips, rotations), ``perm[f, k]`` is the corner of
    ``before[f]`` that holds vertex ``after[f, k]``."""
    match = after[:, :, None] == before[:, None, :]
    return np.argmax(match, axis=2)


def read_and_repair(file: Path, scene_file: str = "<scene>", field: str = "file", close: bool = True
                    ) -> RepairedMesh:
    """Read ``file`` and repair it (steps 1-2 of the module docstring), in file coordinates;
    ``close=False`` leaves its holes open (an open opaque surface, as other renderers draw it)."""
    v, f, file_normals = _read(file, scene_file, field)
    return repair(v, f, file_normals, file.name, scene_file, field, close)


def repair(v: np.ndarray, f: np.ndarray, file_normals: np.ndarray | None, name: str, scene_file: str = "<scene>",
           field: str = "file", close: bool = True) -> RepairedMesh:
    """Repair a mesh given as arrays (step 2 of the module docstring): vertices (V, 3), faces
    (F, 3) and per-corner unit normals (F, 3, 3) or None; ``name`` names it in errors."""
    v = np.asarray(v, dtype=np.float64)
    f = np.asarray(f, dtype=np.int64)
    v, f = _merge_vertices(v, f)
    keep = _valid_faces(v, f)
    f = f[keep]
    if file_normals is not None:
        file_normals = file_normals[keep]
    if len(f) == 0:
        raise SceneError(scene_file, field, f"mesh {name} has only degenerate faces")
    n_orig = len(f)

    v, f, holes = close_holes(v, f) if close else (v, f, 0)

    mesh = trimesh.Trimesh(vertices=v, faces=f, process=False)
    before = f.copy()
    trimesh.repair.fix_normals(mesh, multibody=True)
    after = np.asarray(mesh.faces, dtype=np.int64)
    watertight = bool(mesh.is_watertight)

    computed = np.asarray(mesh.vertex_normals, dtype=np.float64)[after]  # (F, 3, 3)
    if file_normals is None:
        corner_normals = computed
    else:
        perm = _corner_permutation(before[:n_orig], after[:n_orig])
        fn = np.take_along_axis(file_normals, perm[:, :, None], axis=1)
        # the file's normals may all point inwards (inverted mesh): flip them as a whole.
        face_n = np.asarray(mesh.face_normals, dtype=np.float64)[:n_orig]
        if np.sum(np.einsum("fkc,fc->fk", fn, face_n)) < 0:
            fn = -fn
        corner_normals = np.concatenate([fn, computed[n_orig:]])
    length = np.linalg.norm(corner_normals, axis=-1, keepdims=True)
    bad = ~np.isfinite(length) | (length < 1e-12)
    if np.any(bad):  # isolated vertices of zero-area fans etc.: fall back to the face normal
        face_n = np.broadcast_to(np.asarray(mesh.face_normals)[:, None, :], corner_normals.shape)
        corner_normals = np.where(bad, face_n, corner_normals)
        length = np.linalg.norm(corner_normals, axis=-1, keepdims=True)
    corner_normals = corner_normals / np.maximum(length, 1e-300)

    return RepairedMesh(
        vertices=np.asarray(mesh.vertices, dtype=np.float64),
        faces=after,
        corner_normals=corner_normals,
        watertight=watertight,
        holes_filled=holes,
        had_vertex_normals=file_normals is not None,
    )


# A few repaired meshes, keyed by (resolved path, mtime, size): scenes often share one mesh.
_CACHE: OrderedDict[tuple[str, int, int, bool], RepairedMesh] = OrderedDict()
_CACHE_SIZE = 4
_CACHE_MAX_FACES = 500_000


def _read_and_repair_cached(file: Path, scene_file: str, field: str, close: bool = True) -> RepairedMesh:
    try:
        st = os.stat(file)
    except OSError:
        return read_and_repair(file, scene_file, field, close)  # raises the proper SceneError
    key = (str(file.resolve()), st.st_mtime_ns, st.st_size, close)
    hit = _CACHE.get(key)
    if hit is not None:
        _CACHE.move_to_end(key)
        return hit
    mesh = read_and_repair(file, scene_file, field, close)
    if len(mesh.faces) > _CACHE_MAX_FACES:  # a float64 copy of a huge mesh is not worth keeping
        return mesh
    _CACHE[key] = mesh
    while len(_CACHE) > _CACHE_SIZE:
        _CACHE.popitem(last=False)
    return mesh


# --------------------------------------------------------------------------------------------
# placing


def place_mesh(
    mesh: RepairedMesh,
    scale: np.ndarray | float = 1.0,
    rotate: np.ndarray | Sequence[float] = (0.0, 0.0, 0.0),
    translate: np.ndarray | Sequence[float] = (0.0, 0.0, 0.0),
    normals: str = "vertex",
    file: str = "",
) -> PlacedMesh:
    """Apply scale, rotation (degrees, X then Y then Z, about the origin) and translation.

    ``normals="face"`` uses each triangle's geometric normal at its three corners and marks the
    triangles not smooth; ``"vertex"`` keeps the per-corner normals, transformed by the inverse
    transpose of the linear part. All scale factors must be non-zero.
    """
    s = np.broadcast_to(np.asarray(scale, dtype=np.float64), (3,))
    if np.any(s == 0):
        raise ValueError("scale factors must be non-zero")
    r = rotation_matrix(rotate)
    return place_mesh_affine(mesh, r @ np.diag(s), translate, normals, file, normal_matrix=r @ np.diag(1.0 / s))


def place_mesh_affine(mesh: RepairedMesh, linear: np.ndarray, translate: np.ndarray | Sequence[float],
                      normals: str = "vertex", file: str = "", normal_matrix: np.ndarray | None = None
                      ) -> PlacedMesh:
    """Apply ``p_world = linear @ p + translate`` (``linear`` (3, 3), invertible); normals are
    transformed by ``normal_matrix`` (default the inverse transpose of ``linear``); winding as
    in :func:`place_mesh`."""
    linear = np.asarray(linear, dtype=np.float64)
    if not abs(np.linalg.det(linear)) > 0:
        raise ValueError("the transform is singular (a zero scale)")
    if normal_matrix is None:
        normal_matrix = np.linalg.inv(linear).T
    t = np.asarray(translate, dtype=np.float64)

    tri = mesh.vertices[mesh.faces] @ linear.T + t  # (T, 3, 3)
    nrm = mesh.corner_normals @ normal_matrix.T
    if np.linalg.det(linear) < 0:  # mirrored: reverse winding to keep it outward
        tri = tri[:, ::-1]
        nrm = nrm[:, ::-1]
    smooth = normals == "vertex"
    if not smooth:
        fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        nrm = np.repeat(fn[:, None, :], 3, axis=1)
    length = np.linalg.norm(nrm, axis=-1, keepdims=True)
    nrm = nrm / np.maximum(length, 1e-300)

    info = MeshInfo(
        file=file,
        triangles=len(tri),
        watertight=mesh.watertight,
        holes_filled=mesh.holes_filled,
        had_vertex_normals=mesh.had_vertex_normals,
    )
    return PlacedMesh(
        vertices=np.ascontiguousarray(tri, dtype=np.float32),
        normals=np.ascontiguousarray(nrm, dtype=np.float32),
        smooth=smooth,
        info=info,
    )


def load_mesh(
    file: str | Path,
    scene_file: str = "<scene>",
    field: str = "file",
    scale: np.ndarray | float = 1.0,
    rotate: np.ndarray | Sequence[float] = (0.0, 0.0, 0.0),
    translate: np.ndarray | Sequence[float] = (0.0, 0.0, 0.0),
    normals: str = "vertex",
    matrix: np.ndarray | None = None,
    close: bool = True,
) -> PlacedMesh:
    """Read, repair and place one mesh file (see the module docstring); ``matrix`` (4, 4), an
    affine transform, replaces scale, rotate and translate.

    ``scene_file`` and ``field`` only name the place of an error, e.g. ``shapes[3].file``.
    Repaired meshes are cached per (path, mtime, size), so several scenes sharing a mesh repair
    it once per process.
    """
    path = Path(file)
    mesh = _read_and_repair_cached(path, scene_file, field, close)
    try:
        if matrix is not None:
            placed = place_mesh_affine(mesh, matrix[:3, :3], matrix[:3, 3], normals, file=str(path))
        else:
            placed = place_mesh(mesh, scale, rotate, translate, normals, file=str(path))
    except ValueError as e:
        raise SceneError(scene_file, field, str(e)) from None
    if not np.all(np.isfinite(placed.vertices)):
        raise SceneError(scene_file, field, "mesh coordinates overflow float32 after the transform")
    return placed
