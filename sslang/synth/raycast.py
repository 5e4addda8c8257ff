"""First hits of rays on a triangle mesh: Embree through embreex when installed, else numpy.

Embree (``pip install embreex``, the ``synth`` extra) casts about two million
rays a second here; the numpy fallback tests every ray against every triangle
(Möller–Trumbore, in blocks), which is fine for a room and slow for an
apartment. Both return the distance along each ray (``inf`` for a miss) and the
triangle hit (``-1``).

>>> import numpy as np, trimesh
>>> m = trimesh.creation.box((2.0, 2.0, 2.0))
>>> caster = RayCaster(m.vertices, m.faces, backend="numpy")
>>> t, tri = caster.first_hit(np.zeros((2, 3)), np.array([[1.0, 0, 0], [0, 0, -1.0]]))
>>> t.round(6).tolist(), bool((tri >= 0).all())
([1.0, 1.0], True)
"""

from __future__ import annotations

import importlib.util

import numpy as np

__all__ = ["RayCaster", "embree_available"]


def embree_available() -> bool:
    """Whether embreex (Embree for trimesh) is installed."""
    return importlib.util.find_spec("embreex") is not None


class RayCaster:
    """Casts rays against one mesh; ``backend`` is "auto" (Embree if available), "embree" or "numpy"."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, backend: str = "auto"):
        self.vertices = np.asarray(vertices, dtype=np.float64)
        self.faces = np.asarray(faces, dtype=np.int64)
        tri = self.vertices[self.faces]
        n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        self.normals = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
        if backend == "auto":
            backend = "embree" if embree_available() else "numpy"
        if backend not in ("embree", "numpy"):
            raise ValueError(f"backend must be auto, embree or numpy (got {backend!r})")
        self.backend = backend
        self._embree = None
        if backend == "embree":
            import trimesh
            from trimesh.ray.ray_pyembree import RayMeshIntersector

            self._embree = RayMeshIntersector(trimesh.Trimesh(self.vertices, self.faces, process=False))

    def first_hit(self, origins: np.ndarray, directions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(distance, triangle) of the first hit of each ray; directions must be unit vectors."""
        o = np.asarray(origins, dtype=np.float64).reshape(-1, 3)
        d = np.asarray(directions, dtype=np.float64).reshape(-1, 3)
        if len(o) == 0:
            return np.zeros(0), np.zeros(0, dtype=np.int64)
        if self._embree is not None:
            tri = np.asarray(self._embree.intersects_first(o, d), dtype=np.int64)
            t = np.full(len(o), np.inf)
            hit = tri >= 0
            # the exact distance to the plane of the triangle hit (Embree works in float32)
            nrm = self.normals[tri[hit]]
            v0 = self.vertices[self.faces[tri[hit], 0]]
            den = np.einsum("ij,ij->i", nrm, d[hit])
            with np.errstate(divide="ignore", invalid="ignore"):
                t[hit] = np.einsum("ij,ij->i", nrm, v0 - o[hit]) / den
            t[hit] = np.where(np.isfinite(t[hit]), t[hit], 0.0)
            return t, tri
        return self._numpy(o, d)

    def _numpy(self, o: np.ndarray, d: np.ndarray, block: int = 2_000_000) -> tuple[np.ndarray, np.ndarray]:
        tri = self.vertices[self.faces]
        v0, e1, e2 = tri[:, 0], tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
        best = np.full(len(o), np.inf)
        which = np.full(len(o), -1, dtype=np.int64)
        step = max(1, block // max(1, len(tri)))
        for s in range(0, len(o), step):
            oo, dd = o[s : s + step, None, :], d[s : s + step, None, :]
            p = np.cross(dd, e2[None])
            det = np.einsum("rfk,fk->rf", p, e1)
            with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
                inv = 1.0 / det
                tv = oo - v0[None]
                u = np.einsum("rfk,rfk->rf", tv, p) * inv
                q = np.cross(tv, e1[None])
                v = np.einsum("rfk,rfk->rf", dd, q) * inv
                t = np.einsum("fk,rfk->rf", e2, q) * inv
                ok = (np.abs(det) > 1e-12) & (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 1e-9)
            t = np.where(ok, t, np.inf)
            k = np.argmin(t, axis=1)
            tk = t[np.arange(len(k)), k]
            best[s : s + step] = tk
            which[s : s + step] = np.where(np.isfinite(tk), k, -1)
        return best, which
