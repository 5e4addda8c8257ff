"""Trajectories: device poses over time, as ASE's ``trajectory.csv`` holds them.

Poses are in ASE's device frame: the device's z axis looks forward, x points
down, y left. :mod:`sslang.ase` reads and writes them; :mod:`sslang.synth.walk`
simulates them.

>>> import numpy as np
>>> t = Trajectory(np.array([0, 100_000]), np.zeros((2, 3)), np.array([[0.0, 0.0, 0.0, 1.0]] * 2))
>>> len(t), t.forward[0].tolist()
(2, [0.0, 0.0, 1.0])
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["Trajectory"]


@dataclass(frozen=True)
class Trajectory:
    """Device poses over time: ASE's ``trajectory.csv`` (quaternions x, y, z, w; world from device)."""

    timestamps_us: np.ndarray  # (N,) int64
    positions: np.ndarray  # (N, 3)
    quaternions: np.ndarray  # (N, 4) qx, qy, qz, qw
    graph_uid: str = "simulated"

    def __len__(self) -> int:
        return len(self.timestamps_us)

    def rotations(self) -> np.ndarray:
        """(N, 3, 3) world-from-device rotation matrices."""
        from scipy.spatial.transform import Rotation

        return Rotation.from_quat(self.quaternions).as_matrix()

    @property
    def forward(self) -> np.ndarray:
        """(N, 3) unit viewing directions (the device's z axis)."""
        return self.rotations()[:, :, 2]
