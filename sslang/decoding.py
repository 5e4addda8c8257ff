"""Constrained decoding with any model: a decode loop over a step function, beam search, samplers.

The model is a *step function* (torch; this module imports torch only when called)::

    step(tokens: LongTensor[B, t], slots: LongTensor[B, t], cache) -> (logits: Tensor[B, V], cache)

``tokens`` and ``slots`` hold the whole prefix of every sequence (START first; the slot of each
token is the tokenizer's, i.e. the decoder's "type" input), ``cache`` is whatever the step
function returned last time (None on the first call), and ``logits`` are the scores of the next
token. A model with a key-value cache keeps in ``cache`` how many positions it has seen and runs
only the new ones: when every sequence's next token is forced (exactly one is allowed, or it is
part of a given prefix), the loop appends it without calling the model, so a call may bring more
than one new position.

Every step masks the raw logits with the automaton (one row gather and one add), then applies
temperature, top-k and top-p (nucleus) to the masked logits — never the other way round, or the
nucleus could hold no legal token — and draws one uniform per sequence and step from a seeded
generator, forced or not, so outputs do not depend on whether forced tokens skip the model. A row
whose logits leave no legal choice (every allowed logit -inf, a NaN, +inf) stops the loop at that
step with a :class:`~sslang.automaton.DecodeError` naming the row and the state.

:func:`decode` also takes a ``prefix`` (a partial scene such as its known walls, or tokens: the
rest is decoded after it, conditioned on it), the ``origin`` the scene is detokenized with (the
mask then allows only coordinates that land inside the declared ranges), and ``beam`` (beam
search, :func:`beam_search`). Its result has one log-probability per entity, a confidence.

With ``draft=N`` (and a step function that has ``verify`` and ``rewind``), the loop drafts the next
N tokens along the grammar before each call, from what each row wrote before (a coordinate repeats
the last one of its axis, a height the last height), the model scores all of them in that one call,
and the drafts are kept up to the first that differs from the token picked there: speculative
decoding without a second model, with the tokens of the plain loop.

For a loop of your own, the per-step API is :class:`~sslang.automaton.BatchState` (``start``,
``apply``, ``validate``, ``advance``, ``slots``, ``reset``, ``reorder``), :func:`choose` and
:func:`filter_logits`; :class:`sslang.hf.SceneLogitsProcessor` adapts it to Hugging Face ``generate``.
:func:`decode_stream` is continuous batching over a :class:`RowModel` (rows at their own positions):
the moment a sequence ends, the next item starts in its row.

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
>>> best = decode(step, auto, 2, max_length=40, beam=3)   # beam search: the likeliest of 3 beams
>>> bool(best.logprob[0] >= decode(step, auto, 1, max_length=40).logprob[0] - 1e-4)
True
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from .automaton import Automaton, DecodeError, Prefix
from .scene import Scene
from .tokenizer import TokenSequence

if TYPE_CHECKING:
    import torch

    from .automaton import BatchState

__all__ = [
    "GREEDY",
    "Decoded",
    "ReorderCache",
    "RowModel",
    "Sampling",
    "StepFunction",
    "StreamItem",
    "beam_search",
    "choose",
    "decode",
    "decode_stream",
    "filter_logits",
]

#: ``step(tokens[B, t], slots[B, t], cache) -> (logits[B, V], cache)``; see the module docstring.
StepFunction = Callable[[Any, Any, Any], tuple[Any, Any]]

#: ``reorder_cache(cache, parents[B]) -> cache``: row ``b`` of the new cache is row ``parents[b]`` of
#: the old one (beam search).
ReorderCache = Callable[[Any, Any], Any]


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
    """What :func:`decode` returns, one entry per sequence (per scene, with beam search: its best beam).

    ``tokens`` and ``slots`` run from START to STOP; ``entity_logprobs[i][j]`` is the log-probability
    (under the masked model distribution at temperature 1) of entity ``j`` of ``scenes[i]``: the sum
    over its PART, command and value tokens, a confidence for ranking detections across scenes.
    ``token_logprobs`` has one value per token (0 for START, for forced tokens and for the prefix's
    tokens); ``logprob`` is their sum (the beam score). The first ``prefix_entities[i]`` entities of
    ``scenes[i]`` began in the given prefix (their logprob covers only the tokens decoded after
    it). ``origins[i]`` is the origin ``scenes[i]`` was detokenized with.
    """

    tokens: list[np.ndarray]
    slots: list[np.ndarray]
    token_logprobs: list[np.ndarray]
    entity_logprobs: list[np.ndarray]
    scenes: list[Scene]
    model_calls: int
    steps: int
    logprob: np.ndarray = field(default_factory=lambda: np.zeros(0))
    prefix_entities: list[int] = field(default_factory=list)
    origins: list[tuple[float, ...] | None] = field(default_factory=list)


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


def filter_logits(masked: torch.Tensor, sampling: Sampling) -> torch.Tensor:
    """Masked logits [B, V] divided by the temperature, with -inf outside top-k and the top-p nucleus
    (greedy: everything but the best token): sampling from ``softmax`` of the result is what
    :func:`choose` samples. For samplers of other libraries (Hugging Face's, say), after the mask.

    >>> import torch
    >>> z = torch.tensor([[0.0, float("-inf"), 1.0, 3.0]])
    >>> filter_logits(z, Sampling(top_k=2)).tolist(), filter_logits(z, GREEDY).tolist()
    ([[-inf, -inf, 1.0, 3.0]], [[-inf, -inf, -inf, 3.0]])
    """
    import torch

    z = masked.float()
    if sampling.greedy:
        keep = torch.zeros_like(z, dtype=torch.bool).scatter_(1, z.argmax(dim=-1, keepdim=True), True)
        return z.masked_fill(~keep, float("-inf"))
    z = z / sampling.temperature
    if sampling.top_k == 0 and sampling.top_p == 1:
        return z
    s, order = z.sort(dim=-1, descending=True)
    keep = torch.ones_like(s, dtype=torch.bool)
    if sampling.top_k > 0:
        keep[:, sampling.top_k :] = False
    if sampling.top_p < 1:
        probs = torch.softmax(s.masked_fill(~keep, float("-inf")), dim=-1)
        keep &= (probs.cumsum(dim=-1) - probs) < sampling.top_p
    out = torch.full_like(z, float("-inf"))
    return out.scatter_(1, order, s.masked_fill(~keep, float("-inf")))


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
    origin: Sequence[float] | Sequence[Sequence[float] | None] | None = None,
    prefix: Prefix | Sequence[Prefix | None] | None = None,
    beam: int = 1,
    reorder_cache: ReorderCache | None = None,
    check_every: int = 16,
    compact: bool = False,
    draft: int = 0,
) -> Decoded:
    """Decode ``batch_size`` scenes with ``step`` under ``automaton``; see the module docstring.

    ``max_length`` caps each sequence (START and STOP included; one value, or one per sequence;
    default the tokenizer's). Every sequence ends with STOP within its cap and detokenizes to a scene
    the reader accepts.

    ``origin`` is what the scenes are detokenized with (one (x, y, z), or one per sequence): for
    the ase profile the point cloud's minimum corner, for a voxelized input its shift. The mask
    then allows only coordinate tokens whose shifted value is inside the declared range.

    ``prefix`` (one for all, or one per sequence; None: none) is what each sequence starts with:
    a partial Scene (say, its known walls: the model then predicts the doors, windows and objects),
    a TokenSequence, or token ids from START. It is checked first (:class:`DecodeError` naming the
    position), then fed to the model as forced tokens; the profile's command order still applies
    (in the native profile, walls come before doors). A Scene is tokenized with ``origin``.

    ``beam`` > 1 runs :func:`beam_search` (greedy only); ``reorder_cache`` is passed on to it.

    ``skip_forced`` appends forced tokens without a model call (the outputs are identical either
    way); deciding that needs one host synchronisation per step, and the loop also checks every
    ``check_every`` steps whether all sequences are finished. A row whose logits leave no legal
    choice raises :class:`DecodeError` at that step.

    ``compact`` drops finished sequences from the model's batch (at those checks): the step
    function then sees only the rows still open, in their order, and its cache is cut to them with
    ``reorder_cache(cache, kept)`` (default: as in :func:`beam_search`, where an object's
    ``reorder`` must accept fewer rows). The outputs are the same; a batch of scenes of different
    lengths then costs about the sum of their lengths instead of the longest one times the batch.

    ``draft`` > 0 drafts up to that many tokens ahead of each model call and checks them all in
    that one call (speculative decoding without a second model): the draft of a position is the
    token its row took last in the same class (:attr:`~sslang.automaton.Automaton.draft_class`:
    a coordinate repeats the last one of its axis, as where a wall starts at the last one's end,
    a height repeats the last height), or the grammar's only token. The model scores every
    drafted position at once; the loop then picks each position's token from its masked logits
    exactly as without drafts (same sampler, the same uniform for that position), keeps the drafts
    up to the first that differs from the pick in some row, takes that pick, and forgets the rest
    (``step.rewind``). So the tokens are those of the plain loop, with fewer model calls. It needs
    a step function with ``verify(tokens, slots, cache, n) -> (logits[B, n, V], cache)``, the
    next-token logits after each of the last ``n`` positions, and ``rewind(cache, length) ->
    cache``, which forgets every position from ``length`` on (:meth:`SceneScriptModel.step_function`
    has both). Not with ``beam``.
    """
    if draft < 0:
        raise ValueError(f"draft must be >= 0 (0 = off), got {draft}")
    if beam != 1:
        if beam < 1:
            raise ValueError(f"beam must be >= 1, got {beam}")
        if not sampling.greedy:
            raise ValueError("beam search picks the likeliest sequences: use sampling=GREEDY (the default) with beam")
        return beam_search(
            step,
            automaton,
            batch_size,
            beam,
            max_length=max_length,
            device=device,
            origin=origin,
            prefix=prefix,
            reorder_cache=reorder_cache,
            skip_forced=skip_forced,
        )
    import torch

    run = _Run(automaton, batch_size, max_length, device, origin, prefix)
    if draft:
        if not (callable(getattr(step, "verify", None)) and callable(getattr(step, "rewind", None))):
            raise ValueError(
                "draft needs a step function with verify(tokens, slots, cache, n) and rewind(cache, length), "
                "such as SceneScriptModel.step_function's"
            )
        return _decode_drafted(run, step, draft, sampling, seed, skip_forced, compact, reorder_cache)
    batch, tokens, slots, logprobs = run.batch, run.tokens, run.slots, run.logprobs
    gen = torch.Generator(device=run.device).manual_seed(seed)
    cache: Any = None
    t = 1
    for t in range(1, run.width):
        forced = run.forced(t)
        uniforms = torch.rand(batch_size, generator=gen, device=run.device)  # drawn whether used or not
        if skip_forced and bool((forced >= 0).all()):
            if bool(batch.finished.all()):
                break
            nxt = forced
        else:
            masked, cache = run.masked_step(step, t, cache)
            nxt, logprobs[:, t] = _pick(batch, masked, forced, forced < 0, sampling, uniforms, t)
        tokens[:, t] = nxt
        batch.advance(nxt)
        slots[:, t] = batch.slots
        if t % check_every == 0:
            finished = batch.finished
            if bool(finished.all()):
                break
            if compact and cache is not None:
                cache = run.compact(cache, finished, reorder_cache)
    return run.collect(t)


def _decode_drafted(
    run: _Run,
    step: Any,
    draft: int,
    sampling: Sampling,
    seed: int,
    skip_forced: bool,
    compact: bool,
    reorder_cache: ReorderCache | None,
) -> Decoded:
    """:func:`decode` with ``draft``: each model call checks up to ``draft`` drafted tokens.

    The drafts are made along the grammar without a host synchronisation: a row without a draft, or
    with one the grammar does not allow, is fed PAD (never allowed while a sequence is open, so the
    pick there differs from it and nothing after it is kept). One call's positions are then masked,
    picked and compared at once."""
    import torch

    batch, tokens, slots, logprobs = run.batch, run.tokens, run.slots, run.logprobs
    rows, dev, tok = len(tokens), run.device, run.automaton.tokenizer
    gen = torch.Generator(device=dev).manual_seed(seed)
    drafter = _Drafter(run.automaton, rows, dev)
    drawn: list[Any] = [None]  # position t's uniforms: the t-th draw, as in the plain loop

    def uniforms(t: int, n: int = 1) -> Any:
        while len(drawn) < t + n:
            drawn.append(torch.rand(rows, generator=gen, device=dev))
        return torch.stack(drawn[t : t + n], dim=1)  # [B, n]

    def take(t: int, nxt: Any, classes: Any) -> None:
        """Position ``t`` gets ``nxt``: in the history, the drafter and the automaton."""
        tokens[:, t] = nxt
        drafter.observe(classes, nxt)
        batch.advance(nxt)
        slots[:, t] = batch.slots

    cache: Any = None
    t = 1
    while t < run.width:
        if bool(batch.finished.all()):
            break
        forced = run.forced(t)
        if skip_forced and bool((forced >= 0).all()):
            uniforms(t)  # drawn whether used or not
            logprobs[:, t] = 0.0
            take(t, forced, drafter.classes(batch))
            t += 1
            continue
        # Draft positions t .. t + k - 1 along the grammar, keeping each position's state, mask row,
        # forced token and draft class.
        k = min(draft, run.width - 1 - t)
        drafter.log.clear()  # only this call's writes can be undone
        states, mask_rows, forceds, classes = [], [], [], []
        for j in range(k + 1):
            states.append(batch.snapshot())
            mask_rows.append(batch.row().clone())
            f = forced if j == 0 else run.forced(t + j)
            forceds.append(f)
            c = drafter.classes(batch)
            classes.append(c)
            if j == k:
                break
            take(t + j, drafter.propose(c).where(f < 0, f).clamp_(min=tok.pad), c)
        logits, cache = run.call(step.verify, t + k, cache, k + 1)  # [B, k + 1, V]
        masked = batch.apply_rows(logits, torch.stack(mask_rows, dim=1))  # [B, k + 1, V]
        f = torch.stack(forceds, dim=1)
        picks = choose(masked.flatten(0, 1), sampling, uniforms(t, k + 1).flatten()).view(rows, k + 1)
        picks = picks.where(f < 0, f)
        lp = torch.log_softmax(masked.float(), dim=-1).gather(2, picks.unsqueeze(2)).squeeze(2)
        lp = lp.where(f < 0, 0.0)
        # Kept: the drafts up to the first that some row's pick differs from, then that pick.
        miss = [*(picks[:, :k] != tokens[:, t : t + k]).any(dim=0).tolist(), True]
        kept = miss.index(True)
        if not bool(torch.isfinite(lp[:, : kept + 1]).all()):
            j = int((~torch.isfinite(lp[:, : kept + 1])).any(dim=0).float().argmax())
            batch.restore(states[j])
            _raise_bad(batch, masked[:, j], f[:, j] < 0, t + j)
        drafter.undo(classes[kept:k])  # what the rejected drafts wrote
        batch.restore(states[kept])
        logprobs[:, t : t + kept + 1] = lp[:, : kept + 1]
        take(t + kept, picks[:, kept], classes[kept])
        if kept + 1 < k:  # positions drafted past the first miss: back to PAD
            tokens[:, t + kept + 1 : t + k] = tok.pad
            slots[:, t + kept + 1 : t + k] = tok.pad_slot
        cache = step.rewind(cache, t + kept)
        t += kept + 1
        if compact and cache is not None:
            cache = run.compact(cache, batch.finished, reorder_cache)
    return run.collect(min(t, run.width - 1))


class _Drafter:
    """The drafts of :func:`decode`'s ``draft``: per row and draft class (the class of the token a
    state expects, :attr:`~sslang.automaton.Automaton.draft_class`), the token taken last. Writes
    are logged so that those of rejected drafts can be undone."""

    def __init__(self, automaton: Automaton, rows: int, device: Any):
        import torch

        n = len(automaton.draft_classes)
        cls = np.where(automaton.draft_class < 0, n, automaton.draft_class)  # column n: no class
        self.cls = torch.as_tensor(cls, dtype=torch.long, device=device)
        self.last = torch.full((rows, n + 1), -1, dtype=torch.long, device=device)
        self.log: list[Any] = []  # the values overwritten since the call began, newest last

    def classes(self, batch: BatchState) -> Any:
        """[B, 1] the draft class of each row's next token."""
        return self.cls[batch.state].unsqueeze(1)

    def propose(self, classes: Any) -> Any:
        """[B] each row's draft for its next token (-1: none)."""
        return self.last.gather(1, classes).squeeze(1)

    def observe(self, classes: Any, tokens: Any) -> None:
        """Record the tokens taken in these classes."""
        self.log.append(self.last.gather(1, classes))
        self.last.scatter_(1, classes, tokens.unsqueeze(1))

    def undo(self, classes: list[Any]) -> None:
        """Take back the last ``len(classes)`` observations (made in these classes), newest first."""
        for c in reversed(classes):
            self.last.scatter_(1, c, self.log.pop())


def beam_search(
    step: StepFunction,
    automaton: Automaton,
    batch_size: int,
    beam: int,
    *,
    max_length: int | Sequence[int] | None = None,
    device: Any = None,
    origin: Sequence[float] | Sequence[Sequence[float] | None] | None = None,
    prefix: Prefix | Sequence[Prefix | None] | None = None,
    reorder_cache: ReorderCache | None = None,
    skip_forced: bool = True,
) -> Decoded:
    """The likeliest sequence of each of ``batch_size`` scenes, by beam search with ``beam`` beams.

    The step function sees ``batch_size * beam`` rows (scene ``i``'s beams are rows ``i * beam`` to
    ``i * beam + beam - 1``). A beam's score is the sum of its token log-probabilities under the
    masked model distribution; each step keeps the ``beam`` best (beam, token) extensions of every
    scene, and a finished beam goes on with PAD at no cost, so finished and open beams compete on
    the same score. After each model call the beams are reordered: the automaton rows, the token
    history and the cache, with ``reorder_cache(cache, parents)`` (default: every tensor in the
    cache — nested in tuples, lists or dicts — whose first dimension is the row count is indexed
    by ``parents``, an object's own ``reorder(parents)`` method is called, numbers are kept, and
    any other object is a TypeError rather than a silently stale cache). Other arguments are as in
    :func:`decode`; the result has the best beam of each scene, and ``logprob`` is its score.

    >>> import torch
    >>> from sslang import load_language
    >>> from sslang.automaton import build_automaton
    >>> auto = build_automaton(load_language())
    >>> def step(tokens, slots, cache):
    ...     g = torch.Generator().manual_seed(int(tokens[:, -1].sum()) % 1000)
    ...     return torch.randn(1, auto.vocab_size, generator=g).expand(tokens.shape[0], -1), cache
    >>> out = beam_search(step, auto, 1, 4, max_length=30)
    >>> auto.accepts(out.tokens[0], 30), bool(np.isclose(out.logprob[0], out.token_logprobs[0].sum()))
    (True, True)
    """
    import torch

    if beam < 1:
        raise ValueError(f"beam must be >= 1, got {beam}")
    rows = batch_size * beam
    caps = np.broadcast_to(
        np.asarray(automaton.max_length if max_length is None else max_length), (batch_size,)
    ).repeat(beam)
    origins = _repeat(origin, batch_size, beam, is_one=_is_one_origin)
    prefixes = _repeat(prefix, batch_size, beam, is_one=_is_one_prefix)
    run = _Run(automaton, rows, caps, device, origins, prefixes)
    batch, tokens, slots, logprobs = run.batch, run.tokens, run.slots, run.logprobs
    reorder = _reorder_cache if reorder_cache is None else reorder_cache
    dev, v = run.device, automaton.vocab_size
    scores = torch.zeros(batch_size, beam, dtype=torch.float64, device=dev)
    scores[:, 1:] = float("-inf")  # one live beam at first: no duplicates
    scores = scores.view(-1)
    first = (torch.arange(batch_size, device=dev) * beam).unsqueeze(1)
    cache: Any = None
    t = 1
    for t in range(1, run.width):
        forced = run.forced(t)
        if skip_forced and bool((forced >= 0).all()):
            if bool(batch.finished.all()):
                break
            nxt = forced  # one candidate per beam, at no cost: the order stays
        else:
            masked, cache = run.masked_step(step, t, cache)
            free = forced < 0
            logp = torch.log_softmax(masked.float(), dim=-1)
            if not bool((torch.isfinite(logp.amax(dim=-1)) | ~free).all()):
                _raise_bad(batch, masked, free, t)
            # A forced row (the grammar's only token, or the prefix's) has one candidate, at no cost.
            one = torch.full_like(logp, float("-inf")).scatter_(1, forced.clamp(min=0).unsqueeze(1), 0.0)
            logp = torch.where(free.unsqueeze(1), logp, one)
            cand = (scores.unsqueeze(1) + logp.double()).view(batch_size, beam * v)
            top, idx = cand.topk(beam, dim=1)
            # Fewer live candidates than beams: the rest copy the best one, dead (-inf), never chosen.
            dead = torch.isneginf(top)
            idx = torch.where(dead, idx[:, :1], idx)
            parents = (first + idx // v).view(-1)
            nxt = (idx % v).view(-1)
            tokens[:, :t] = tokens[parents, :t]
            slots[:, :t] = slots[parents, :t]
            logprobs[:, :t] = logprobs[parents, :t]
            logprobs[:, t] = logp[parents, nxt].float()
            scores = top.view(-1)
            batch.reorder(parents)
            if cache is not None:
                cache = reorder(cache, parents)
        tokens[:, t] = nxt
        batch.advance(nxt)
        slots[:, t] = batch.slots
    best = np.arange(batch_size) * beam  # top-k keeps each scene's beams sorted: the first is the best
    return run.collect(t, rows=best)


@dataclass(frozen=True)
class StreamItem:
    """One sequence for :func:`decode_stream`: ``payload`` is what the model needs to start it (passed
    to :meth:`RowModel.admit`: say, the scene's voxels); ``origin`` and ``prefix`` are as in
    :func:`decode`; ``seed`` seeds its sampling, so that a sample depends on it alone, not on the
    batch or on which row the sequence ran in."""

    payload: Any = None
    origin: Sequence[float] | None = None
    prefix: Prefix | None = None
    seed: int = 0


class RowModel(Protocol):
    """A model for :func:`decode_stream` (continuous batching): rows each hold one sequence, at its own
    position; the model keeps each row's history (a KV cache per row)."""

    def admit(self, row: int, payload: Any) -> None:
        """Start a new sequence in ``row`` (forget the old one): the next :meth:`step` gives it START."""

    def keep(self, rows: torch.Tensor) -> None:
        """Only ``rows`` (indices into the current rows) go on, in this order; the others are done."""

    def step(self, tokens: torch.Tensor, slots: torch.Tensor) -> torch.Tensor:
        """The next token of every row ([B] tokens and slots) → [B, V] logits of the one after it."""


def decode_stream(
    model: RowModel,
    automaton: Automaton,
    items: Iterable[StreamItem],
    rows: int,
    *,
    max_length: int | None = None,
    sampling: Sampling = GREEDY,
    device: Any = None,
) -> Iterator[tuple[int, Decoded]]:
    """Decode a stream of sequences, ``rows`` at a time, with continuous batching: the moment a
    sequence ends, the next item starts in its row, so the batch stays full until the items run
    out (then finished rows leave it). Yields ``(k, result)`` for the ``k``-th item as each one
    ends (not in input order), ``result`` a :class:`Decoded` of one sequence.

    Every step runs the model once, on one new token per row, and masks as :func:`decode` does;
    items are drawn from ``items`` only when a row frees up (a generator can load them lazily).
    ``max_length`` caps every sequence (default: the tokenizer's). Greedy results are those of
    :func:`decode` for each sequence alone; a sample depends only on its item's ``seed``.

    >>> import torch
    >>> from sslang import load_language
    >>> from sslang.automaton import build_automaton
    >>> auto = build_automaton(load_language())
    >>> class Scores:                       # a stand-in model: scores from the row's last token
    ...     def admit(self, row, payload): pass
    ...     def keep(self, rows): pass
    ...     def step(self, tokens, slots):
    ...         g = torch.Generator().manual_seed(int(tokens.sum()))
    ...         return torch.randn(len(tokens), auto.vocab_size, generator=g)
    >>> items = [StreamItem(seed=k) for k in range(5)]
    >>> done = dict(decode_stream(Scores(), auto, items, 2, max_length=40, sampling=Sampling(top_p=0.9)))
    >>> sorted(done), all(auto.accepts(d.tokens[0], 40) for d in done.values())
    ([0, 1, 2, 3, 4], True)
    """
    import torch

    if rows < 1:
        raise ValueError(f"rows must be >= 1, got {rows}")
    tok = automaton.tokenizer
    dev = torch.device(device) if device is not None else torch.device("cpu")
    width = int(automaton.max_length if max_length is None else max_length)
    if not 2 <= width <= automaton.max_length:
        raise ValueError(f"max_length must be in [2, {automaton.max_length}] (START and STOP), got {width}")
    source = iter(enumerate(items))
    batch = automaton.start(rows, width, backend="torch", device=dev)
    # One scratch column past the cap: a finished row's (ignored) writes land there.
    tokens = torch.full((rows, width + 1), tok.pad, dtype=torch.long, device=dev)
    slots = torch.full((rows, width + 1), tok.pad_slot, dtype=torch.long, device=dev)
    logprobs = torch.zeros((rows, width + 1), dtype=torch.float32, device=dev)
    pre = torch.full((rows, width + 1), -1, dtype=torch.long, device=dev)
    uniforms = torch.zeros((rows, width + 1), device=dev)
    pos = torch.ones(rows, dtype=torch.long, device=dev)  # where each row writes its next token
    live = torch.zeros(rows, dtype=torch.bool, device=dev)
    index = [-1] * rows
    prefix_length = [1] * rows
    everyone = torch.arange(rows, device=dev)

    def admit(r: int) -> bool:
        got = next(source, None)
        if got is None:
            return False
        k, item = got
        origin = None if item.origin is None else tuple(float(v) for v in item.origin)
        batch.reset([r], max_length=width, origin=origin)
        for x, v in ((tokens, tok.pad), (slots, tok.pad_slot), (logprobs, 0), (pre, -1)):
            x[r] = v
        tokens[r, 0], slots[r, 0] = tok.start, tok.start_slot
        prefix_length[r] = 1
        if item.prefix is not None:
            [p] = automaton.prefix_rows([item.prefix], 1, [origin], [width])
            if p is not None:
                pre[r, : len(p)] = torch.as_tensor(p, device=dev)
                prefix_length[r] = len(p)
        g = torch.Generator(device=dev).manual_seed(int(item.seed))
        uniforms[r, 1:] = torch.rand(width, generator=g, device=dev)  # position t draws the t-th, as decode does
        pos[r], live[r], index[r] = 1, True, k
        model.admit(r, item.payload)
        return True

    started = 0
    while started < rows and admit(started):
        started += 1
    open_rows = torch.arange(started, device=dev)  # the rows the model runs, in its order
    if started < rows:
        model.keep(open_rows)
    buffer: Any = None
    step = 0
    while len(open_rows):
        step += 1
        at = pos.clamp(max=width).unsqueeze(1)
        last = (pos - 1).clamp(min=0).unsqueeze(1)
        part = model.step(tokens.gather(1, last).squeeze(1)[open_rows], slots.gather(1, last).squeeze(1)[open_rows])
        if len(open_rows) == rows:
            logits = part
        else:  # rows that left the batch are forced to PAD anyway
            logits = part.new_zeros((rows, part.shape[1])).index_copy_(0, open_rows, part)
        if buffer is None or buffer.dtype != logits.dtype:
            buffer = torch.empty_like(logits)
        masked = batch.apply(logits, out=buffer)
        forced = batch.forced()
        p = pre.gather(1, at).squeeze(1)
        forced = forced.where(p < 0, p)
        nxt, lp = _pick(batch, masked, forced, (forced < 0) & live, sampling, uniforms.gather(1, at).squeeze(1), step)
        nxt = nxt.where(live, tok.pad)  # rows without a sequence: PAD
        where = pos.clamp(max=width)
        tokens[everyone, where] = nxt
        logprobs[everyone, where] = lp
        batch.advance(nxt)
        slots[everyone, where] = batch.slots
        pos += live.long()
        ended = torch.nonzero(batch.finished & live).squeeze(1).tolist()
        if not ended:
            continue
        # Copies (indexing copies), taken before admit() reuses the rows.
        idx = torch.as_tensor(ended, device=dev)
        host = [x[idx, :width].cpu().numpy() for x in (tokens, slots, logprobs)]
        origins = batch.origins
        gone = []
        for j, r in enumerate(ended):
            n = int(pos[r]) - 1
            out = Decoded([], [], [], [], [], n, n, np.zeros(1), [], [])
            _add_row(out, automaton, host[0][j], host[1][j], host[2][j], origins[r], prefix_length[r])
            live[r] = False
            k = index[r]
            if not admit(r):
                gone.append(r)
            yield k, out
        if gone:
            keep = torch.nonzero(~torch.isin(open_rows, torch.as_tensor(gone, device=dev))).squeeze(1)
            model.keep(keep)
            open_rows = open_rows[keep]


class _Run:
    """The arrays of one decode: the batch state, token / slot / log-probability histories, prefixes."""

    def __init__(
        self,
        automaton: Automaton,
        rows: int,
        max_length: Any,
        device: Any,
        origin: Any,
        prefix: Any,
    ):
        import torch

        self.automaton = automaton
        tok = automaton.tokenizer
        self.device = dev = torch.device(device) if device is not None else torch.device("cpu")
        caps = np.broadcast_to(np.asarray(automaton.max_length if max_length is None else max_length), (rows,))
        self.width = width = int(caps.max(initial=2))
        self.batch: BatchState = automaton.start(rows, caps, backend="torch", device=dev, origin=origin)
        self.tokens = torch.full((rows, width), tok.pad, dtype=torch.long, device=dev)
        self.slots = torch.full((rows, width), tok.pad_slot, dtype=torch.long, device=dev)
        self.logprobs = torch.zeros((rows, width), dtype=torch.float32, device=dev)
        self.tokens[:, 0] = tok.start
        self.slots[:, 0] = tok.start_slot
        self.calls = 0  # model calls
        self.open_rows: Any = None  # the rows the model still runs (decode(compact=True)); None: all
        self._buffer: Any = None  # the masked logits, reused while their shape and dtype hold
        self.pre: Any = None
        self.prefix_lengths = np.ones(rows, dtype=np.int64)
        if prefix is not None:
            # Checked here (DecodeError naming the position), then fed as forced tokens.
            pre = np.full((rows, width), -1, dtype=np.int64)
            for b, toks in enumerate(automaton.prefix_rows(prefix, rows, self.batch.origins, caps)):
                if toks is not None:
                    pre[b, : len(toks)] = toks
                    self.prefix_lengths[b] = len(toks)
            self.pre = torch.from_numpy(pre).to(dev)

    def call(self, fn: Callable[..., Any], t: int, cache: Any, *args: Any) -> tuple[Any, Any]:
        """One model call, ``fn(tokens[:, :t], slots[:, :t], cache, *args)`` (a step, or a step's
        ``verify``) → (logits, cache); rows that left the batch get zero logits."""
        rows = self.open_rows
        if rows is None:
            logits, cache = fn(self.tokens[:, :t], self.slots[:, :t], cache, *args)
        else:  # compacted: the model sees the open rows only; finished ones are forced to PAD anyway
            part, cache = fn(self.tokens[rows, :t], self.slots[rows, :t], cache, *args)
            logits = part.new_zeros((len(self.tokens), *part.shape[1:])).index_copy_(0, rows, part)
        self.calls += 1
        return logits, cache

    def masked_step(self, step: Callable[..., Any], t: int, cache: Any) -> tuple[Any, Any]:
        """One model call on the first ``t`` positions, its logits masked by the grammar; (masked, cache)."""
        import torch

        logits, cache = self.call(step, t, cache)
        b = self._buffer
        if b is None or b.dtype != logits.dtype or b.shape != logits.shape:
            b = self._buffer = torch.empty_like(logits)
        return self.batch.apply(logits, out=b), cache

    def compact(self, cache: Any, finished: Any, reorder: ReorderCache | None) -> Any:
        """Drop the rows that finished since the last call from the model's batch (``decode(compact=True)``)."""
        import torch

        rows = self.open_rows
        if rows is None:
            rows = torch.arange(len(self.tokens), device=self.device)
        keep = torch.nonzero(~finished[rows]).squeeze(1)
        if len(keep) == len(rows):
            return cache
        self.open_rows = rows[keep]
        return _reorder_cache(cache, keep, len(rows)) if reorder is None else reorder(cache, keep)

    def forced(self, t: int) -> Any:
        """The token each row must take at step ``t`` (the prefix's, or the grammar's only one), or -1."""
        forced = self.batch.forced()
        if self.pre is None:
            return forced
        p = self.pre[:, t]
        return forced.where(p < 0, p)

    def collect(self, steps: int, rows: np.ndarray | None = None) -> Decoded:
        tokens, slots, logprobs = (x.cpu().numpy() for x in (self.tokens, self.slots, self.logprobs))
        origins = self.batch.origins
        pick = np.arange(len(tokens)) if rows is None else rows
        out = Decoded([], [], [], [], [], self.calls, steps, np.zeros(len(pick)), [], [])
        for i in pick:
            _add_row(out, self.automaton, tokens[i], slots[i], logprobs[i], origins[i], int(self.prefix_lengths[i]))
        return out


def _add_row(
    out: Decoded,
    automaton: Automaton,
    row: np.ndarray,
    srow: np.ndarray,
    lrow: np.ndarray,
    origin: tuple[float, ...] | None,
    prefix_length: int,
) -> None:
    """Append one decoded row (tokens, slots, log-probabilities from START on) to ``out``."""
    tok = automaton.tokenizer
    stops = np.flatnonzero(row == tok.stop)
    end = int(stops[0]) if stops.size else len(row) - 1
    seq, sl, lp = row[: end + 1], srow[: end + 1], lrow[: end + 1]
    # An entity runs from its PART (slot part_slot; PART's id may also be a value elsewhere) to the next.
    starts = np.flatnonzero(sl == tok.part_slot)
    bounds = np.append(starts, end)
    out.entity_logprobs.append(np.array([lp[a:b].sum() for a, b in itertools.pairwise(bounds)], dtype=np.float64))
    out.tokens.append(seq)
    out.slots.append(sl)
    out.token_logprobs.append(lp)
    out.logprob[len(out.tokens) - 1] = float(lp.astype(np.float64).sum())
    out.prefix_entities.append(int((starts < prefix_length).sum()))
    out.origins.append(origin)
    out.scenes.append(tok.detokenize(seq, origin))


def _pick(
    batch: BatchState, masked: Any, forced: Any, free: Any, sampling: Sampling, uniforms: Any, t: int
) -> tuple[Any, Any]:
    """One step's tokens and log-probabilities: rows with a choice (``free``) draw from ``masked``;
    forced rows take their token (the prefix's, or the only allowed one) at log-probability 0. A free
    row without a legal choice is a DecodeError naming the step."""
    import torch

    chosen = choose(masked, sampling, uniforms)
    lp = torch.log_softmax(masked.float(), dim=-1).gather(1, chosen.unsqueeze(1)).squeeze(1)
    if not bool((torch.isfinite(lp) | ~free).all()):
        _raise_bad(batch, masked, free, t)
    return torch.where(free, chosen, forced), torch.where(free, lp, 0.0)


def _raise_bad(batch: BatchState, masked: Any, free: Any, t: int) -> None:
    """The DecodeError of the first row that had a choice and no legal one (see BatchState.validate)."""
    try:
        batch.validate(masked, rows=free)
    except DecodeError as e:
        raise DecodeError(f"step {t}: {e}") from None
    raise DecodeError(f"step {t}: a row's log-probabilities are not finite")  # pragma: no cover - validate raises


def _reorder_cache(cache: Any, parents: Any, rows: int | None = None) -> Any:
    """Every tensor in ``cache`` (tuples, lists, dicts) whose first dimension is the row count (``rows``,
    default ``len(parents)``), indexed; an object with a ``reorder(parents)`` method is reordered by it;
    numbers and strings are kept."""
    n = len(parents) if rows is None else rows
    if hasattr(cache, "index_select") and getattr(cache, "ndim", 0) >= 1:
        return cache.index_select(0, parents.to(cache.device)) if cache.shape[0] == n else cache
    if isinstance(cache, tuple | list):
        return type(cache)(_reorder_cache(c, parents, n) for c in cache)
    if isinstance(cache, dict):
        return {k: _reorder_cache(c, parents, n) for k, c in cache.items()}
    if callable(getattr(cache, "reorder", None)):
        out = cache.reorder(parents)
        return cache if out is None else out
    if cache is None or isinstance(cache, int | float | str | bytes | bool) or hasattr(cache, "ndim"):
        return cache
    raise TypeError(
        f"beam search cannot reorder a cache of type {type(cache).__name__}: give it a reorder(parents) "
        "method, or pass reorder_cache=(cache, parents) -> cache"
    )


def _is_one_origin(x: Any) -> bool:
    return len(x) == 3 and all(isinstance(v, int | float | np.number) for v in x)


def _is_one_prefix(x: Any) -> bool:
    if isinstance(x, Scene | TokenSequence):
        return True
    if hasattr(x, "ndim"):
        return x.ndim == 1
    return bool(len(x)) and isinstance(x[0], int | np.integer)


def _repeat(x: Any, n: int, k: int, *, is_one: Callable[[Any], bool]) -> Any:
    """A per-scene argument (one for all, or one per scene) as one per beam row."""
    if x is None or is_one(x):
        return x
    if hasattr(x, "ndim") and x.ndim == 2:
        x = list(x)
    rows = list(x)
    if len(rows) != n:
        raise ValueError(f"one for every scene, or one per scene ({n}); got {len(rows)}")
    return [r for r in rows for _ in range(k)]
