"""The geometry kernel (manifold3d): parts to solids, solids to labelled triangle arrays, and
the watertight check every written mesh passes.

>>> import trimesh
>>> m = trimesh.creation.box()
>>> check_watertight({"box": (m.vertices, m.faces)})
[]
"""

from __future__ import annotations

from collections.abc import Mapping
from functools import lru_cache
from types import ModuleType
from typing import TYPE_CHECKING

import numpy as np

from ..errors import SslangError
from .geometry import IDENTITY, SNAP, Part, box_faces

if TYPE_CHECKING:
    from manifold3d import Manifold

__all__ = ["check_watertight", "manifold", "mesh_arrays", "repair_slivers"]


@lru_cache(maxsize=1)
def _kernel() -> ModuleType:
    # manifold3d, imported on first use (an import statement per primitive costs a microsecond)
    import manifold3d

    return manifold3d


def manifold(part: Part, segments: int) -> Manifold:
    """The manifold3d solid of a part, ``segments`` facets round a cylinder."""
    mf = _kernel()
    if part.shape == "box":
        return _box(mf, part)
    if part.shape == "cylinder":
        r, _, h = part.size
        m = mf.Manifold.cylinder(h, r, r, circular_segments=segments, center=True)
    elif part.shape == "prism":
        cs = mf.CrossSection([list(part.polygon)], mf.FillRule.NonZero)
        m = cs.extrude(part.size[2])
    else:
        raise SslangError(f"unknown part shape {part.shape!r}")
    return m.transform(part.matrix)


@lru_cache(maxsize=1)
def _unit_cube() -> tuple[np.ndarray, np.ndarray]:
    # The unit cube's corners (0/1 per axis, as booleans) and outward triangles, from the kernel itself.
    mesh = _kernel().Manifold.cube((1.0, 1.0, 1.0)).to_mesh64()
    corners = np.asarray(mesh.vert_properties, dtype=float)[:, :3] > 0.5
    return corners, np.array(mesh.tri_verts, dtype=np.uint64).reshape(-1, 3)  # writable: the kernel asks


def _box(mf: ModuleType, part: Part) -> Manifold:
    """A box built from its snapped corners (:func:`~sslang.mesh.geometry.box_faces`), not from a
    centred cube moved by its centre: ``centre ± size/2`` is rounded differently for two boxes, and
    faces that should touch would be an ulp apart (two shells that a float32 reader merges into one
    non-manifold mesh). Corner coordinates are exact grid values, so touching boxes share them."""
    corners, tris = _unit_cube()
    lo, hi = box_faces(part)
    local = np.where(corners, np.asarray(hi), np.asarray(lo))
    if part.rotation == IDENTITY:
        return mf.Manifold(mf.Mesh64(local, tris))
    (a, b, c), (d, e, f), (g, h, i) = part.rotation
    if a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g) < 0:  # a mirror turns the faces inside out
        tris = np.ascontiguousarray(tris[:, ::-1])
    world = local @ np.asarray(part.rotation, dtype=float).T
    return mf.Manifold(mf.Mesh64(np.ascontiguousarray(world), tris))


def mesh_arrays(solid: Manifold, origin_of: Mapping[int, int], default: int) -> tuple:
    """(vertices, faces, face entity) of a forced solid, each triangle labelled by its run's original id."""
    mesh = solid.to_mesh64()
    verts = np.asarray(mesh.vert_properties, dtype=float)[:, :3]
    faces = np.asarray(mesh.tri_verts, dtype=np.int64).reshape(-1, 3)
    labels = np.full(len(faces), default, dtype=np.int64)
    runs = mesh.run_index
    for r, oid in enumerate(mesh.run_original_id):
        labels[runs[r] // 3 : runs[r + 1] // 3] = origin_of.get(int(oid), default)
    return verts, faces, labels


def repair_slivers(solid: Manifold, verts: np.ndarray, faces: np.ndarray, labels: np.ndarray) -> tuple:
    """Remove sliver triangles that a float32 reader would collapse; returns (vertices, faces, labels, solid).

    Near-coincident input leaves edges down to 1e-9 m. The solid is simplified
    as one original (which forgets its runs), and each surviving triangle takes
    the label of the labelled triangle it came from (the nearest centroid).
    """
    from scipy.spatial import cKDTree

    tree = cKDTree(verts[faces].mean(axis=1))
    for tol in (SNAP, 10 * SNAP, 100 * SNAP):
        s = solid.as_original().simplify(tol)
        m2 = s.to_mesh64()
        v2 = np.asarray(m2.vert_properties, dtype=float)[:, :3]
        f2 = np.asarray(m2.tri_verts, dtype=np.int64).reshape(-1, 3)
        if not check_watertight({"": (v2, f2)}):
            _, nearest = tree.query(v2[f2].mean(axis=1))
            return v2, f2, labels[nearest], s
    return verts, faces, labels, solid


def check_watertight(meshes: Mapping[str, tuple[np.ndarray, np.ndarray]]) -> list[str]:
    """Names of meshes that are not closed 2-manifolds once vertices are merged as float32 readers do.

    Checks that every edge joins exactly two consistently oriented triangles and
    that no triangle collapses after merging (what OBJ/PLY/STL readers see).
    All meshes are checked in one vectorised pass.

    >>> import trimesh
    >>> m = trimesh.creation.box()
    >>> check_watertight({"box": (m.vertices, m.faces), "open": (m.vertices, m.faces[:-1])})
    ['open']
    """
    names = list(meshes)
    if not names:
        return []
    vs = [np.asarray(meshes[n][0]).reshape(-1, 3) for n in names]
    fs = [np.asarray(meshes[n][1]).reshape(-1, 3) for n in names]
    nv = np.array([len(v) for v in vs])
    nf = np.array([len(f) for f in fs])
    bad = nf == 0
    if not nf.any():
        return [name for k, name in enumerate(names) if bad[k]]
    # One pass over all meshes: vertices of mesh k are tagged k, so meshes never share one.
    v32 = np.concatenate(vs, dtype=np.float32, casting="unsafe") + np.float32(0.0)  # -0.0 merges with 0.0
    faces = np.concatenate(fs, dtype=np.int64, casting="unsafe")
    faces += np.repeat(np.cumsum(nv) - nv, nf)[:, None]
    own = np.repeat(np.arange(len(names)), nf)
    # Merge vertices as a float32 reader does: equal bits (and mesh) are one vertex. The key
    # is (x, y, z, mesh) packed into two uint64, sorted together.
    bits = v32.view(np.uint32).astype(np.uint64)
    lo = bits[:, 0] | (bits[:, 1] << np.uint64(32))
    hi = bits[:, 2] | (np.repeat(np.arange(len(names), dtype=np.uint64), nv) << np.uint64(32))
    order = np.lexsort((lo, hi))
    lo, hi = lo[order], hi[order]
    step = np.ones(len(order), dtype=bool)
    step[1:] = (lo[1:] != lo[:-1]) | (hi[1:] != hi[:-1])
    inv = np.empty(len(order), dtype=np.int64)
    inv[order] = np.cumsum(step) - 1
    n = int(inv[order[-1]]) + 1
    ff = inv[faces]
    deg = (ff[:, 0] == ff[:, 1]) | (ff[:, 1] == ff[:, 2]) | (ff[:, 0] == ff[:, 2])
    bad[own[deg]] = True
    # Closed and consistently oriented: every directed edge once, and its reverse once.
    a = ff.ravel()
    b = ff[:, [1, 2, 0]].ravel()
    # Fast path (a good mesh): sorted by undirected edge, with the direction in the low bit,
    # the edges come in pairs (a→b, b→a) of one undirected edge each.
    und = np.sort((np.minimum(a, b) * n + np.maximum(a, b)) * 2 + (a > b))
    if len(und) % 2 == 0:
        first, second = und[0::2], und[1::2]
        if (
            np.array_equal(first >> 1, second >> 1)
            and not (first & 1).any()
            and (second & 1).all()
            and not (second[:-1] >> 1 == first[1:] >> 1).any()
        ):
            return [name for k, name in enumerate(names) if bad[k]]
    edge_owner = np.repeat(own, 3)
    codes = a * n + b
    rank = np.argsort(codes)
    code = codes[rank]
    dup = code[1:] == code[:-1]
    bad[edge_owner[rank[1:][dup]]] = True
    rev = b * n + a
    at = np.minimum(np.searchsorted(code, rev), len(code) - 1)
    bad[edge_owner[code[at] != rev]] = True
    return [name for k, name in enumerate(names) if bad[k]]
