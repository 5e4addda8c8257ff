"""Sparse voxels of a point cloud, as SceneScript's released encoder takes them.

The cloud is shifted by minus its minimum corner, cut into 5 cm voxels, and
each occupied voxel gets one feature: the mean xyz (in the shifted frame) of
its points. Voxels are sorted by coordinate (x, then y, then z). The shift is
kept as ``origin``: the scene the decoder writes is in the shifted frame, and
``to_world`` maps it back (it is also the ``origin`` the ``ase`` tokenizer
profile takes).

>>> import numpy as np
>>> pts = np.array([[1.00, 2.00, 0.0], [1.02, 2.01, 0.01], [1.30, 2.0, 0.0]])
>>> v = voxelize(pts)
>>> v.coords.tolist(), v.counts.tolist(), v.origin.tolist()
([[0, 0, 0], [6, 0, 0]], [2, 1], [1.0, 2.0, 0.0])
>>> np.allclose(v.to_world(v.features[:1]), [[1.01, 2.005, 0.005]])
True
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["VOXEL_SIZE", "Voxels", "voxelize"]

#: The released encoder's voxel size (m).
VOXEL_SIZE = 0.05


@dataclass(frozen=True)
class Voxels:
    """Occupied voxels: integer coordinates, mean-xyz features, point counts, and the shift applied."""

    coords: np.ndarray  # (V, 3) int32, sorted lexicographically
    features: np.ndarray  # (V, 3) float32: mean xyz of the voxel's points, in the shifted frame
    counts: np.ndarray  # (V,) int32
    origin: np.ndarray  # (3,) float64: the world point that became (0, 0, 0) (the cloud's minimum corner)
    voxel_size: float = VOXEL_SIZE

    def __len__(self) -> int:
        return len(self.coords)

    def to_world(self, xyz: np.ndarray) -> np.ndarray:
        """Shifted-frame coordinates (features, decoded scenes) back to world coordinates."""
        return np.asarray(xyz, dtype=np.float64) + self.origin

    def from_world(self, xyz: np.ndarray) -> np.ndarray:
        """World coordinates into the shifted frame."""
        return np.asarray(xyz, dtype=np.float64) - self.origin

    def centers(self) -> np.ndarray:
        """(V, 3) voxel centres in the shifted frame."""
        return (self.coords.astype(np.float64) + 0.5) * self.voxel_size


def voxelize(points: np.ndarray, voxel_size: float = VOXEL_SIZE, origin: np.ndarray | None = None) -> Voxels:
    """Voxelize an (N, 3) cloud; ``origin`` defaults to its minimum corner (the released model's shift)."""
    pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    if not voxel_size > 0:
        raise ValueError(f"voxel_size must be > 0 (got {voxel_size})")
    if origin is not None:
        o = np.asarray(origin)
    elif len(pts):
        o = pts.min(axis=0)
    else:
        o = np.zeros(3)
    shifted = pts - o
    idx = np.floor(shifted / voxel_size).astype(np.int64)
    if len(idx) == 0:
        z = np.zeros((0, 3))
        return Voxels(z.astype(np.int32), z.astype(np.float32), np.zeros(0, np.int32), o.astype(float), voxel_size)
    lo = idx.min(axis=0)
    span = idx.max(axis=0) - lo + 1
    key = np.ravel_multi_index((idx - lo).T, span)  # x-major: sorted keys are sorted coordinates
    uniq, inv, counts = np.unique(key, return_inverse=True, return_counts=True)
    sums = np.zeros((len(uniq), 3))
    for k in range(3):
        sums[:, k] = np.bincount(inv, weights=shifted[:, k], minlength=len(uniq))
    coords = np.stack(np.unravel_index(uniq, span), axis=1) + lo
    return Voxels(
        coords.astype(np.int32),
        (sums / counts[:, None]).astype(np.float32),
        counts.astype(np.int32),
        o.astype(np.float64),
        float(voxel_size),
    )
