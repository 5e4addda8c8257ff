"""The scene-program decoder: pre-norm transformer layers on ``F.scaled_dot_product_attention``.

Each position's input is its token embedding + position embedding + slot embedding (the slot is
the SceneScript "type": from the tokenizer when training, from the automaton when decoding).
Layers: causal self-attention, cross-attention to the encoder tokens (with their padding mask),
an MLP. One module, two modes: :meth:`Decoder.forward` runs a whole sequence (training), and
:meth:`Decoder.step` runs only new positions against a :class:`KVCache` (generation): self-attention
keys and values are appended each step, cross-attention keys and values are computed once per scene.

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

import torch
import torch.nn.functional as F
from torch import nn

__all__ = ["Decoder", "DecoderLayer", "KVCache"]


class _Attention(nn.Module):
    def __init__(self, d_model: int, n_heads: int, cross: bool):
        super().__init__()
        if d_model % n_heads:
            raise ValueError(f"d_model {d_model} is not a multiple of n_heads {n_heads}")
        self.n_heads = n_heads
        self.cross = cross
        # No biases on q, k, v: a key bias gets no gradient at all (softmax ignores it), only noise
        # that Adam would turn into full-size steps.
        if cross:
            self.q = nn.Linear(d_model, d_model, bias=False)
            self.kv = nn.Linear(d_model, 2 * d_model, bias=False)
        else:
            self.qkv = nn.Linear(d_model, 3 * d_model, bias=False)
        self.out = nn.Linear(d_model, d_model)

    def _heads(self, x: torch.Tensor) -> torch.Tensor:
        b, t, d = x.shape
        return x.view(b, t, self.n_heads, d // self.n_heads).transpose(1, 2)

    def _merge(self, x: torch.Tensor) -> torch.Tensor:
        b, h, t, e = x.shape
        return self.out(x.transpose(1, 2).reshape(b, t, h * e))

    def memory_kv(self, memory: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        k, v = self.kv(memory).chunk(2, dim=-1)
        return self._heads(k), self._heads(v)

    def self_attend(
        self, x: torch.Tensor, past: tuple[torch.Tensor, torch.Tensor] | None
    ) -> tuple[torch.Tensor, tuple[torch.Tensor, torch.Tensor]]:
        q, k, v = (self._heads(z) for z in self.qkv(x).chunk(3, dim=-1))
        n = q.shape[2]
        if past is not None and past[0].shape[2]:
            k = torch.cat([past[0], k], dim=2)
            v = torch.cat([past[1], v], dim=2)
        p = k.shape[2] - n  # positions already seen
        if n == 1:
            y = F.scaled_dot_product_attention(q, k, v)
        elif p == 0:
            y = F.scaled_dot_product_attention(q, k, v, is_causal=True)
        else:
            allowed = torch.arange(p + n, device=x.device)[None, :] <= (p + torch.arange(n, device=x.device))[:, None]
            y = F.scaled_dot_product_attention(q, k, v, attn_mask=allowed)
        return self._merge(y), (k, v)

    def cross_attend(self, x: torch.Tensor, kv: tuple[torch.Tensor, torch.Tensor], mask: torch.Tensor) -> torch.Tensor:
        q = self._heads(self.q(x))
        y = F.scaled_dot_product_attention(q, kv[0], kv[1], attn_mask=mask[:, None, None, :])
        return self._merge(y)


class DecoderLayer(nn.Module):
    """Pre-norm: x + SelfAttn(LN x), + CrossAttn(LN x, memory), + MLP(LN x)."""

    def __init__(self, d_model: int, n_heads: int, d_ff: int, dropout: float = 0.0):
        super().__init__()
        self.norm1 = nn.LayerNorm(d_model)
        self.self_attn = _Attention(d_model, n_heads, cross=False)
        self.norm2 = nn.LayerNorm(d_model)
        self.cross_attn = _Attention(d_model, n_heads, cross=True)
        self.norm3 = nn.LayerNorm(d_model)
        self.mlp = nn.Sequential(nn.Linear(d_model, d_ff), nn.GELU(), nn.Linear(d_ff, d_model))
        self.dropout = nn.Dropout(dropout)

    def forward(
        self,
        x: torch.Tensor,
        memory_kv: tuple[torch.Tensor, torch.Tensor],
        memory_mask: torch.Tensor,
        past: tuple[torch.Tensor, torch.Tensor] | None = None,
    ) -> tuple[torch.Tensor, tuple[torch.Tensor, torch.Tensor]]:
        y, kv = self.self_attn.self_attend(self.norm1(x), past)
        x = x + self.dropout(y)
        x = x + self.dropout(self.cross_attn.cross_attend(self.norm2(x), memory_kv, memory_mask))
        x = x + self.dropout(self.mlp(self.norm3(x)))
        return x, kv


@dataclass
class KVCache:
    """What :meth:`Decoder.step` keeps between calls: per layer, the self-attention K/V of every
    position seen so far and the cross-attention K/V of the scene's memory.

    ``memory_rows`` [B] says which scene's memory each row attends to; :meth:`reorder` (beam search)
    moves the memory K/V only when a row changes scene, which beams never do.
    """

    memory_kv: list[tuple[torch.Tensor, torch.Tensor]]
    memory_mask: torch.Tensor
    self_kv: list[tuple[torch.Tensor, torch.Tensor] | None]
    length: int = 0
    memory_rows: torch.Tensor | None = None

    def reorder(self, parents: torch.Tensor) -> KVCache:
        """Row ``b`` becomes the old row ``parents[b]`` (beam search keeps the best extensions); in place.

        >>> dec = Decoder(vocab_size=20, n_slots=6, d_model=16, n_layers=1, n_heads=2, max_length=8).eval()
        >>> mem = torch.randn(1, 3, 16).repeat(2, 1, 1)
        >>> cache = dec.new_cache(mem, torch.ones(2, 3, dtype=torch.bool), memory_rows=torch.zeros(2, dtype=torch.long))
        >>> _ = dec.step(torch.tensor([[1], [2]]), torch.tensor([[0], [0]]), cache)
        >>> k = cache.self_kv[0][0].clone()
        >>> torch.equal(cache.reorder(torch.tensor([1, 1])).self_kv[0][0], k[[1, 1]])
        True
        """
        parents = parents.to(self.memory_mask.device)
        self.self_kv = [None if kv is None else (kv[0][parents], kv[1][parents]) for kv in self.self_kv]
        rows = self.memory_rows
        if rows is None:
            rows = torch.arange(len(self.memory_mask), device=parents.device)
        moved = rows[parents]
        if not torch.equal(moved, rows):
            self.memory_kv = [(k[parents], v[parents]) for k, v in self.memory_kv]
            self.memory_mask = self.memory_mask[parents]
        self.memory_rows = moved
        return self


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
    ):
        super().__init__()
        self.max_length = max_length
        self.token_embedding = nn.Embedding(vocab_size, d_model)
        self.position_embedding = nn.Embedding(max_length, d_model)
        self.slot_embedding = nn.Embedding(n_slots, d_model)
        self.layers = nn.ModuleList(
            DecoderLayer(d_model, n_heads, d_ff or 4 * d_model, dropout) for _ in range(n_layers)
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

    def _embed(self, tokens: torch.Tensor, slots: torch.Tensor, start: int) -> torch.Tensor:
        t = tokens.shape[1]
        if start + t > self.max_length:
            raise ValueError(f"{start + t} positions; this decoder has {self.max_length}")
        pos = torch.arange(start, start + t, device=tokens.device)
        return self.token_embedding(tokens) + self.position_embedding(pos)[None] + self.slot_embedding(slots)

    def memory_kv(self, memory: torch.Tensor) -> list[tuple[torch.Tensor, torch.Tensor]]:
        return [layer.cross_attn.memory_kv(memory) for layer in self.layers]

    def forward(
        self, tokens: torch.Tensor, slots: torch.Tensor, memory: torch.Tensor, memory_mask: torch.Tensor
    ) -> torch.Tensor:
        """Teacher forcing: [B, T] tokens and slots → [B, T, V] logits of each next token."""
        x = self._embed(tokens, slots, 0)
        for layer in self.layers:
            x, _ = layer(x, layer.cross_attn.memory_kv(memory), memory_mask)
        return self.head(self.norm(x))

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
            x, cache.self_kv[i] = layer(x, cache.memory_kv[i], cache.memory_mask, cache.self_kv[i])
        cache.length += tokens.shape[1]
        return self.head(self.norm(x))
