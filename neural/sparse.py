"""Sparse 3D convolution in plain torch: sorted int64 voxel keys, ``searchsorted`` kernel maps,
gather, one matmul per kernel offset, ``index_add_``.

A :class:`SparseTensor` is a batch of voxel sets: integer coordinates ``[N, 4]`` (scene, x, y, z;
non-negative, sorted by key) and features ``[N, C]``. Its :class:`Coords` object holds the sorted
keys and caches every kernel map computed on them, so the blocks of one resolution level share
their neighbour lookups. Weights use spconv's layout ``(out, kx, ky, kz, in)``, so a GPU backend can
be swapped in behind the same modules. The backward is written by hand (:class:`_SparseConv`): autograd's
own, through the gathers, was the slowest part of training.

>>> import torch
>>> coords = torch.tensor([[0, 0, 0, 0], [0, 1, 0, 0], [0, 5, 5, 5]])
>>> x = SparseTensor.from_coords(coords, torch.ones(3, 2))
>>> conv = SubmanifoldConv3d(2, 4, kernel_size=3)
>>> y = conv(x)
>>> y.features.shape, y.coords is x.coords
(torch.Size([3, 4]), True)
>>> down = StridedConv3d(4, 8)(y)
>>> down.coords.coords.tolist()
[[0, 0, 0, 0], [0, 2, 2, 2]]
"""

from __future__ import annotations

import math

import torch
from torch import nn

__all__ = ["Coords", "SparseGroupNorm", "SparseTensor", "StridedConv3d", "SubmanifoldConv3d"]

_BITS = 16  # bits per spatial axis in a key; coordinates (plus kernel reach) stay below 2**16
_PAD = 8  # added to every axis so that negative kernel offsets stay non-negative
_LIMIT = (1 << _BITS) - 2 * _PAD


def _keys(coords: torch.Tensor) -> torch.Tensor:
    """int64 keys of [N, 4] (scene, x, y, z) coordinates; their order is (scene, x, y, z) order."""
    c = coords.to(torch.int64)
    b, x, y, z = c.unbind(1)
    return (((b << _BITS) | (x + _PAD)) << _BITS | (y + _PAD)) << _BITS | (z + _PAD)


class Coords:
    """The sorted coordinates of one resolution level, their keys, and its cached kernel maps."""

    def __init__(self, coords: torch.Tensor, batch_size: int, stride: int = 1):
        if coords.numel() and (int(coords[:, 1:].min()) < 0 or int(coords[:, 1:].max()) >= _LIMIT):
            raise ValueError(f"voxel coordinates must lie in [0, {_LIMIT}) (shift the cloud to its minimum corner)")
        keys = _keys(coords)
        if keys.numel() > 1 and not bool((keys[1:] > keys[:-1]).all()):
            raise ValueError("coordinates must be unique and sorted by (scene, x, y, z); use SparseTensor.from_coords")
        self.coords = coords.to(torch.int64)
        self.keys = keys
        self.batch_size = batch_size
        #: voxel size of this level in input voxels
        self.stride = stride
        self._maps: dict[object, object] = {}
        self._down: Coords | None = None

    def __len__(self) -> int:
        return len(self.keys)

    @property
    def batch(self) -> torch.Tensor:
        """[N] scene index of every voxel."""
        return self.coords[:, 0]

    def lookup(self, query: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """For query keys: (index into this level, found mask)."""
        idx = torch.searchsorted(self.keys, query).clamp_max_(max(len(self.keys) - 1, 0))
        found = self.keys[idx] == query if len(self.keys) else torch.zeros_like(query, dtype=torch.bool)
        return idx, found

    def submanifold_map(self, kernel_size: int) -> list[tuple[int, torch.Tensor, torch.Tensor]]:
        """(offset index, input rows, output rows) for every kernel offset with at least one pair.

        One ``searchsorted`` per (dx, dy) column of the kernel, not per offset: a voxel's neighbours
        along z are the next ``kernel_size`` keys after the lowest one it could have (keys of a column
        are consecutive), so they are read off by difference. The map is symmetric (j is i's
        neighbour at o iff i is j's at -o), so half the columns give the other half.
        """
        key = ("subm", kernel_size)
        if key not in self._maps:
            k3, r, n = kernel_size, kernel_size // 2, len(self)
            dev = self.coords.device
            rows = torch.arange(n, dtype=torch.int64, device=dev)
            steps = torch.arange(k3, dtype=torch.int64, device=dev)
            n_offsets = k3**3
            pairs: dict[int, tuple[torch.Tensor, torch.Tensor]] = {}
            for col in range(k3 * k3):
                if k3 * k3 - 1 - col < col:
                    continue  # its mirror column gave it
                dx, dy = divmod(col, k3)
                low = self.keys + ((dx - r) << (2 * _BITS)) + ((dy - r) << _BITS) - r  # (x+dx, y+dy, z-r)
                pos = torch.searchsorted(self.keys, low).unsqueeze(1) + steps  # [n, k]: candidates
                inside = pos < n
                pos.clamp_max_(max(n - 1, 0))
                dz = self.keys[pos] - low.unsqueeze(1) if n else pos
                found, j = (inside & (dz < k3)).nonzero(as_tuple=True)  # dz >= 0 by searchsorted
                nb, dz = pos[found, j], dz[found, j]
                for z in range(k3):
                    k = col * k3 + z
                    sel = dz == z
                    pairs[k] = (nb[sel], found[sel])
                    pairs[n_offsets - 1 - k] = (found[sel], nb[sel])
            pairs[n_offsets // 2] = (rows, rows)  # the centre: every voxel with itself
            self._maps[key] = [(k, *pairs[k]) for k in range(n_offsets) if len(pairs[k][0])]
        return self._maps[key]  # type: ignore[return-value]

    def downsampled(self) -> Coords:
        """The next level (coordinates // 2, stride doubled), computed once."""
        if self._down is None:
            c = self.coords.clone()
            c[:, 1:] = torch.div(c[:, 1:], 2, rounding_mode="floor")
            keys = torch.unique(_keys(c))  # sorted
            out = _decode_keys(keys)
            self._down = Coords(out, self.batch_size, self.stride * 2)
        return self._down

    def strided_map(self) -> tuple[Coords, list[tuple[int, torch.Tensor, torch.Tensor]]]:
        """The 2³ stride-2 map: every input voxel feeds its parent, at the offset of its parity."""
        if "strided" not in self._maps:
            down = self.downsampled()
            c = self.coords
            parent = c.clone()
            parent[:, 1:] = torch.div(c[:, 1:], 2, rounding_mode="floor")
            out_idx, _ = down.lookup(_keys(parent))
            parity = c[:, 1:] - 2 * parent[:, 1:]
            offset = parity[:, 0] * 4 + parity[:, 1] * 2 + parity[:, 2]
            rows = torch.arange(len(self), dtype=torch.int64, device=self.coords.device)
            out = []
            for k in range(8):
                sel = offset == k
                if bool(sel.any()):
                    out.append((k, rows[sel], out_idx[sel]))
            self._maps["strided"] = out
        return self.downsampled(), self._maps["strided"]  # type: ignore[return-value]


def _decode_keys(keys: torch.Tensor) -> torch.Tensor:
    m = (1 << _BITS) - 1
    z = (keys & m) - _PAD
    y = ((keys >> _BITS) & m) - _PAD
    x = ((keys >> (2 * _BITS)) & m) - _PAD
    b = keys >> (3 * _BITS)
    return torch.stack([b, x, y, z], dim=1)


class SparseTensor:
    """Features on a :class:`Coords` level."""

    __slots__ = ("coords", "features")

    def __init__(self, coords: Coords, features: torch.Tensor):
        if len(coords) != len(features):
            raise ValueError(f"{len(coords)} voxels but {len(features)} feature rows")
        self.coords = coords
        self.features = features

    @classmethod
    def from_coords(cls, coords: torch.Tensor, features: torch.Tensor, batch_size: int | None = None) -> SparseTensor:
        """Sort [N, 4] (scene, x, y, z) coordinates (unique) and their features into a SparseTensor."""
        keys = _keys(coords)
        order = torch.argsort(keys)
        bs = batch_size if batch_size is not None else (int(coords[:, 0].max()) + 1 if len(coords) else 0)
        return cls(Coords(coords[order].to(torch.int64), bs), features[order])

    def replace(self, features: torch.Tensor) -> SparseTensor:
        return SparseTensor(self.coords, features)


Kmap = list[tuple[int, torch.Tensor, torch.Tensor]]


class _SparseConv(torch.autograd.Function):
    """Gather, one matmul per kernel offset, scatter; and its hand-written backward.

    Autograd alone would be correct but slow: the backward of each offset's ``index_select`` fills an
    [N, C] zero tensor and adds it to the input's gradient, K times per conv (K = 27 or 343), which
    cost more than all the matmuls. Here the input gradient is one buffer that each offset
    ``index_add_``-s into. ``centre`` is the offset that maps every row to itself (submanifold), done
    as a plain matmul without gather or scatter; ``one_each`` says every input row appears in
    exactly one offset (the strided conv), so its gradient is written with ``index_copy_``.
    Under autocast (``sslang train --precision bf16``) the gathers and products run in autocast's
    dtype, and the sums over offsets, the output and the gradients in the inputs' (float32).
    """

    @staticmethod
    def forward(ctx, features, weight, kmap, n_out, centre, one_each):  # type: ignore[override]
        # weight: (out, K, in), a view of (out, kx, ky, kz, in)
        ctx.kmap, ctx.centre, ctx.one_each = kmap, centre, one_each
        x_dtype, dt = features.dtype, _matmul_dtype(features)
        ctx.dtypes = (x_dtype, weight.dtype, dt)
        features, weight = features.to(dt), weight.to(dt)
        ctx.save_for_backward(features, weight)
        if centre is not None:
            out = (features @ weight[:, centre, :].t()).to(x_dtype)
        else:
            out = features.new_zeros((n_out, weight.shape[0]), dtype=x_dtype)
        for k, rows_in, rows_out in kmap:
            if k != centre:
                out.index_add_(0, rows_out, (features.index_select(0, rows_in) @ weight[:, k, :].t()).to(x_dtype))
        return out

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad_out):  # type: ignore[override]
        features, weight = ctx.saved_tensors
        x_dtype, w_dtype, dt = ctx.dtypes
        kmap, centre = ctx.kmap, ctx.centre
        need_x, need_w = ctx.needs_input_grad[0], ctx.needs_input_grad[1]
        grad_out = grad_out.contiguous().to(dt)
        gx = gw = None
        if need_w:
            gw = torch.zeros(weight.shape, dtype=w_dtype, device=weight.device)
        if need_x:
            if centre is not None:
                gx = (grad_out @ weight[:, centre, :]).to(x_dtype)
            elif ctx.one_each:
                gx = features.new_empty(features.shape, dtype=x_dtype)
            else:
                gx = features.new_zeros(features.shape, dtype=x_dtype)
        for k, rows_in, rows_out in kmap:
            if k == centre:
                if need_w:
                    gw[:, k, :] = grad_out.t() @ features
                continue
            g = grad_out.index_select(0, rows_out)
            if need_w:
                gw[:, k, :] = g.t() @ features.index_select(0, rows_in)
            if need_x:
                if ctx.one_each:
                    gx.index_copy_(0, rows_in, (g @ weight[:, k, :]).to(x_dtype))
                else:
                    gx.index_add_(0, rows_in, (g @ weight[:, k, :]).to(x_dtype))
        return gx, gw, None, None, None, None


def _matmul_dtype(x: torch.Tensor) -> torch.dtype:
    """The dtype the convolution multiplies in: autocast's, when it is on for ``x``'s device."""
    dev = x.device.type
    return torch.get_autocast_dtype(dev) if torch.is_autocast_enabled(dev) else x.dtype


def _apply(
    features: torch.Tensor,
    weight: torch.Tensor,
    kmap: Kmap,
    n_out: int,
    *,
    centre: int | None = None,
    one_each: bool = False,
) -> torch.Tensor:
    return _SparseConv.apply(features, weight, kmap, n_out, centre, one_each)


class SubmanifoldConv3d(nn.Module):
    """A submanifold k³ convolution: outputs only at the input's voxels (weights ``(out, k, k, k, in)``)."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int = 3, bias: bool = False):
        super().__init__()
        if kernel_size % 2 != 1:
            raise ValueError("a submanifold convolution needs an odd kernel size")
        self.kernel_size = kernel_size
        self.weight = nn.Parameter(torch.empty(out_channels, kernel_size, kernel_size, kernel_size, in_channels))
        self.bias = nn.Parameter(torch.zeros(out_channels)) if bias else None
        fan_in = in_channels * kernel_size**3
        nn.init.uniform_(self.weight, -math.sqrt(3 / fan_in), math.sqrt(3 / fan_in))

    def forward(self, x: SparseTensor) -> SparseTensor:
        w = self.weight.reshape(self.weight.shape[0], -1, self.weight.shape[-1])
        centre = (self.kernel_size**3) // 2  # every voxel with itself
        y = _apply(x.features, w, x.coords.submanifold_map(self.kernel_size), len(x.coords), centre=centre)
        if self.bias is not None:
            y = y + self.bias
        return x.replace(y)


class StridedConv3d(nn.Module):
    """A 2³ stride-2 convolution: one output per occupied parent voxel (weights ``(out, 2, 2, 2, in)``)."""

    def __init__(self, in_channels: int, out_channels: int, bias: bool = False):
        super().__init__()
        self.weight = nn.Parameter(torch.empty(out_channels, 2, 2, 2, in_channels))
        self.bias = nn.Parameter(torch.zeros(out_channels)) if bias else None
        fan_in = in_channels * 8
        nn.init.uniform_(self.weight, -math.sqrt(3 / fan_in), math.sqrt(3 / fan_in))

    def forward(self, x: SparseTensor) -> SparseTensor:
        down, kmap = x.coords.strided_map()
        w = self.weight.reshape(self.weight.shape[0], 8, self.weight.shape[-1])
        y = _apply(x.features, w, kmap, len(down), one_each=True)  # every voxel feeds one parent
        if self.bias is not None:
            y = y + self.bias
        return SparseTensor(down, y)


class _GroupNorm(torch.autograd.Function):
    """GroupNorm of the [n, C] features of one scene, with its backward in closed form.

    Forward: per-group mean and variance, then one ``y = x·a + b`` pass with per-channel ``a`` and
    ``b``. Backward: two per-channel sums over the rows, then ``dx = dy·p + x·q + r``.
    """

    @staticmethod
    def forward(ctx, x, weight, bias, groups, eps):  # type: ignore[override]
        n, c = x.shape
        # Per-channel mean and centred second moment (torch.var_mean over rows is 5x slower), then
        # the group's: the mean of its channels' variances plus the variance of their means.
        mean_ch = x.sum(0, dtype=torch.float64) / n
        d = x - mean_ch.to(x.dtype)
        var_ch = (d * d).sum(0, dtype=torch.float64) / n
        mean = mean_ch.view(groups, -1).mean(1)
        var = (var_ch.view(groups, -1) + (mean_ch.view(groups, -1) - mean[:, None]) ** 2).mean(1)
        rstd = torch.rsqrt(var + eps).to(x.dtype)  # [g]
        rstd_c = rstd.repeat_interleave(c // groups)
        mean_c = mean.to(x.dtype).repeat_interleave(c // groups)
        a = rstd_c * weight
        ctx.save_for_backward(x, weight, mean_c, rstd_c)
        ctx.groups = groups
        return torch.addcmul(bias - mean_c * a, x, a)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, dy):  # type: ignore[override]
        x, weight, mean_c, rstd_c = ctx.saved_tensors
        n, c = x.shape
        g = ctx.groups
        s1 = dy.sum(0)  # Σ dy, per channel
        s2 = (dy * x).sum(0)  # Σ dy·x
        dxhat_xhat = rstd_c * (s2 - mean_c * s1)  # Σ dy·xhat
        dweight, dbias = dxhat_xhat, s1
        m = n * (c // g)
        a_g = (weight * s1).view(g, -1).sum(1) / m  # mean over the group of dxhat
        b_g = (weight * dxhat_xhat).view(g, -1).sum(1) / m  # mean of dxhat·xhat
        a_c, b_c = a_g.repeat_interleave(c // g), b_g.repeat_interleave(c // g)
        # dx = rstd·(w·dy − A − xhat·B), xhat = (x − mean)·rstd
        p = rstd_c * weight
        q = -rstd_c * rstd_c * b_c
        r = -rstd_c * a_c - q * mean_c
        dx = torch.addcmul(r, dy, p).addcmul_(x, q) if ctx.needs_input_grad[0] else None
        return dx, dweight, dbias, None, None


class SparseGroupNorm(nn.Module):
    """GroupNorm over the voxels of each scene (statistics per scene and channel group)."""

    def __init__(self, num_groups: int, num_channels: int, eps: float = 1e-5):
        super().__init__()
        if num_channels % num_groups:
            raise ValueError(f"{num_channels} channels do not split into {num_groups} groups")
        self.num_groups = num_groups
        self.eps = eps
        self.weight = nn.Parameter(torch.ones(num_channels))
        self.bias = nn.Parameter(torch.zeros(num_channels))

    def forward(self, x: SparseTensor) -> SparseTensor:
        return x.replace(self.normalize(x.features, x.coords.batch, x.coords.batch_size))

    def normalize(self, f: torch.Tensor, batch: torch.Tensor, batch_size: int) -> torch.Tensor:
        """[N, C] features of voxels in scenes ``batch`` [N] → normalised per scene and channel group.

        Voxels sorted by scene (a SparseTensor's are) are normalised one scene at a time, on their
        [n, C] rows as they lie (:class:`_GroupNorm`; torch's ``group_norm`` wants [1, C, n] and
        its transposes cost more than the arithmetic); any other order through per-scene sums.
        """
        if batch.numel() > 1 and not bool((batch[1:] >= batch[:-1]).all()):
            return self._normalize_unsorted(f, batch, batch_size)
        counts = [len(f)] if batch_size <= 1 else torch.bincount(batch, minlength=batch_size).tolist()
        parts = [self._group_norm(p) if len(p) else p for p in f.split(counts)]
        return parts[0] if len(parts) == 1 else torch.cat(parts)

    def _group_norm(self, f: torch.Tensor) -> torch.Tensor:
        return _GroupNorm.apply(f, self.weight, self.bias, self.num_groups, self.eps)

    def _normalize_unsorted(self, f: torch.Tensor, batch: torch.Tensor, batch_size: int) -> torch.Tensor:
        n, c = f.shape
        g = self.num_groups
        b = batch
        bs = max(batch_size, 1)
        grouped = f.reshape(n, g, c // g)
        count = f.new_zeros(bs).index_add_(0, b, f.new_ones(n)).clamp_min_(1)
        count = count * (c // g)
        s1 = f.new_zeros((bs, g)).index_add(0, b, grouped.sum(-1))
        mean = s1 / count[:, None]
        centred = grouped - mean[b][:, :, None]
        var = f.new_zeros((bs, g)).index_add(0, b, (centred * centred).sum(-1)) / count[:, None]
        y = centred * torch.rsqrt(var[b] + self.eps)[:, :, None]
        return y.reshape(n, c) * self.weight + self.bias
