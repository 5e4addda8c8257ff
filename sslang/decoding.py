"""Constrained decoding with any model: a decode loop over a step function, and sampling strategies.

The model is a *step function* (torch; this module imports torch only when called)::

    step(tokens: LongTensor[B, t], slots: LongTensor[B, t], cache) -> (logits: Tensor[B, V], cache)

``tokens`` and ``slots`` hold the whole prefix of every sequence (START first; the slot of each
token is the tokenizer's, i.e. the decoder's "type" input), ``cache`` is whatever the step
function returned last time (None on the first call), and ``logits`` are the scores of the next
token. A model with a key-value cache keeps in ``cache`` how many positions it has seen and runs
only the new ones: when every sequence's next token is forced (exactly one is allowed), the loop
appends it without calling the model, so a call may bring more than one new position.

Every step masks the raw logits with the automaton (one row gather and one add), then applies
temperature, top-k and top-p (nucleus) to the masked logits — never the other way round, or the
nucleus could hold no legal token — and draws one uniform per sequence and step from a seeded
generator, forced or not, so outputs do not depend on whether forced tokens skip the model.

>>> import torch
>>> from sslang import load_language
>>> from sslang.automaton import build_automaton
>>> auto = build_automaton(load_language())
>>> def step(tokens, slots, cache):          # a stand-in model: fixed random scores
...     g = torch.Generator().manual_seed(int(tokens.shape[1]))
...     return torch.randn(tokens.shape[0], auto.vocab_size, generator=g), cache
>>> out = decode(step, auto, 2, max_length=40, sampling=Sampling(temperature=1.0, top_p=0.9), seed=1)
>>> [len(t) <= 40 and int(t[-1]) == auto.tokenizer.stop for t in out.tokens]
[True, True]
>>> len(out.scenes[0]) == len(out.entity_logprobs[0])
True
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from .automaton import Automaton

if TYPE_CHECKING:
    import torch

    from .scene import Scene

__all__ = ["GREEDY", "Decoded", "Sampling", "StepFunction", "choose", "decode"]

#: ``step(tokens[B, t], slots[B, t], cache) -> (logits[B, V], cache)``; see the module docstring.
StepFunction = Callable[[Any, Any, Any], tuple[Any, Any]]


@dataclass(frozen=True)
class Sampling:
    """A decoding strategy: greedy (temperature 0), or sampling with temperature, top-k and top-p.

    ``top_k = 0`` and ``top_p = 1`` switch those filters off. The paper's released model samples
    with top-p 0.5 (``Sampling(top_p=0.5)``).

    >>> Sampling(temperature=0.7, top_p=0.5).greedy, GREEDY.greedy
    (False, True)
    """

    temperature: float = 1.0
    top_k: int = 0
    top_p: float = 1.0

    def __post_init__(self) -> None:
        if not (self.temperature >= 0 and math.isfinite(self.temperature)):
            raise ValueError(f"temperature must be >= 0 and finite, got {self.temperature}")
        if self.top_k < 0:
            raise ValueError(f"top_k must be >= 0 (0 = off), got {self.top_k}")
        if not 0 < self.top_p <= 1:
            raise ValueError(f"top_p must be in (0, 1] (1 = off), got {self.top_p}")

    @property
    def greedy(self) -> bool:
        return self.temperature == 0


GREEDY = Sampling(temperature=0.0)


@dataclass
class Decoded:
    """What :func:`decode` returns, one entry per sequence.

    ``tokens`` and ``slots`` run from START to STOP; ``entity_logprobs[i][j]`` is the log-probability
    (under the masked model distribution at temperature 1) of entity ``j`` of ``scenes[i]``: the sum
    over its PART, command and value tokens, a confidence for ranking detections across scenes.
    ``token_logprobs`` has one value per token (0 for START and for forced tokens).
    """

    tokens: list[np.ndarray]
    slots: list[np.ndarray]
    token_logprobs: list[np.ndarray]
    entity_logprobs: list[np.ndarray]
    scenes: list[Scene]
    model_calls: int
    steps: int


def choose(masked: torch.Tensor, sampling: Sampling, uniforms: torch.Tensor) -> torch.Tensor:
    """One token per row of masked logits [B, V]: greedy, or inverse-CDF sampling with ``uniforms`` [B].

    Only tokens with a finite masked logit can be chosen, whatever the temperature and filters.

    >>> import torch
    >>> z = torch.tensor([[0.0, float("-inf"), 1.0], [float("-inf"), 2.0, float("-inf")]])
    >>> choose(z, GREEDY, torch.zeros(2)).tolist(), choose(z, Sampling(top_k=1), torch.rand(2)).tolist()
    ([2, 1], [2, 1])
    """
    import torch

    if sampling.greedy:
        return masked.argmax(dim=-1)
    z = masked.float() / sampling.temperature
    filtered = sampling.top_k > 0 or sampling.top_p < 1
    if filtered:
        z, order = z.sort(dim=-1, descending=True)
    probs = torch.softmax(z, dim=-1)
    if sampling.top_k > 0:
        probs[:, sampling.top_k :] = 0
        probs = probs / probs.sum(dim=-1, keepdim=True)
    if sampling.top_p < 1:
        # The nucleus: the most likely tokens up to top_p of the mass (the first one always).
        cum = probs.cumsum(dim=-1)
        probs = probs * ((cum - probs) < sampling.top_p)
    cdf = probs.cumsum(dim=-1)
    # Scaled just below the total, so the index found is always a token of positive mass
    # (cdf[j - 1] <= target < cdf[j]).
    target = (uniforms * (1 - 2**-20)).unsqueeze(1) * cdf[:, -1:]
    j = torch.searchsorted(cdf, target, right=True).clamp_max_(cdf.shape[1] - 1)
    return (order.gather(1, j) if filtered else j).squeeze(1)


def decode(
    step: StepFunction,
    automaton: Automaton,
    batch_size: int,
    *,
    max_length: int | Sequence[int] | None = None,
    sampling: Sampling = GREEDY,
    seed: int = 0,
    device: Any = None,
    skip_forced: bool = True,
    origin: Sequence[float] | None = None,
    check_every: int = 16,
) -> Decoded:
    """Decode ``batch_size`` scenes with ``step`` under ``automaton``; see the module docstring.

    ``max_length`` caps each sequence (START and STOP included; one value, or one per sequence;
    default the tokenizer's). Every sequence ends with STOP within its cap and detokenizes to a scene
    the reader accepts. ``skip_forced`` appends forced tokens without a model call (the outputs
    are identical either way); deciding that needs one host synchronisation per step, and the loop
    also checks every ``check_every`` steps whether all sequences are finished.
    """
    import torch

    tok = automaton.tokenizer
    device = torch.device(device) if device is not None else torch.device("cpu")
    caps = np.broadcast_to(np.asarray(automaton.max_length if max_length is None else max_length), (batch_size,))
    width = int(caps.max(initial=2))
    batch = automaton.start(batch_size, caps, backend="torch", device=device)
    tokens = torch.full((batch_size, width), tok.pad, dtype=torch.long, device=device)
    slots = torch.full((batch_size, width), tok.pad_slot, dtype=torch.long, device=device)
    logprobs = torch.zeros((batch_size, width), dtype=torch.float32, device=device)
    tokens[:, 0] = tok.start
    slots[:, 0] = tok.start_slot
    gen = torch.Generator(device=device).manual_seed(seed)
    cache: Any = None
    calls = 0
    buffer = None
    t = 1
    for t in range(1, width):
        forced = batch.forced()
        uniforms = torch.rand(batch_size, generator=gen, device=device)  # drawn whether used or not
        if skip_forced and bool((forced >= 0).all()):
            if bool(batch.finished.all()):
                break
            nxt = forced
        else:
            logits, cache = step(tokens[:, :t], slots[:, :t], cache)
            calls += 1
            if buffer is None or buffer.dtype != logits.dtype:
                buffer = torch.empty_like(logits)
            masked = batch.apply(logits, out=buffer)
            nxt = choose(masked, sampling, uniforms)
            logprobs[:, t] = torch.log_softmax(masked.float(), dim=-1).gather(1, nxt.unsqueeze(1)).squeeze(1)
        tokens[:, t] = nxt
        batch.advance(nxt)
        slots[:, t] = batch.slots
        if t % check_every == 0 and bool(batch.finished.all()):
            break
    return _collect(automaton, tokens.cpu().numpy(), slots.cpu().numpy(), logprobs.cpu().numpy(), calls, t, origin)


def _collect(
    automaton: Automaton,
    tokens: np.ndarray,
    slots: np.ndarray,
    logprobs: np.ndarray,
    calls: int,
    steps: int,
    origin: Sequence[float] | None,
) -> Decoded:
    tok = automaton.tokenizer
    out_t, out_s, out_lp, out_e, scenes = [], [], [], [], []
    for row, srow, lrow in zip(tokens, slots, logprobs, strict=True):
        stops = np.flatnonzero(row == tok.stop)
        end = int(stops[0]) if stops.size else len(row) - 1
        seq, sl, lp = row[: end + 1], srow[: end + 1], lrow[: end + 1]
        # An entity runs from its PART (slot part_slot; PART's id may also be a value elsewhere) to the next.
        starts = np.flatnonzero(sl == tok.part_slot)
        bounds = np.append(starts, end)
        out_e.append(np.array([lp[a:b].sum() for a, b in itertools.pairwise(bounds)], dtype=np.float64))
        out_t.append(seq)
        out_s.append(sl)
        out_lp.append(lp)
        scenes.append(tok.detokenize(seq, origin))
    return Decoded(out_t, out_s, out_lp, out_e, scenes, calls, steps)
