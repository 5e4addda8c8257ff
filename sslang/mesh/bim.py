"""The BIM route (ifcopenshell, extra ``sslang[bim]``): IFC4 export in metres.

Walls become ``IfcWall``; each door or window cut becomes an
``IfcOpeningElement`` voiding its host wall, filled by the ``IfcDoor`` /
``IfcWindow`` (a door through both walls of a partition fills the opening of
its first wall; the second is a plain opening). Object boxes are
``IfcFurnishingElement``, pillars ``IfcColumn``, anything else
``IfcBuildingElementProxy``. Every solid is an ``IfcExtrudedAreaSolid`` built
from the same parts the mesh compiler uses, so IFC viewers subtract the
openings themselves.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ..errors import SslangError

if TYPE_CHECKING:
    from .compiler import CompiledScene
    from .geometry import Part

__all__ = ["IFC_CLASS", "export_ifc"]

#: IFC class of each command's node; commands not listed become IfcBuildingElementProxy.
IFC_CLASS = {
    "make_wall": "IfcWall",
    "make_curved_wall": "IfcWall",
    "make_door": "IfcDoor",
    "make_window": "IfcWindow",
    "make_bbox": "IfcFurnishingElement",
    "make_pillar": "IfcColumn",
}


def _solid(f, part: Part):
    origin2 = f.createIfcAxis2Placement2D(f.createIfcCartesianPoint((0.0, 0.0)), None)
    r = np.asarray(part.rotation, dtype=float)
    c = np.asarray(part.center, dtype=float)
    if part.shape == "box":
        sx, sy, sz = part.size
        profile = f.createIfcRectangleProfileDef("AREA", None, origin2, sx, sy)
        base, depth = c - r[:, 2] * sz / 2, sz
    elif part.shape == "cylinder":
        radius, _, sz = part.size
        profile = f.createIfcCircleProfileDef("AREA", None, origin2, radius)
        base, depth = c - r[:, 2] * sz / 2, sz
    else:
        pts = [f.createIfcCartesianPoint((float(x), float(y))) for x, y in part.polygon]
        profile = f.createIfcArbitraryClosedProfileDef("AREA", None, f.createIfcPolyline([*pts, pts[0]]))
        base, depth = c, part.size[2]
    placement = f.createIfcAxis2Placement3D(
        f.createIfcCartesianPoint(tuple(float(x) for x in base)),
        f.createIfcDirection(tuple(float(x) for x in r[:, 2])),
        f.createIfcDirection(tuple(float(x) for x in r[:, 0])),
    )
    return f.createIfcExtrudedAreaSolid(profile, placement, f.createIfcDirection((0.0, 0.0, 1.0)), float(depth))


def export_ifc(model: CompiledScene, path: str | Path) -> Path:
    """Write ``model`` as an IFC4 file (metres): walls voided by openings that doors and windows fill."""
    import ifcopenshell
    import ifcopenshell.api.aggregate
    import ifcopenshell.api.context
    import ifcopenshell.api.feature
    import ifcopenshell.api.geometry
    import ifcopenshell.api.root
    import ifcopenshell.api.spatial
    import ifcopenshell.api.unit

    if not model.nodes:
        raise SslangError(f"{model.source.filename}: the scene has no solids to write")
    f = ifcopenshell.file(schema="IFC4")
    api = ifcopenshell.api
    project = api.root.create_entity(f, ifc_class="IfcProject", name=Path(model.source.filename).stem)
    metre = api.unit.add_si_unit(f, unit_type="LENGTHUNIT")  # no prefix: metres
    api.unit.assign_unit(f, units=[metre])
    ctx = api.context.add_context(f, context_type="Model")
    body = api.context.add_context(
        f, context_type="Model", context_identifier="Body", target_view="MODEL_VIEW", parent=ctx
    )
    site = api.root.create_entity(f, ifc_class="IfcSite", name="site")
    building = api.root.create_entity(f, ifc_class="IfcBuilding", name="building")
    storey = api.root.create_entity(f, ifc_class="IfcBuildingStorey", name="ground floor")
    api.aggregate.assign_object(f, products=[site], relating_object=project)
    api.aggregate.assign_object(f, products=[building], relating_object=site)
    api.aggregate.assign_object(f, products=[storey], relating_object=building)

    def product(ifc_class: str, name: str, parts: tuple) -> object:
        el = api.root.create_entity(f, ifc_class=ifc_class, name=name)
        api.geometry.edit_object_placement(f, product=el)
        rep = f.createIfcShapeRepresentation(body, "Body", "SweptSolid", [_solid(f, p) for p in parts])
        api.geometry.assign_representation(f, product=el, representation=rep)
        return el

    elements = {}
    placed = []
    for name, node in model.nodes.items():
        if not node.solids:
            continue
        cls = IFC_CLASS.get(node.entity.command, "IfcBuildingElementProxy")
        el = product(cls, name, node.solids)
        elements[name] = el
        placed.append(el)
    # Openings: one per cutter, voiding its host, filled by the door or window that made it.
    filled: set[str] = set()
    n_open = 0
    for name, node in model.nodes.items():
        host = elements.get(name)
        if host is None:
            continue
        for cutter in node.cutters:
            opening = product("IfcOpeningElement", f"opening_{n_open}", (cutter,))
            n_open += 1
            api.feature.add_feature(f, feature=opening, element=host)
            filler = _filler(model, cutter)
            if filler is not None and filler not in filled and filler in elements:
                api.feature.add_filling(f, opening=opening, element=elements[filler])
                filled.add(filler)
    api.spatial.assign_container(f, products=placed, relating_structure=storey)
    path = Path(path)
    f.write(str(path))
    return path


def _filler(model: CompiledScene, cutter: Part) -> str | None:
    # The node of the door or window whose geometry produced this cutter.
    for i, p in model.parts:
        if p is cutter:
            return model.label(i)
    return None
