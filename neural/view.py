"""The view: the scan around an entity as a picture, which the refiner reads beside its tokens.

Why: the encoder's tokens are 80 cm cells, and an opening's two edges fall in different ones, so
the refiner reads a window's extent coarsely (held-out median errors of stage 15: width 13 cm,
height 9 cm; its centre 5 cm), and a wall's corner to a few centimetres (36 % of the walls have an
end more than 5 cm off). The scan itself is sharp: 5 cm voxels, a frame or a reveal dense with
points where an opening ends, two wall faces meeting at a corner. The view rasterises the voxels
around the entity's anchor into a picture in the entity's frame (:func:`rasterise`, 5 cm pixels,
three channels, each one band of depth), and a small convolutional network (:class:`WallView`)
turns it into a feature vector. Two framings (:class:`Picture`):

- :data:`ELEVATION`, for an entity in its host wall's frame (a door, a window): along the wall ×
  up, 6.4 × 3.2 m about its centre, bands across the wall (right of its line, on it, left of it);
- :data:`PLAN`, for a wall's endpoint: x × y, 3.2 × 3.2 m about it, bands of height above it.

Which commands are viewed, and how, follows from the declarations, as the refiner's frame does
(:func:`viewables`); a box is not viewed.

>>> import torch
>>> xyz = torch.tensor([[1.0, 2.0, 1.0], [1.0, 2.2, 1.0], [9.0, 9.0, 9.0]])
>>> img = rasterise(xyz, torch.zeros(3, dtype=torch.long), torch.zeros(1, dtype=torch.long),
...                 torch.tensor([[1.0, 2.0, 1.0]]), torch.zeros(1))
>>> img.shape, int((img > 0).sum())  # the far point is outside the picture
(torch.Size([1, 3, 64, 128]), 2)
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

__all__ = ["ELEVATION", "PIXEL", "PLAN", "Picture", "WallView", "rasterise", "viewables"]

#: Pixel size (m): the voxels'.
PIXEL = 0.05


@dataclass(frozen=True)
class Picture:
    """How a view frames an entity: which axes of its frame (0 along / x, 1 across / y, 2 up) are
    the picture's rows and columns and which one its bands split, how far it reaches each way about
    the anchor (m), and the bands' edges (m, from the anchor)."""

    rows: int
    cols: int
    depth: int
    half_rows: float
    half_cols: float
    bands: tuple[float, ...]

    @property
    def shape(self) -> tuple[int, int, int]:
        """(channels, height, width) of its pictures."""
        return len(self.bands) - 1, round(2 * self.half_rows / PIXEL), round(2 * self.half_cols / PIXEL)


#: An opening on its wall: up × along, reaching 1.6 m up and down (a 2.9 m window and its frame)
#: and 3.2 m each way along (the widest ASE openings, 5 m, stay inside); bands across the wall line
#: (the frame's second axis points left of the wall's direction): right of it, on it, left of it.
ELEVATION = Picture(rows=2, cols=0, depth=1, half_rows=1.6, half_cols=3.2, bands=(-0.3, -0.1, 0.1, 0.3))
#: A wall's endpoint from above: y × x, 1.6 m each way; bands of height above the endpoint (the
#: wall's base): furniture height, the walls' middle, their top.
PLAN = Picture(rows=1, cols=0, depth=2, half_rows=1.6, half_cols=1.6, bands=(-0.2, 0.8, 1.8, 3.0))


def viewables(refinables: Sequence) -> dict[str, Picture]:
    """The commands the view serves, from the refiner's table, and how it frames each: one point in
    its host's frame → :data:`ELEVATION`; a segment's endpoints → :data:`PLAN`.

    >>> from sslang import load_language
    >>> from sslang.neural.refine import refinables
    >>> {c: p is PLAN for c, p in viewables(refinables(load_language())).items()}
    {'make_wall': True, 'make_door': False, 'make_window': False}
    """
    out: dict[str, Picture] = {}
    for r in refinables:
        if r.segment:
            out[r.command] = PLAN
        elif r.yaw is None and r.host is not None:
            out[r.command] = ELEVATION
    return out


def rasterise(
    xyz: torch.Tensor,
    owner: torch.Tensor,
    scene: torch.Tensor,
    anchor: torch.Tensor,
    angle: torch.Tensor,
    picture: Picture = ELEVATION,
) -> torch.Tensor:
    """Voxel positions ``xyz`` [N, 3] (m, the model's frame) of scenes ``owner`` [N] → one picture
    per example [E, C, H, W]: ``log1p`` of the voxels in each pixel about example ``e``'s ``anchor``
    in scene ``scene[e]``, in its frame (yaw ``angle``), framed by ``picture``. Row 0 and column 0
    are the low ends of their axes."""
    c, h, w = picture.shape
    img = xyz.new_zeros(len(scene) * c * h * w)
    inner = torch.tensor(picture.bands[1:-1], dtype=xyz.dtype, device=xyz.device)
    reach = math.hypot(picture.half_rows, picture.half_cols, max(abs(b) for b in picture.bands))
    for s in scene.unique().tolist():
        p = xyz[owner == s]
        # A few anchors at a time: [anchors, voxels, 3] offsets of a 10^5-voxel scene are a few MB each.
        for rows in (scene == s).nonzero()[:, 0].split(_CHUNK):
            _add(img, p, rows, anchor, angle, picture, inner, reach)
    return torch.log1p(img.view(len(scene), c, h, w))


#: Anchors rasterised together.
_CHUNK = 16


def _add(
    img: torch.Tensor,
    p: torch.Tensor,
    rows: torch.Tensor,
    anchor: torch.Tensor,
    angle: torch.Tensor,
    picture: Picture,
    inner: torch.Tensor,
    reach: float,
) -> None:
    """Count the voxels ``p`` of one scene into the flat pictures ``img`` of examples ``rows``."""
    c, h, w = picture.shape
    # Only the voxels within reach of one of this scene's anchors: a scene has 10^5 of them.
    near = ((p[None] - anchor[rows][:, None]) ** 2).sum(-1).amin(0) <= reach**2
    rel = p[near][None] - anchor[rows][:, None]  # [e, n, 3]
    cos, sin = torch.cos(angle[rows])[:, None], torch.sin(angle[rows])[:, None]
    local = (cos * rel[..., 0] + sin * rel[..., 1], -sin * rel[..., 0] + cos * rel[..., 1], rel[..., 2])
    ir = torch.floor((local[picture.rows] + picture.half_rows) / PIXEL).long()
    ic = torch.floor((local[picture.cols] + picture.half_cols) / PIXEL).long()
    d = local[picture.depth].contiguous()
    keep = (ir >= 0) & (ir < h) & (ic >= 0) & (ic < w) & (d > picture.bands[0]) & (d < picture.bands[-1])
    band = torch.bucketize(d, inner)
    e = rows[:, None].expand_as(ir)
    flat = ((e * c + band) * h + ir) * w + ic
    img.index_add_(0, flat[keep], torch.ones(int(keep.sum()), dtype=p.dtype, device=p.device))


class WallView(nn.Module):
    """Pictures framed by ``picture`` (:func:`rasterise`) → [E, out] features: four stride-2
    convolutions, then a linear layer over the whole map, so that where an edge lies stays in the
    features.

    >>> WallView(32)(torch.zeros(2, 3, 64, 128)).shape
    torch.Size([2, 32])
    """

    def __init__(self, out: int, picture: Picture = ELEVATION):
        super().__init__()
        c, h, w = picture.shape
        self.convs = nn.ModuleList(
            [nn.Conv2d(i, o, 3, stride=2, padding=1) for i, o in ((c, 16), (16, 32), (32, 64), (64, 64))]
        )
        self.out = nn.Linear(64 * math.ceil(h / 16) * math.ceil(w / 16), out)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        x = images
        for conv in self.convs:
            x = F.gelu(conv(x))
        return F.gelu(self.out(x.flatten(1)))
