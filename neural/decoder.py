"""The scene-program decoder: pre-norm transformer layers on ``F.scaled_dot_product_attention``.

Each position's input is its token embedding + position embedding + slot embedding (the slot is
the SceneScript "type": from the tokenizer when training, from the automaton when decoding), and,
with a value table (:func:`value_table`), the Fourier features of the number a value token stands
for, in the encoder's basis: a coordinate's on its axis, so that a written ``position_x`` and the
encoder tokens near it share a frame.
Layers: causal self-attention, cross-attention to the encoder tokens (with their padding mask),
an MLP. One module, two modes: :meth:`Decoder.forward` runs a whole sequence (training), and
:meth:`Decoder.step` runs only new positions against a :class:`KVCache` (generation): self-attention
keys and values are appended each step, cross-attention keys and values are computed once per scene.
:meth:`Decoder.step_rows` with a :class:`RowCache` is continuous batching: every row its own scene,
at its own position, and a finished row restarts with the next scene (:meth:`Decoder.admit`).

>>> import torch
>>> dec = Decoder(vocab_size=20, n_slots=6, d_model=16, n_layers=2, n_heads=2, max_length=32).eval()
>>> mem, mask = torch.randn(2, 5, 16), torch.ones(2, 5, dtype=torch.bool)
>>> tok, slot = torch.randint(0, 20, (2, 7)), torch.randint(0, 6, (2, 7))
>>> full = dec(tok, slot, mem, mask)
>>> cache = dec.new_cache(mem, mask)
>>> a = dec.step(tok[:, :3], slot[:, :3], cache)    # positions 0..2
>>> b = dec.step(tok[:, 3:], slot[:, 3:], cache)    # positions 3..6, against the cache
>>> torch.allclose(torch.cat([a, b], 1), full, atol=1e-5), cache.length
(True, 7)
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import torch
import torch.nn.functional as F
from torch import nn

from .encoder import fourier_features

if TYPE_CHECKING:
    from sslang.tokenizer import Tokenizer

__all__ = [
    "POSITION_MOMENTS",
    "Decoder",
    "DecoderLayer",
    "KVCache",
    "RowCache",
    "attention_mask",
    "moment_features",
    "value_table",
]

#: Blocks of the value features: a coordinate on x, y or z, and any other real number (a size).
_VALUE_BLOCKS = 4

#: With ``position_moments``, each memory token ends in the moments of its position (metres):
#: ``[x, y, z, x², y², z², xy]`` (``VoxelEncoder(positions=True)``).
POSITION_MOMENTS = 7
#: What a head reads of them: the attended tokens' centroid, spread along x, y, z and in plan, and
#: their x-y correlation.
_MOMENT_FEATURES = 8


def moment_features(m: torch.Tensor) -> torch.Tensor:
    """[..., 7] attention-weighted position moments → [..., 8]: the centroid (÷ 10 m), the spread
    along x, y, z and in plan (m), and the x-y correlation. A window's frame tokens spread over its
    width and height: a head that attends to them reads its extents here, which a weighted mean of
    absolute position features does not give.

    >>> p = torch.tensor([[1.0, 2.0, 0.0], [3.0, 2.0, 2.0]])    # two tokens, equal weights
    >>> m = torch.cat([p, p * p, p[:, :1] * p[:, 1:2]], -1).mean(0)
    >>> [round(v, 2) for v in moment_features(m).tolist()]
    [0.2, 0.2, 0.1, 1.0, 0.01, 1.0, 1.0, 0.0]
    """
    mx, my, mz, xx, yy, zz, xy = m.unbind(-1)
    sxx, syy, szz, sxy = xx - mx * mx, yy - my * my, zz - mz * mz, xy - mx * my

    def spread(v: torch.Tensor) -> torch.Tensor:
        return (v.clamp(min=0) + 1e-4).sqrt()  # a 1 cm floor bounds the gradient of a sharp head

    return torch.stack(
        [
            mx / 10,
            my / 10,
            mz / 10,
            spread(sxx),
            spread(syy),
            spread(szz),
            spread(sxx + syy),
            sxy / (spread(sxx) * spread(syy)),
        ],
        -1,
    )


def value_table(tokenizer: Tokenizer) -> torch.Tensor:
    """[n_slots, 5] float64 per slot: the first value token, the number of values, the value of the
    first, the step, and the block (0-2: a coordinate on x, y, z; 3: another real; -1: no number).
    Derived from the declarations, so a user's command gets it too.

    >>> from sslang import load_language
    >>> tok = load_language().tokenizer("native")
    >>> t = value_table(tok)
    >>> f = next(f for f in tok.fields["make_wall"] if f.key == "a_y")
    >>> t[f.slot].tolist()[3:], t[tok.stop_slot, 4].item()
    ([0.05, 1.0], -1.0)
    """
    table = torch.zeros((tokenizer.n_slots, 5), dtype=torch.float64)
    table[:, 4] = -1
    for fields in tokenizer.fields.values():
        for f in fields:
            t = f.param.type if f.param is not None else None
            if f.kind != "real" or t is None:
                continue
            block = "xyz".index(t.axis) if getattr(t, "axis", "") in ("x", "y", "z") else 3
            table[f.slot] = torch.tensor([f.first_token, f.size, t.min, t.resolution, block], dtype=torch.float64)
    return table


def _linear(m: nn.Module, x: torch.Tensor) -> torch.Tensor:
    """``m(x)`` for a linear layer, without ``nn.Module.__call__`` for a plain ``nn.Linear``: at the
    shipped size a decode step's products take microseconds, and the call's hook machinery cost as
    much again (forward hooks on the decoder's inner layers therefore do not run)."""
    if type(m) is nn.Linear:
        return F.linear(x, m.weight, m.bias)
    return m.forward(x)  # e.g. an Int8Linear (sslang.neural.quantize)


def _layer_norm(n: nn.LayerNorm, x: torch.Tensor) -> torch.Tensor:
    return F.layer_norm(x, n.normalized_shape, n.weight, n.bias, n.eps)


class _Attention(nn.Module):
    def __init__(self, d_model: int, n_heads: int, cross: bool, moments: bool = False):
        super().__init__()
        if d_model % n_heads:
            raise ValueError(f"d_model {d_model} is not a multiple of n_heads {n_heads}")
        self.n_heads = n_heads
        self.cross = cross
        self.d_model = d_model
        # No biases on q, k, v: a key bias gets no gradient at all (softmax ignores it), only noise
        # that Adam would turn into full-size steps.
        if cross:
            self.q = nn.Linear(d_model, d_model, bias=False)
            self.kv = nn.Linear(d_model, 2 * d_model, bias=False)
        else:
            self.qkv = nn.Linear(d_model, 3 * d_model, bias=False)
        self.out = nn.Linear(d_model, d_model)
        # Cross-attention that also reads the attended tokens' position moments (moment_features),
        # through a map that starts at zero: a trained decoder given it starts as it was.
        self.readout: nn.Linear | None = None
        if moments:
            self.readout = nn.Linear(n_heads * _MOMENT_FEATURES, d_model)
            nn.init.zeros_(self.readout.weight)
            nn.init.zeros_(self.readout.bias)

    def _heads(self, x: torch.Tensor, n: int) -> tuple[torch.Tensor, ...]:
        """[B, T, n·d] (n projections side by side) → n views [B, H, T, e]."""
        b, t, _ = x.shape
        return x.view(b, t, n, self.n_heads, -1).permute(2, 0, 3, 1, 4).unbind(0)

    def _merge(self, x: torch.Tensor) -> torch.Tensor:
        b, h, t, e = x.shape
        return _linear(self.out, x.transpose(1, 2).reshape(b, t, h * e))

    def memory_kv(self, memory: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        # Contiguous, once per scene: attention over strided views took twice as long each step.
        if self.readout is None:
            k, v = self._heads(_linear(self.kv, memory), 2)
            return k.contiguous(), v.contiguous()
        # The moments ride after each head's values, so one attention weighs both.
        k, v = self._heads(_linear(self.kv, memory[..., : self.d_model]), 2)
        m = memory[..., self.d_model :][:, None].expand(-1, self.n_heads, -1, -1)
        return k.contiguous(), torch.cat([v, m], -1)

    def self_attend(self, x: torch.Tensor, cache: KVCache | RowCache | None = None, layer: int = 0) -> torch.Tensor:
        q, k, v = self._heads(_linear(self.qkv, x), 3)
        n = q.shape[2]
        mask = None
        if cache is not None:
            k, v, mask = cache.append(layer, k, v)
        p = k.shape[2] - n  # positions already seen
        if mask is not None:  # rows at different positions (RowCache)
            y = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)
        elif n == 1:
            y = F.scaled_dot_product_attention(q, k, v)
        elif p == 0:
            y = F.scaled_dot_product_attention(q, k, v, is_causal=True)
        else:
            allowed = torch.arange(p + n, device=x.device)[None, :] <= (p + torch.arange(n, device=x.device))[:, None]
            y = F.scaled_dot_product_attention(q, k, v, attn_mask=allowed)
        return self._merge(y)

    def cross_attend(
        self, x: torch.Tensor, kv: tuple[torch.Tensor, torch.Tensor], mask: torch.Tensor | None
    ) -> torch.Tensor:
        """``mask``: [B, 1, 1, M] (True: a real memory token), or None when none is padding."""
        [q] = self._heads(_linear(self.q, x), 1)
        y = F.scaled_dot_product_attention(q, kv[0], kv[1], attn_mask=mask)
        if self.readout is None:
            return self._merge(y)
        e = q.shape[-1]
        b, h, t, _ = y.shape
        f = moment_features(y[..., e:]).transpose(1, 2).reshape(b, t, h * _MOMENT_FEATURES)
        return self._merge(y[..., :e]) + _linear(self.readout, f)


class DecoderLayer(nn.Module):
    """Pre-norm: x + SelfAttn(LN x), + CrossAttn(LN x, memory), + MLP(LN x)."""

    def __init__(self, d_model: int, n_heads: int, d_ff: int, dropout: float = 0.0, moments: bool = False):
        super().__init__()
        self.norm1 = nn.LayerNorm(d_model)
        self.self_attn = _Attention(d_model, n_heads, cross=False)
        self.norm2 = nn.LayerNorm(d_model)
        self.cross_attn = _Attention(d_model, n_heads, cross=True, moments=moments)
        self.norm3 = nn.LayerNorm(d_model)
        self.mlp = nn.Sequential(nn.Linear(d_model, d_ff), nn.GELU(), nn.Linear(d_ff, d_model))
        self.dropout = nn.Dropout(dropout)

    @torch.no_grad()
    def start_as_identity(self) -> None:
        """Zero the output projections of the three branches, so that the layer passes its input
        through unchanged: a layer added to a trained decoder leaves its logits as they were, and
        learns from there (the gradient reaches these projections first, the rest after them)."""
        for m in (self.self_attn.out, self.cross_attn.out, self.mlp[2], self.cross_attn.readout):
            if m is None:
                continue
            m.weight.zero_()
            m.bias.zero_()

    def forward(
        self,
        x: torch.Tensor,
        memory_kv: tuple[torch.Tensor, torch.Tensor],
        memory_mask: torch.Tensor | None,
        cache: KVCache | RowCache | None = None,
        layer: int = 0,
    ) -> torch.Tensor:
        """``memory_mask``: [B, 1, 1, M] or None (see :func:`attention_mask`); with ``cache``, this
        layer's (number ``layer``) self-attention keys and values are appended to it."""
        drop = self.dropout if self.training and self.dropout.p > 0 else _identity
        x = x + drop(self.self_attn.self_attend(_layer_norm(self.norm1, x), cache, layer))
        x = x + drop(self.cross_attn.cross_attend(_layer_norm(self.norm2, x), memory_kv, memory_mask))
        up, act, down = self.mlp
        h = F.gelu(_linear(up, _layer_norm(self.norm3, x)), approximate=act.approximate)
        return x + drop(_linear(down, h))


def _identity(x: torch.Tensor) -> torch.Tensor:
    return x


def attention_mask(memory_mask: torch.Tensor) -> torch.Tensor | None:
    """[B, M] padding mask (True: real) → the [B, 1, 1, M] mask of ``scaled_dot_product_attention``,
    or None when nothing is padding: one scene, or scenes of one size; a mask costs time per call.

    >>> attention_mask(torch.ones(2, 3, dtype=torch.bool)) is None, attention_mask(torch.tensor([[True, False]])).shape
    (True, torch.Size([1, 1, 1, 2]))
    """
    return None if bool(memory_mask.all()) else memory_mask[:, None, None, :]


@dataclass
class KVCache:
    """What :meth:`Decoder.step` keeps between calls: per layer, the self-attention K/V of every
    position seen so far and the cross-attention K/V of the scene's memory.

    The self-attention K/V live in buffers that grow by doubling, written in place (a step copies
    only its new positions, not the whole history); :attr:`self_kv` are views of the positions seen.
    ``memory_rows`` [B] says which scene's memory each row attends to; :meth:`reorder` (beam search)
    moves the memory K/V only when a row changes scene, which beams never do.
    """

    memory_kv: list[tuple[torch.Tensor, torch.Tensor]]
    memory_mask: torch.Tensor
    buffers: list[tuple[torch.Tensor, torch.Tensor] | None]
    length: int = 0
    memory_rows: torch.Tensor | None = None

    def __post_init__(self) -> None:
        self.attn_mask = attention_mask(self.memory_mask)

    @property
    def self_kv(self) -> list[tuple[torch.Tensor, torch.Tensor] | None]:
        """Per layer, the [B, H, length, e] keys and values of the positions seen (views), or None."""
        n = self.length
        return [None if b is None else (b[0][:, :, :n], b[1][:, :, :n]) for b in self.buffers]

    def append(self, layer: int, k: torch.Tensor, v: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, None]:
        """Write the [B, H, n, e] keys and values of positions ``length`` .. ``length + n - 1`` of
        ``layer``; returns those of every position up to them, and no mask: the usual causal one
        (``length`` moves on in :meth:`Decoder.step`, after the last layer)."""
        a, n = self.length, k.shape[2]
        buf = self.buffers[layer]
        if buf is None or a + n > buf[0].shape[2]:
            cap = max(64, 2 * (a + n))
            old = (k[:, :, :0], v[:, :, :0]) if buf is None else buf
            buf = self.buffers[layer] = (_with_capacity(old[0], cap), _with_capacity(old[1], cap))
        buf[0][:, :, a : a + n] = k
        buf[1][:, :, a : a + n] = v
        return buf[0][:, :, : a + n], buf[1][:, :, : a + n], None

    def reorder(self, parents: torch.Tensor) -> KVCache:
        """Row ``b`` becomes the old row ``parents[b]`` (beam search keeps the best extensions; fewer
        rows drop the rest, as compaction does); in place.

        >>> dec = Decoder(vocab_size=20, n_slots=6, d_model=16, n_layers=1, n_heads=2, max_length=8).eval()
        >>> mem = torch.randn(1, 3, 16).repeat(2, 1, 1)
        >>> cache = dec.new_cache(mem, torch.ones(2, 3, dtype=torch.bool), memory_rows=torch.zeros(2, dtype=torch.long))
        >>> _ = dec.step(torch.tensor([[1], [2]]), torch.tensor([[0], [0]]), cache)
        >>> k = cache.self_kv[0][0].clone()
        >>> torch.equal(cache.reorder(torch.tensor([1, 1])).self_kv[0][0], k[[1, 1]])
        True
        """
        parents = parents.to(self.memory_mask.device)
        n = self.length
        # Only the positions seen are copied; the buffers keep their capacity.
        self.buffers = [
            None if b is None else tuple(_regrow(z, parents, n) for z in b)  # type: ignore[misc]
            for b in self.buffers
        ]
        rows = self.memory_rows
        if rows is None:
            rows = torch.arange(len(self.memory_mask), device=parents.device)
        moved = rows[parents]
        if not torch.equal(moved, rows):
            self.memory_kv = [(k[parents], v[parents]) for k, v in self.memory_kv]
            self.memory_mask = self.memory_mask[parents]
            self.attn_mask = attention_mask(self.memory_mask)
        self.memory_rows = moved
        return self


def _with_capacity(buf: torch.Tensor, cap: int) -> torch.Tensor:
    """``buf`` [B, H, T, e] padded along T to ``cap`` positions (its content kept, the rest zeros)."""
    return F.pad(buf, (0, 0, 0, cap - buf.shape[2]))


def _regrow(buf: torch.Tensor, rows: torch.Tensor, n: int) -> torch.Tensor:
    out = buf.new_empty((len(rows), *buf.shape[1:]))
    out[:, :, :n] = buf[rows, :, :n]
    return out


class RowCache:
    """A cache for continuous batching: each row holds its own sequence, at its own position.

    A row is (re)started with :meth:`Decoder.admit` (its scene's memory K/V, computed once, and
    length 0) while the others go on; :meth:`Decoder.step_rows` then runs one new position in every
    row, each at its own ``lengths[b]``, with a padding mask over the self-attention history and
    over the memories (padded to the longest admitted). :meth:`keep` drops finished rows.

    >>> dec = Decoder(vocab_size=20, n_slots=6, d_model=16, n_layers=1, n_heads=2, max_length=16).eval()
    >>> cache = dec.new_row_cache(2)
    >>> dec.admit(cache, 0, torch.randn(3, 16)); dec.admit(cache, 1, torch.randn(5, 16))
    >>> dec.step_rows(torch.tensor([1, 1]), torch.tensor([0, 0]), cache).shape, cache.lengths.tolist()
    (torch.Size([2, 20]), [1, 1])
    >>> dec.admit(cache, 0, torch.randn(4, 16)); cache.lengths.tolist()   # a new scene in row 0
    [0, 1]
    """

    def __init__(
        self,
        n_layers: int,
        rows: int,
        heads: int,
        head_dim: int,
        device: torch.device,
        dtype: torch.dtype,
        memory_value_dim: int | None = None,
    ):
        z = torch.zeros((rows, heads, 0, head_dim), device=device, dtype=dtype)
        self.memory_k = [z] * n_layers
        # The memory's values may be wider than the keys (the position moments ride after them).
        zv = z.new_zeros((rows, heads, 0, memory_value_dim or head_dim))
        self.memory_v = [zv] * n_layers
        self.memory_mask = torch.zeros((rows, 0), dtype=torch.bool, device=device)
        self.k = [z] * n_layers
        self.v = [z] * n_layers
        self.lengths = torch.zeros(rows, dtype=torch.int64, device=device)
        self._rows = torch.arange(rows, device=device)
        self._max_length = 0  # the longest history, set by begin_step
        self._step_mask: torch.Tensor | None = None
        self.attn_mask: torch.Tensor | None = None

    def __len__(self) -> int:
        return len(self.lengths)

    def set_memory(self, row: int, kv: list[tuple[torch.Tensor, torch.Tensor]]) -> None:
        """Row ``row`` attends to these per-layer [H, M, e] memory keys and values from now on."""
        m = kv[0][0].shape[1]
        width = self.memory_mask.shape[1]
        if m > width:  # pad every row's memory to the new widest (padding is masked out)
            grow = m - width
            pad = lambda z: F.pad(z, (0, 0, 0, grow))  # noqa: E731
            self.memory_k = [pad(z) for z in self.memory_k]
            self.memory_v = [pad(z) for z in self.memory_v]
            self.memory_mask = F.pad(self.memory_mask, (0, grow), value=False)
        for i, (k, v) in enumerate(kv):
            self.memory_k[i][row, :, :m] = k
            self.memory_v[i][row, :, :m] = v
        self.memory_mask[row] = False
        self.memory_mask[row, :m] = True
        self.attn_mask = attention_mask(self.memory_mask)
        self.lengths[row] = 0

    def append(
        self, layer: int, k: torch.Tensor, v: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """Write each row's [B, H, 1, e] key and value at its own position; returns every row's
        history up to the longest, and the mask of the positions each row has (None: all of them)."""
        if k.shape[2] != 1:
            raise ValueError(f"a RowCache takes one position a step, got {k.shape[2]}")
        need = int(self._max_length) + 1
        if need > self.k[layer].shape[2]:
            cap = max(64, 2 * need)
            self.k[layer], self.v[layer] = _with_capacity(self.k[layer], cap), _with_capacity(self.v[layer], cap)
        self.k[layer][self._rows, :, self.lengths] = k[:, :, 0]
        self.v[layer][self._rows, :, self.lengths] = v[:, :, 0]
        return self.k[layer][:, :, :need], self.v[layer][:, :, :need], self._step_mask

    def begin_step(self) -> None:
        """Before the layers of a step: the longest history, and the mask of each row's positions."""
        lengths = self.lengths
        self._max_length = int(lengths.max()) if len(lengths) else 0
        if len(lengths) and self._max_length == int(lengths.min()):
            self._step_mask = None  # every row at one position: nothing to mask (a mask costs time)
            return
        pos = torch.arange(self._max_length + 1, device=lengths.device)
        self._step_mask = (pos[None, :] <= lengths[:, None])[:, None, None, :]

    def keep(self, rows: torch.Tensor) -> None:
        """Only ``rows`` go on, in this order (finished rows leave the batch)."""
        rows = torch.as_tensor(rows, dtype=torch.int64, device=self.lengths.device)
        self.memory_k = [z[rows] for z in self.memory_k]
        self.memory_v = [z[rows] for z in self.memory_v]
        self.memory_mask = self.memory_mask[rows]
        self.attn_mask = attention_mask(self.memory_mask)
        self.k = [z[rows] for z in self.k]
        self.v = [z[rows] for z in self.v]
        self.lengths = self.lengths[rows]
        self._rows = torch.arange(len(rows), device=self.lengths.device)


class Decoder(nn.Module):
    """Token + position + slot embeddings, pre-norm layers, final LayerNorm, the release's head MLP."""

    def __init__(
        self,
        vocab_size: int,
        n_slots: int,
        d_model: int,
        n_layers: int,
        n_heads: int,
        max_length: int,
        d_ff: int | None = None,
        dropout: float = 0.0,
        *,
        values: torch.Tensor | None = None,
        fourier_bands: int = 10,
        extent_m: float = 25.6,
        position_moments: bool = False,
    ):
        super().__init__()
        self.max_length = max_length
        #: the memory's last POSITION_MOMENTS channels are its tokens' position moments
        self.position_moments = position_moments
        self.token_embedding = nn.Embedding(vocab_size, d_model)
        self.position_embedding = nn.Embedding(max_length, d_model)
        self.slot_embedding = nn.Embedding(n_slots, d_model)
        self.layers = nn.ModuleList(
            DecoderLayer(d_model, n_heads, d_ff or 4 * d_model, dropout, position_moments) for _ in range(n_layers)
        )
        self.norm = nn.LayerNorm(d_model)
        self.head = nn.Sequential(
            nn.Linear(d_model, 2 * d_model),
            nn.ReLU(),
            nn.Linear(2 * d_model, d_model),
            nn.ReLU(),
            nn.Linear(d_model, vocab_size),
        )
        for emb in (self.token_embedding, self.position_embedding, self.slot_embedding):
            nn.init.normal_(emb.weight, std=0.02)
        self.value_projection: nn.Linear | None = None
        if values is not None:
            if values.shape != (n_slots, 5):
                raise ValueError(f"value table of shape {tuple(values.shape)}; expected ({n_slots}, 5)")
            self.fourier_bands, self.extent_m = fourier_bands, extent_m
            self.register_buffer("value_first", values[:, 0].long(), persistent=False)
            self.register_buffer("value_size", values[:, 1].long(), persistent=False)
            self.register_buffer("value_min", values[:, 2].float(), persistent=False)
            self.register_buffer("value_step", values[:, 3].float(), persistent=False)
            self.register_buffer("value_block", values[:, 4].long(), persistent=False)
            # Zero at first: a trained decoder given this branch starts as it was.
            self.value_projection = nn.Linear(_VALUE_BLOCKS * (2 * fourier_bands + 1), d_model)
            nn.init.zeros_(self.value_projection.weight)
            nn.init.zeros_(self.value_projection.bias)

    def value_features(self, tokens: torch.Tensor, slots: torch.Tensor) -> torch.Tensor:
        """[...] tokens and slots → [..., 4 · (2 · bands + 1)]: each value token's number in metres
        (divided by the encoder's extent, as its coordinates are) through ``fourier_features``, in
        its block; zeros where a position holds no number."""
        k = tokens - self.value_first[slots]
        block = torch.where((k >= 0) & (k < self.value_size[slots]), self.value_block[slots], -1)
        x = (self.value_min[slots] + k.clamp(min=0) * self.value_step[slots]) / self.extent_m
        f = fourier_features(x[..., None].to(self.token_embedding.weight.dtype), self.fourier_bands)
        onehot = block[..., None] == torch.arange(_VALUE_BLOCKS, device=block.device)
        return (onehot[..., None] * f[..., None, :]).flatten(-2)

    def _inputs(self, tokens: torch.Tensor, slots: torch.Tensor, pos: torch.Tensor) -> torch.Tensor:
        x = self.token_embedding(tokens) + self.position_embedding(pos) + self.slot_embedding(slots)
        if self.value_projection is not None:
            x = x + self.value_projection(self.value_features(tokens, slots))
        return x

    def _embed(self, tokens: torch.Tensor, slots: torch.Tensor, start: int) -> torch.Tensor:
        t = tokens.shape[1]
        if start + t > self.max_length:
            raise ValueError(f"{start + t} positions; this decoder has {self.max_length}")
        pos = torch.arange(start, start + t, device=tokens.device)
        return self._inputs(tokens, slots, pos[None])

    def memory_kv(self, memory: torch.Tensor) -> list[tuple[torch.Tensor, torch.Tensor]]:
        return [layer.cross_attn.memory_kv(memory) for layer in self.layers]

    def _logits(self, x: torch.Tensor) -> torch.Tensor:
        """The final norm and the head MLP (its layers called as functions: see ``_linear``)."""
        x = _layer_norm(self.norm, x)
        for m in self.head:
            x = F.relu(x) if type(m) is nn.ReLU else _linear(m, x)
        return x

    def forward(
        self, tokens: torch.Tensor, slots: torch.Tensor, memory: torch.Tensor, memory_mask: torch.Tensor
    ) -> torch.Tensor:
        """Teacher forcing: [B, T] tokens and slots → [B, T, V] logits of each next token."""
        x = self._embed(tokens, slots, 0)
        mask = attention_mask(memory_mask)
        for layer in self.layers:
            x = layer(x, layer.cross_attn.memory_kv(memory), mask)
        return self._logits(x)

    def new_cache(
        self, memory: torch.Tensor, memory_mask: torch.Tensor, *, memory_rows: torch.Tensor | None = None
    ) -> KVCache:
        """An empty cache for these sequences; cross-attention K/V are computed here, once.

        ``memory_rows`` [B]: the scene of each row, where rows share a scene's memory (beam search);
        default: every row its own scene."""
        return KVCache(self.memory_kv(memory), memory_mask, [None] * len(self.layers), memory_rows=memory_rows)

    def step(self, tokens: torch.Tensor, slots: torch.Tensor, cache: KVCache) -> torch.Tensor:
        """Run the next ``n`` positions ([B, n] tokens and slots) after the ``cache.length`` already seen;
        appends their keys and values to ``cache`` and returns their [B, n, V] logits."""
        x = self._embed(tokens, slots, cache.length)
        for i, layer in enumerate(self.layers):
            x = layer(x, cache.memory_kv[i], cache.attn_mask, cache, i)
        cache.length += tokens.shape[1]
        return self._logits(x)

    def new_row_cache(self, rows: int) -> RowCache:
        """An empty :class:`RowCache` of ``rows`` rows (continuous batching); start each with :meth:`admit`."""
        w = self.token_embedding.weight
        att = self.layers[0].self_attn
        e = w.shape[1] // att.n_heads
        extra = POSITION_MOMENTS if self.position_moments else 0
        return RowCache(len(self.layers), rows, att.n_heads, e, w.device, w.dtype, memory_value_dim=e + extra)

    def admit(self, cache: RowCache, row: int, memory: torch.Tensor) -> None:
        """Start a new sequence in ``row`` of ``cache``, attending to ``memory`` [M, d] (one scene's
        encoder tokens, no padding); the other rows are untouched."""
        kv = [(k[0], v[0]) for k, v in self.memory_kv(memory[None])]
        cache.set_memory(row, kv)

    def step_rows(self, tokens: torch.Tensor, slots: torch.Tensor, cache: RowCache) -> torch.Tensor:
        """One new position in every row of ``cache`` ([B] tokens and slots), each at its own
        ``cache.lengths[b]``; returns the [B, V] logits of each row's next token."""
        pos = cache.lengths
        if len(pos) and int(pos.max()) >= self.max_length:
            raise ValueError(f"{int(pos.max()) + 1} positions; this decoder has {self.max_length}")
        x = self._inputs(tokens, slots, pos)[:, None]
        cache.begin_step()
        for i, layer in enumerate(self.layers):
            x = layer(x, (cache.memory_k[i], cache.memory_v[i]), cache.attn_mask, cache, i)
        cache.lengths += 1
        return self._logits(x[:, 0])
