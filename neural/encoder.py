"""The point-cloud encoder: the released sparse ResNet, in plain torch (see :mod:`.sparse`).

Stem: a k³ submanifold conv to the first width, GroupNorm, ReLU, residual blocks. Then one stage
per further width: a 2³ stride-2 down-conv, GroupNorm, ReLU, and residual blocks. A bottleneck
MLP maps the features to the decoder width, and every remaining voxel becomes one token:
``Linear([features ‖ fourier(coords)])``. Tokens are padded per scene, with a key-padding mask
(True = a real token).

>>> import torch
>>> enc = VoxelEncoder(channels=(8, 16), d_model=32, stem_kernel=3, blocks=1, groups=4)
>>> coords = torch.tensor([[0, 0, 0, 0], [0, 1, 0, 0], [1, 3, 3, 3]])
>>> tokens, mask = enc(coords, torch.rand(3, 3), batch_size=2)
>>> tokens.shape, mask.tolist()
(torch.Size([2, 1, 32]), [[True], [True]])
"""

from __future__ import annotations

import itertools
import math

import torch
from torch import nn

from .sparse import SparseGroupNorm, SparseTensor, StridedConv3d, SubmanifoldConv3d

__all__ = ["ResidualBlock", "VoxelEncoder", "fourier_features"]


def _relu(x: SparseTensor) -> SparseTensor:
    return x.replace(torch.relu(x.features))


class ResidualBlock(nn.Module):
    """Two 3³ submanifold convs with GroupNorm, and the identity shortcut."""

    def __init__(self, channels: int, groups: int):
        super().__init__()
        self.conv1 = SubmanifoldConv3d(channels, channels, 3)
        self.norm1 = SparseGroupNorm(groups, channels)
        self.conv2 = SubmanifoldConv3d(channels, channels, 3)
        self.norm2 = SparseGroupNorm(groups, channels)

    def forward(self, x: SparseTensor) -> SparseTensor:
        y = _relu(self.norm1(self.conv1(x)))
        y = self.norm2(self.conv2(y))
        return x.replace(torch.relu(y.features + x.features))


def fourier_features(x: torch.Tensor, bands: int = 10, max_freq: float = 30.0) -> torch.Tensor:
    """[..., 3] normalised coordinates → [..., 3 · (2 · bands + 1)]: sin and cos at
    ``linspace(1, max_freq, bands) · π``, and the raw value (the release's 63 dims for 10 bands).

    >>> fourier_features(torch.zeros(2, 3)).shape
    torch.Size([2, 63])
    """
    freqs = torch.linspace(1.0, max_freq, bands, dtype=x.dtype, device=x.device) * math.pi
    s = x[..., None] * freqs
    out = torch.cat([torch.sin(s), torch.cos(s), x[..., None]], dim=-1)
    return out.flatten(-2)


class VoxelEncoder(nn.Module):
    """Sparse ResNet over 5 cm voxels → one ``d_model`` token per voxel of the coarsest level."""

    def __init__(
        self,
        channels: tuple[int, ...],
        d_model: int,
        *,
        in_channels: int = 3,
        stem_kernel: int = 7,
        blocks: int = 2,
        stem_blocks: int = 1,
        groups: int = 8,
        fourier_bands: int = 10,
        extent_m: float = 25.6,
        voxel_size: float = 0.05,
        positions: bool = False,
    ):
        super().__init__()
        self.channels = tuple(channels)
        self.positions = positions
        self.extent_m = extent_m
        self.voxel_size = voxel_size
        self.fourier_bands = fourier_bands
        c0 = channels[0]
        self.stem = SubmanifoldConv3d(in_channels, c0, stem_kernel)
        self.stem_norm = SparseGroupNorm(groups, c0)
        self.stem_blocks = nn.ModuleList(ResidualBlock(c0, groups) for _ in range(stem_blocks))
        self.downs = nn.ModuleList()
        self.down_norms = nn.ModuleList()
        self.stages = nn.ModuleList()
        for cin, cout in itertools.pairwise(channels):
            self.downs.append(StridedConv3d(cin, cout))
            self.down_norms.append(SparseGroupNorm(groups, cout))
            self.stages.append(nn.ModuleList(ResidualBlock(cout, groups) for _ in range(blocks)))
        c = channels[-1]
        self.bottleneck1 = nn.Linear(c, 2 * c)
        self.bottleneck_norm = nn.GroupNorm(groups, 2 * c)
        self.bottleneck2 = nn.Linear(2 * c, d_model)
        self.project = nn.Linear(d_model + 3 * (2 * fourier_bands + 1), d_model)

    @property
    def stride(self) -> int:
        """Input voxels per output voxel along each axis."""
        return 2 ** (len(self.channels) - 1)

    def sparse_forward(self, x: SparseTensor) -> SparseTensor:
        """The convolutional trunk: [N, in] voxel features → [M, channels[-1]] at the coarsest level."""
        x = _relu(self.stem_norm(self.stem(x)))
        for block in self.stem_blocks:
            x = block(x)
        for down, norm, stage in zip(self.downs, self.down_norms, self.stages, strict=True):
            x = _relu(norm(down(x)))
            for block in stage:
                x = block(x)
        return x

    def forward(
        self, coords: torch.Tensor, features: torch.Tensor, batch_size: int, *, centres: bool = False
    ) -> tuple[torch.Tensor, ...]:
        """[N, 4] (scene, x, y, z) voxel coordinates and [N, in] features →
        (tokens [B, M, d], mask [B, M]: True where a token is real). With ``positions``, each token
        also carries the moments of its cell's centre (metres), ``[x, y, z, x², y², z², xy]``
        after its ``d`` features ([B, M, d + 7]), for the decoder's moment readout
        (``decoder.POSITION_MOMENTS``). ``centres``: also return each token's cell centre [B, M, 3]
        (metres; the refiner's neighbourhoods)."""
        x = self.sparse_forward(SparseTensor.from_coords(coords, features, batch_size))
        f = self.bottleneck2(torch.relu(self.bottleneck_norm(self.bottleneck1(x.features))))
        c = x.coords.coords
        metres = (c[:, 1:].to(f.dtype) + 0.5) * (x.coords.stride * self.voxel_size)
        f = self.project(torch.cat([f, fourier_features(metres / self.extent_m, self.fourier_bands)], dim=-1))
        if self.positions:
            f = torch.cat([f, metres, metres * metres, metres[:, :1] * metres[:, 1:2]], dim=-1)
        # Pad per scene (voxels are sorted by scene).
        b = c[:, 0]
        counts = torch.bincount(b, minlength=batch_size)
        width = max(int(counts.max()) if len(counts) else 0, 1)
        starts = torch.cumsum(counts, 0) - counts
        pos = torch.arange(len(b), device=b.device) - starts[b]
        tokens = f.new_zeros((batch_size, width, f.shape[1]))
        mask = torch.zeros((batch_size, width), dtype=torch.bool, device=f.device)
        tokens[b, pos] = f
        mask[b, pos] = True
        mask[counts == 0, 0] = True  # an empty cloud: one zero token, so attention stays defined
        if centres:
            where = metres.new_zeros((batch_size, width, 3))
            where[b, pos] = metres
            return tokens, mask, where
        return tokens, mask
