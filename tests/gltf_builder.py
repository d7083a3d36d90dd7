"""Build small glTF 2.0 files for the tests with pygltflib (one buffer, float32 positions)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pygltflib


def write_gltf(path: Path, meshes: list[dict], materials: list[dict], camera: dict | None = None,
               extensions_used: tuple[str, ...] = ()) -> Path:
    """``meshes``: dicts with ``vertices`` (V, 3), ``faces`` (F, 3), optional ``normals`` (V, 3),
    ``material`` (index or None), optional ``translation``/``rotation``/``scale``/``matrix`` and
    ``name``. ``materials``: pygltflib.Material keyword dicts. ``camera``: ``yfov`` (radians),
    ``aspect``, and the node's ``translation``/``rotation``. Writes .glb or .gltf by suffix."""
    blob = bytearray()
    accessors, views = [], []

    def add(array: np.ndarray, kind: str, component: int, target: int) -> int:
        data = np.ascontiguousarray(array).tobytes()
        while len(blob) % 4:
            blob.append(0)
        views.append(pygltflib.BufferView(buffer=0, byteOffset=len(blob), byteLength=len(data), target=target))
        blob.extend(data)
        acc = pygltflib.Accessor(bufferView=len(views) - 1, componentType=component, count=len(array), type=kind)
        if kind == "VEC3":
            acc.min = np.asarray(array).min(axis=0).tolist()
            acc.max = np.asarray(array).max(axis=0).tolist()
        accessors.append(acc)
        return len(accessors) - 1

    nodes, gmeshes = [], []
    for m in meshes:
        pos = add(np.asarray(m["vertices"], np.float32), "VEC3", pygltflib.FLOAT, pygltflib.ARRAY_BUFFER)
        nrm = None
        if m.get("normals") is not None:
            nrm = add(np.asarray(m["normals"], np.float32), "VEC3", pygltflib.FLOAT, pygltflib.ARRAY_BUFFER)
        idx = add(np.asarray(m["faces"], np.uint32).reshape(-1), "SCALAR", pygltflib.UNSIGNED_INT,
                  pygltflib.ELEMENT_ARRAY_BUFFER)
        prim = pygltflib.Primitive(attributes=pygltflib.Attributes(POSITION=pos, NORMAL=nrm), indices=idx,
                                   material=m.get("material"))
        gmeshes.append(pygltflib.Mesh(primitives=[prim]))
        node = pygltflib.Node(mesh=len(gmeshes) - 1, name=m.get("name"))
        for key in ("translation", "rotation", "scale", "matrix"):
            if key in m:
                setattr(node, key, [float(x) for x in m[key]])
        nodes.append(node)
    cameras = []
    if camera is not None:
        cameras.append(pygltflib.Camera(type="perspective", perspective=pygltflib.Perspective(
            yfov=camera["yfov"], aspectRatio=camera.get("aspect"), znear=0.01)))
        node = pygltflib.Node(camera=0, name="camera")
        for key in ("translation", "rotation"):
            if key in camera:
                setattr(node, key, [float(x) for x in camera[key]])
        nodes.append(node)
    gltf = pygltflib.GLTF2(
        scene=0, scenes=[pygltflib.Scene(nodes=list(range(len(nodes))))], nodes=nodes, meshes=gmeshes,
        materials=[pygltflib.Material(**m) for m in materials], cameras=cameras, accessors=accessors,
        bufferViews=views, buffers=[pygltflib.Buffer(byteLength=len(blob))],
        extensionsUsed=list(extensions_used))
    gltf.set_binary_blob(bytes(blob))
    if Path(path).suffix == ".gltf":
        gltf.convert_buffers(pygltflib.BufferFormat.DATAURI)
    gltf.save(str(path))
    return Path(path)


def glass_material(name: str = "glass", ior: float = 1.4, colour=(0.5, 0.8, 0.9), distance: float = 0.5,
                   roughness: float = 0.0) -> dict:
    return {"name": name, "pbrMetallicRoughness": pygltflib.PbrMetallicRoughness(
        baseColorFactor=[1.0, 1.0, 1.0, 1.0], metallicFactor=0.0, roughnessFactor=roughness),
        "extensions": {"KHR_materials_transmission": {"transmissionFactor": 1.0},
                       "KHR_materials_volume": {"attenuationColor": list(colour), "attenuationDistance": distance,
                                                "thicknessFactor": 0.1},
                       "KHR_materials_ior": {"ior": ior}}}


GLASS_EXTENSIONS = ("KHR_materials_transmission", "KHR_materials_volume", "KHR_materials_ior")
