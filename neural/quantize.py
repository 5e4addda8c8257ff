"""Weight-only int8 for inference: a large decoder's linear layers, four times smaller in memory.

Generating a scene runs the decoder once per token on one position, so every step reads all of
its weights: at the ``paper`` size (27M weights in linear layers, 108 MB in float32) a step on a
2-core CPU waits on memory, not on arithmetic. :func:`quantize_int8` replaces each
``nn.Linear`` with an :class:`Int8Linear`: int8 weights with one scale per output row
(symmetric, ``scale = max|w| / 127``), multiplied with bfloat16 activations by torch's int8 kernel;
everything else (attention, norms, the cache) stays float32. It is for inference only: there is no
gradient through it.

The error is that of rounding each weight to 1/254 of its row's range, and of bfloat16 inputs (8
bits of mantissa): about 0.5 % of an output. Greedy decoding can then pick another token where two
were almost tied; ``benchmarks/bench_predict.py`` measures what that does to the scores.

>>> import torch
>>> from torch import nn
>>> net = nn.Sequential(nn.Linear(64, 32), nn.ReLU(), nn.Linear(32, 8))
>>> x = torch.randn(4, 64)
>>> ref = net(x)
>>> quantize_int8(net)
2
>>> type(net[0]).__name__, net[0].weight_int8.dtype
('Int8Linear', torch.int8)
>>> bool(((net(x) - ref).abs().max() / ref.abs().max()) < 0.02)
True
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

__all__ = ["Int8Linear", "quantize_int8"]

# torch's CPU kernel reads the inner dimension in blocks: other widths read past the end of the
# rows (it crashes on some), so those layers multiply by dequantized weights instead.
_BLOCK = 32


class Int8Linear(nn.Module):
    """``y = x Wᵀ + b`` with ``W`` stored as int8 rows times one float scale each (inference only)."""

    def __init__(self, weight_int8: torch.Tensor, scales: torch.Tensor, bias: torch.Tensor | None):
        super().__init__()
        if weight_int8.dtype != torch.int8 or weight_int8.dim() != 2:
            raise ValueError(f"weights must be a 2-D int8 tensor, got {weight_int8.dtype} {tuple(weight_int8.shape)}")
        self.out_features, self.in_features = weight_int8.shape
        self.register_buffer("weight_int8", weight_int8)
        self.register_buffer("scales", scales.to(torch.bfloat16))
        self.register_buffer("bias", None if bias is None else bias.detach().clone())

    @classmethod
    def from_linear(cls, linear: nn.Linear) -> Int8Linear:
        """Round ``linear``'s weights to int8, one symmetric scale per output row."""
        w = linear.weight.detach().float()
        # Rounded with the scale the kernel multiplies by (bfloat16), so that q * scale is w's nearest
        # step; a row of zeros keeps a tiny scale rather than a division by zero.
        scales = (w.abs().amax(dim=1) / 127).clamp_min(2**-100).to(torch.bfloat16)
        q = torch.round(w / scales.float()[:, None]).clamp_(-127, 127).to(torch.int8)
        return cls(q, scales, None if linear.bias is None else linear.bias.detach().float())

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        shape = x.shape
        flat = x.reshape(-1, self.in_features)
        if flat.device.type == "cpu" and self.in_features % _BLOCK == 0:
            y = torch._weight_int8pack_mm(flat.to(torch.bfloat16).contiguous(), self.weight_int8, self.scales)
            y = y.to(x.dtype)
        else:  # another device, or a width the kernel cannot take: dequantize
            w = self.weight_int8.to(x.dtype) * self.scales.to(x.dtype)[:, None]
            y = F.linear(flat, w)
        if self.bias is not None:
            y = y + self.bias.to(x.dtype)
        return y.view(*shape[:-1], self.out_features)

    def extra_repr(self) -> str:
        return f"in_features={self.in_features}, out_features={self.out_features}, bias={self.bias is not None}"


def quantize_int8(module: nn.Module) -> int:
    """Replace every ``nn.Linear`` inside ``module`` (in place) by an :class:`Int8Linear`; returns
    how many. Put the model in ``eval()`` mode first: the result cannot be trained."""
    count = 0
    for name, child in list(module.named_children()):
        if isinstance(child, nn.Linear):
            setattr(module, name, Int8Linear.from_linear(child))
            count += 1
        else:
            count += quantize_int8(child)
    return count
