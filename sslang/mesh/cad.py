"""The B-rep route (build123d / OpenCascade, extra ``sslang[cad]``): STEP export.

The same :class:`~sslang.mesh.geometry.Part` lists the mesh compiler uses are
evaluated as exact solids: each node is the fusion of its parts minus its
cutters, named and coloured as in GLB. STEP is written in metres.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ..errors import SslangError

if TYPE_CHECKING:
    from .compiler import CompiledScene
    from .geometry import Part

__all__ = ["brep_nodes", "export_step"]


def _solid(part: Part, segments: int):
    import build123d as bd
    from OCP.gp import gp_Trsf

    if part.shape == "box":
        s = bd.Solid.make_box(*part.size).translate(bd.Vector(*(-np.asarray(part.size) / 2)))
    elif part.shape == "cylinder":
        r, _, h = part.size
        s = bd.Solid.make_cylinder(r, h).translate(bd.Vector(0, 0, -h / 2))
    else:
        face = bd.Face(bd.Wire.make_polygon([bd.Vector(x, y, 0) for x, y in part.polygon], close=True))
        s = bd.Solid.extrude(face, bd.Vector(0, 0, part.size[2]))
    m = part.matrix
    t = gp_Trsf()
    t.SetValues(*m[0], *m[1], *m[2])
    return s.transform_shape(bd.Matrix(t))


def brep_nodes(model: CompiledScene) -> dict[str, object]:
    """Each node of ``model`` as a build123d shape (fuse, then cut; no glue: it is wrong for overlapping walls)."""
    out: dict[str, object] = {}
    for name, node in model.nodes.items():
        if not node.solids:  # slabs: built from the wall loops, not from parts
            continue
        solids = [_solid(p, model.options.segments) for p in node.solids]
        shape = solids[0] if len(solids) == 1 else solids[0].fuse(*solids[1:])
        if node.cutters:
            shape = shape.cut(*[_solid(p, model.options.segments) for p in node.cutters])
        out[name] = shape
    return out


def export_step(model: CompiledScene, path: str | Path) -> Path:
    """Write ``model`` as a STEP assembly in metres: one named, coloured solid per node."""
    import build123d as bd

    shapes = brep_nodes(model)
    if not shapes:
        raise SslangError(f"{model.source.filename}: the scene has no solids to write")
    children = []
    for name, shape in shapes.items():
        shape.label = name  # type: ignore[attr-defined]
        c = model.nodes[name].color
        shape.color = bd.Color(c[0] / 255, c[1] / 255, c[2] / 255, c[3] / 255)  # type: ignore[attr-defined]
        children.append(shape)
    assembly = bd.Compound(children=children, label=Path(model.source.filename).stem)
    path = Path(path)
    if not bd.export_step(assembly, str(path), unit=bd.Unit.M):
        raise SslangError(f"{path}: STEP export failed")
    return path
