"""Writing compiled scenes: GLB (primary), OBJ, PLY, STL; STEP and IFC through the optional extras.

GLB keeps one node per entity with its name, colour and, as glTF extras, the
entity's command, id, parameters, source line and per-triangle provenance
(``provenance``: ``[first triangle, count, entity label]`` runs). OBJ, PLY and
STL hold one mesh: the union of all nodes, so that it stays watertight when a
reader merges vertices; PLY carries per-face colours.

>>> from sslang import load_language
>>> from sslang.mesh.compiler import compile_scene
>>> scene = load_language().read("make_wall, id=0, a_x=0.0, a_y=0.0, a_z=0.0, b_x=4.0, b_y=0.0, "
...                              "b_z=0.0, height=2.5, thickness=0.0")
>>> tm = to_trimesh_scene(compile_scene(scene))
>>> list(tm.geometry), tm.geometry["wall_0"].metadata["extras"]["command"]
(['wall_0'], 'make_wall')
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from .. import __version__
from ..errors import SslangError
from ..output import atomic_path, write_atomic
from .bim import export_ifc
from .cad import export_step
from .kernel import check_watertight, mesh_arrays, repair_slivers

if TYPE_CHECKING:
    import trimesh

    from .compiler import CompiledScene

__all__ = ["FORMATS", "export", "file_kind", "to_trimesh_scene", "union_mesh"]

#: File types ``export`` writes, and the extra each needs beyond the core.
FORMATS = {"glb": "", "obj": "", "ply": "", "stl": "", "step": "cad", "ifc": "bim"}


def file_kind(path: str | Path, file_type: str | None = None) -> str:
    """The file type ``export`` writes to ``path``: ``file_type``, else the suffix (``.stp`` is step,
    ``.gltf`` glb), lower case; not checked against ``FORMATS``.

    >>> file_kind("scene.GLTF"), file_kind("scene.stp"), file_kind("scene.out", "PLY")
    ('glb', 'step', 'ply')
    """
    kind = (file_type or Path(path).suffix.lstrip(".")).lower()
    return {"stp": "step", "gltf": "glb"}.get(kind, kind)


def _json_value(v: object) -> object:
    if isinstance(v, bool | int | str) or v is None:
        return v
    if isinstance(v, float):
        return v
    return str(v)


def _provenance(model: CompiledScene, face_entity: np.ndarray) -> list[list[object]]:
    runs: list[list[object]] = []
    if len(face_entity) == 0:
        return runs
    # Python ints from the start: np.r_ and numpy scalars cost more than the whole loop.
    bounds = [0, *(np.flatnonzero(np.diff(face_entity)) + 1).tolist(), len(face_entity)]
    ents = face_entity[bounds[:-1]].tolist()
    for s, e, ent in zip(bounds[:-1], bounds[1:], ents, strict=True):
        runs.append([s, e - s, model.label(int(ent))])
    return runs


def to_trimesh_scene(model: CompiledScene) -> trimesh.Scene:
    """One named, coloured node per entity; command, id, parameters and provenance as extras."""
    import trimesh
    from trimesh.visual import TextureVisuals
    from trimesh.visual.material import PBRMaterial

    out = trimesh.Scene()
    for name, node in model.nodes.items():
        mesh = trimesh.Trimesh(node.vertices, node.faces, process=False)
        rgba = list(node.color)
        mat = PBRMaterial(
            name=name,
            baseColorFactor=rgba,
            metallicFactor=0.0,
            roughnessFactor=0.9,
            alphaMode="BLEND" if rgba[3] < 255 else None,
        )
        mesh.visual = TextureVisuals(material=mat)
        e = node.entity
        extras = {
            "command": e.command,
            "id": e.id,
            "params": {k: _json_value(v) for k, v in e.params.items()},
            "line": e.line,
            "members": [model.label(i) for i in node.members],
            "provenance": _provenance(model, node.face_entity),
        }
        if name.startswith(("floor_", "ceiling_")):
            extras = {
                "command": "slab",
                "id": None,
                "params": {},
                "line": 0,
                "members": extras["members"],
                "provenance": [[0, len(node.faces), name]],
            }
        mesh.metadata["extras"] = extras
        out.add_geometry(mesh, node_name=name, geom_name=name)
    out.metadata["sslang"] = {
        "version": __version__,
        "language": model.source.language.hash,
        "extensions": list(model.source.language.extensions),
        "source": model.source.filename,
    }
    return out


def union_mesh(model: CompiledScene) -> trimesh.Trimesh:
    """All nodes as one watertight solid; ``face_attributes["entity"]`` holds entity indices, colours per face."""
    import trimesh
    from manifold3d import Error, Manifold, OpType

    if not model.nodes:
        raise SslangError(f"{model.source.filename}: the scene has no solids to write")
    solids = list(model.manifolds.values())
    u = Manifold.batch_boolean(solids, OpType.Add) if len(solids) > 1 else solids[0]
    if u.status() != Error.NoError:
        raise SslangError(f"union of the scene failed ({u.status()})")
    verts, faces, ent = mesh_arrays(u, model.entity_of_original, 0)
    if check_watertight({"": (verts, faces)}):
        verts, faces, ent, _ = repair_slivers(u, verts, faces, ent)
    color_of = {}
    for node in model.nodes.values():
        for i in np.unique(node.face_entity):
            color_of.setdefault(int(i), node.color)
    palette = np.array(
        [color_of.get(i, (200, 200, 200, 255)) for i in range(max(color_of, default=0) + 1)], dtype=np.uint8
    )
    colors = palette[ent]
    out = trimesh.Trimesh(verts, faces, face_colors=colors, process=False)
    out.face_attributes["entity"] = ent
    return out


def export(model: CompiledScene, path: str | Path, file_type: str | None = None) -> Path:
    """Write ``model`` to ``path``; the type comes from the suffix unless ``file_type`` is given.

    Every mesh is checked watertight before it is written; the file is written atomically
    (:mod:`sslang.output`): a failure leaves no partial file. A scene with no solids is an error.
    """
    path = Path(path)
    kind = file_kind(path, file_type)
    if kind not in FORMATS:
        raise SslangError(f"{path}: unknown output type '{kind}' (use one of: {', '.join(FORMATS)})")
    if not model.nodes:
        n = len(model.source.entities)
        what = f"none of its {n} entities compiled to a solid" if n else "it has no entities"
        raise SslangError(f"{model.source.filename}: nothing to write to {path}: {what}")
    if kind in ("step", "ifc"):
        with atomic_path(path) as tmp:
            (export_step if kind == "step" else export_ifc)(model, tmp)
        return path
    if kind == "glb":
        data = to_trimesh_scene(model).export(file_type="glb")
    else:
        mesh = union_mesh(model)
        bad = check_watertight({"scene": (mesh.vertices, mesh.faces)})
        if bad:
            raise SslangError(f"{path}: the merged scene mesh is not watertight (a bug; please report the scene)")
        data = mesh.export(file_type=kind)
    return write_atomic(path, data if isinstance(data, bytes) else data.encode("utf-8"))
