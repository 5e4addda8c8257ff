"""The plain-torch sparse convolution against torch's dense conv3d, and its gradients."""

from __future__ import annotations

import itertools

import pytest

torch = pytest.importorskip("torch")

from sslang.neural.encoder import VoxelEncoder  # noqa: E402
from sslang.neural.sparse import (  # noqa: E402
    SparseGroupNorm,
    SparseTensor,
    StridedConv3d,
    SubmanifoldConv3d,
)


def _grid(n: int, batch: int = 1) -> torch.Tensor:
    return torch.tensor([(b, x, y, z) for b in range(batch) for x, y, z in itertools.product(range(n), repeat=3)])


def _dense(coords: torch.Tensor, feats: torch.Tensor, n: int) -> torch.Tensor:
    batch = int(coords[:, 0].max()) + 1
    d = torch.zeros(batch, feats.shape[1], n, n, n, dtype=feats.dtype)
    d[coords[:, 0], :, coords[:, 1], coords[:, 2], coords[:, 3]] = feats
    return d


def _torch_weight(w: torch.Tensor) -> torch.Tensor:
    # spconv layout (out, kx, ky, kz, in) -> conv3d (out, in, kx, ky, kz)
    return w.permute(0, 4, 1, 2, 3)


@pytest.mark.parametrize("kernel", [3, 5])
def test_submanifold_equals_conv3d_on_a_full_grid(kernel):
    torch.manual_seed(0)
    n = 6
    coords = _grid(n, batch=2)
    feats = torch.randn(len(coords), 4)
    conv = SubmanifoldConv3d(4, 5, kernel)
    y = conv(SparseTensor.from_coords(coords, feats))
    ref = torch.nn.functional.conv3d(_dense(coords, feats, n), _torch_weight(conv.weight), padding=kernel // 2)
    c = y.coords.coords
    got = ref[c[:, 0], :, c[:, 1], c[:, 2], c[:, 3]]
    assert torch.allclose(y.features, got, atol=1e-5)


def test_submanifold_keeps_sparsity_and_ignores_empty_voxels():
    torch.manual_seed(1)
    n = 7
    coords = _grid(n)
    keep = torch.rand(len(coords)) < 0.3
    coords, feats = coords[keep], torch.randn(int(keep.sum()), 3)
    conv = SubmanifoldConv3d(3, 2, 3)
    y = conv(SparseTensor.from_coords(coords, feats))
    # Dense conv over the same grid (empty voxels are zeros), read at the occupied voxels.
    ref = torch.nn.functional.conv3d(_dense(coords, feats, n), _torch_weight(conv.weight), padding=1)
    c = y.coords.coords
    assert len(c) == len(coords)
    assert torch.allclose(y.features, ref[c[:, 0], :, c[:, 1], c[:, 2], c[:, 3]], atol=1e-5)


def test_strided_equals_dense_strided_conv():
    torch.manual_seed(2)
    n = 8
    coords = _grid(n, batch=2)
    keep = torch.rand(len(coords)) < 0.5
    coords, feats = coords[keep], torch.randn(int(keep.sum()), 3)
    conv = StridedConv3d(3, 4)
    y = conv(SparseTensor.from_coords(coords, feats))
    ref = torch.nn.functional.conv3d(_dense(coords, feats, n), _torch_weight(conv.weight), stride=2)
    c = y.coords.coords
    assert torch.allclose(y.features, ref[c[:, 0], :, c[:, 1], c[:, 2], c[:, 3]], atol=1e-5)
    # Every occupied parent cell, and only those, is an output.
    occupied = ref.abs().sum(1) > 0
    assert len(c) >= int(occupied.sum())
    assert y.coords.stride == 2


@pytest.mark.parametrize("kernel", [3, 7])
def test_sparse_gradients_equal_conv3d_gradients(kernel):
    # The hand-written backward, on two sparse scenes: input and weight gradients of a submanifold
    # conv and a strided conv against dense conv3d's autograd (empty voxels are zeros there).
    torch.manual_seed(4)
    n = 8
    coords = _grid(n, batch=2)
    keep = torch.rand(len(coords)) < 0.35
    coords = coords[keep]
    feats = torch.randn(len(coords), 3, requires_grad=True)
    subm, down = SubmanifoldConv3d(3, 4, kernel), StridedConv3d(4, 2)
    y = down(subm(SparseTensor.from_coords(coords, feats)))
    (y.features * torch.linspace(-1, 1, y.features.numel()).view_as(y.features)).sum().backward()

    dense = _dense(coords, feats.detach(), n).requires_grad_(True)
    w1 = _torch_weight(subm.weight).detach().requires_grad_(True)
    w2 = _torch_weight(down.weight).detach().requires_grad_(True)
    occupied = torch.zeros(2, 1, n, n, n)
    occupied[coords[:, 0], :, coords[:, 1], coords[:, 2], coords[:, 3]] = 1
    h = torch.nn.functional.conv3d(dense, w1, padding=kernel // 2) * occupied  # submanifold: occupied only
    ref = torch.nn.functional.conv3d(h, w2, stride=2)
    c = y.coords.coords
    picked = ref[c[:, 0], :, c[:, 1], c[:, 2], c[:, 3]]
    assert torch.allclose(y.features, picked, atol=1e-5)
    (picked * torch.linspace(-1, 1, picked.numel()).view_as(picked)).sum().backward()
    assert torch.allclose(feats.grad, dense.grad[coords[:, 0], :, coords[:, 1], coords[:, 2], coords[:, 3]], atol=1e-4)
    assert torch.allclose(subm.weight.grad, w1.grad.permute(0, 2, 3, 4, 1), atol=1e-4)
    assert torch.allclose(down.weight.grad, w2.grad.permute(0, 2, 3, 4, 1), atol=1e-4)


def test_group_norm_is_per_scene_whatever_the_voxel_order():
    torch.manual_seed(5)
    norm = SparseGroupNorm(2, 6)
    with torch.no_grad():
        norm.weight.uniform_(0.5, 2.0)
        norm.bias.uniform_(-1.0, 1.0)
    batch = torch.tensor([0] * 7 + [2] * 5)  # scene 1 is empty
    f = torch.randn(len(batch), 6) * 3 + 1
    got = norm.normalize(f, batch, 3)
    shuffled = torch.randperm(len(batch))
    assert torch.allclose(norm.normalize(f[shuffled], batch[shuffled], 3), got[shuffled], atol=1e-5)
    for b in (0, 2):
        x = f[batch == b].view(-1, 2, 3)
        want = (x - x.mean(dim=(0, 2), keepdim=True)) / torch.sqrt(
            x.var(dim=(0, 2), unbiased=False, keepdim=True) + 1e-5
        )
        assert torch.allclose(got[batch == b], want.view(-1, 6) * norm.weight + norm.bias, atol=1e-5)


def test_gradcheck_float64():
    torch.manual_seed(3)
    coords = _grid(3)[torch.tensor([0, 1, 4, 5, 9, 13, 22, 26])]
    feats = torch.randn(len(coords), 2, dtype=torch.float64, requires_grad=True)
    subm = SubmanifoldConv3d(2, 3, 3).double()
    norm = SparseGroupNorm(1, 3).double()
    down = StridedConv3d(3, 2).double()
    w1 = subm.weight.detach().clone().requires_grad_(True)
    w2 = down.weight.detach().clone().requires_grad_(True)

    def f(x, a, b):
        s = torch.func.functional_call(subm, {"weight": a}, (SparseTensor.from_coords(coords, x),))
        return torch.func.functional_call(down, {"weight": b}, (norm(s),)).features

    assert torch.autograd.gradcheck(f, (feats, w1, w2), eps=1e-6, atol=1e-5)


def test_encoder_pads_scenes_and_masks():
    torch.manual_seed(4)
    enc = VoxelEncoder((8, 16), 32, stem_kernel=3, blocks=1, groups=4, fourier_bands=4)
    a = _grid(4)
    b = _grid(2)
    b[:, 0] = 1
    coords = torch.cat([a, b])
    tokens, mask = enc(coords, torch.randn(len(coords), 3), batch_size=2)
    assert tokens.shape == (2, 8, 32)
    assert mask.sum(1).tolist() == [8, 1]
    # A scene's tokens do not depend on the other scenes of the batch.
    alone, m1 = enc(a, torch.randn(len(a), 3) * 0 + 1, batch_size=1)
    again, _ = enc(coords, torch.cat([torch.ones(len(a), 3), torch.randn(len(b), 3)]), batch_size=2)
    assert torch.allclose(alone[0][m1[0]], again[0][: int(m1.sum())], atol=1e-5)


def test_with_positions_each_token_ends_in_its_cells_position_moments():
    torch.manual_seed(4)
    kw = dict(stem_kernel=3, blocks=1, groups=4, fourier_bands=4)
    plain = VoxelEncoder((8, 16), 32, **kw)
    enc = VoxelEncoder((8, 16), 32, positions=True, **kw)
    enc.load_state_dict(plain.state_dict())
    coords, feats = _grid(4), torch.randn(64, 3)
    tokens, _ = enc(coords, feats, batch_size=1)
    assert tokens.shape == (1, 8, 32 + 7)
    assert torch.equal(tokens[..., :32], plain(coords, feats, batch_size=1)[0])  # the features as before
    # One halving of 5 cm voxels: cells of 10 cm, centred at 0.05 and 0.15 m on each axis.
    p, moments = tokens[0, :, 32:35], tokens[0, :, 35:]
    assert sorted({round(v, 4) for v in p.flatten().tolist()}) == [0.05, 0.15]
    assert torch.allclose(moments, torch.cat([p * p, p[:, :1] * p[:, 1:2]], 1))


def test_group_norm_gradcheck_float64():
    torch.manual_seed(6)
    norm = SparseGroupNorm(2, 4).double()
    batch = torch.tensor([0] * 5 + [1] * 4)
    f = (torch.randn(len(batch), 4, dtype=torch.float64) * 2 + 1).requires_grad_(True)
    w = (torch.rand(4, dtype=torch.float64) + 0.5).requires_grad_(True)
    b = torch.randn(4, dtype=torch.float64, requires_grad=True)

    class Scenes(torch.nn.Module):  # normalize() on a batch of two scenes, as a module call
        def __init__(self):
            super().__init__()
            self.norm = norm

        def forward(self, x):
            return self.norm.normalize(x, batch, 2)

    scenes = Scenes()

    def g(x, weight, bias):
        return torch.func.functional_call(scenes, {"norm.weight": weight, "norm.bias": bias}, (x,))

    assert torch.autograd.gradcheck(g, (f, w, b), eps=1e-6, atol=1e-6)


def test_under_bf16_autocast_the_products_are_bf16_and_the_rest_float32():
    # Training with --precision bf16: each kernel offset's matrix product runs in bfloat16, the
    # sums over offsets, the outputs and the gradients stay float32 (the parameters' dtype).
    torch.manual_seed(5)
    coords = _grid(8, batch=2)
    coords = coords[torch.rand(len(coords)) < 0.4]
    feats = torch.randn(len(coords), 16, requires_grad=True)
    subm, down = SubmanifoldConv3d(16, 32, 3), StridedConv3d(32, 16)

    def run(bf16: bool):
        feats.grad = subm.weight.grad = down.weight.grad = None
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            y = down(subm(SparseTensor.from_coords(coords, feats))).features
        (y * torch.linspace(-1, 1, y.numel()).view_as(y)).sum().backward()
        return y.detach(), [t.grad.clone() for t in (feats, subm.weight, down.weight)]

    ref, ref_grads = run(False)
    y, grads = run(True)
    assert y.dtype == torch.float32 and all(g.dtype == torch.float32 for g in grads)
    assert not torch.equal(y, ref)  # it did multiply in bfloat16
    assert float((y - ref).norm() / ref.norm()) < 1e-2
    for g, r in zip(grads, ref_grads, strict=True):
        assert float((g - r).norm() / r.norm()) < 2e-2
