"""Grammar-constrained Hugging Face ``generate``: the automaton's mask as a ``LogitsProcessor``.

Nothing here imports transformers: :class:`SceneLogitsProcessor` is a plain callable with the
``LogitsProcessor`` signature ``(input_ids, scores) -> scores``, so it goes in a
``LogitsProcessorList`` (or any loop that calls it that way) and works with torch tensors alone.

Each call it reads the rows of ``input_ids`` (token ids from START, after ``prompt_length`` prompt
tokens), advances its :class:`~sslang.automaton.BatchState` by the tokens it has not seen, and
masks ``scores``. Rows may be reordered between calls, as beam search does: a row whose prefix it
has seen follows that row's state, any other row is replayed from its tokens. A token the grammar
does not allow, or a row whose scores leave no legal choice, is a
:class:`~sslang.automaton.DecodeError` naming the row.

The slots (the decoder's "type" input) are the automaton's: ``processor.slots(input_ids)`` gives
them for every position, including the newest token, so call it where the model builds its inputs
(``prepare_inputs_for_generation``, or the forward of a wrapper) and feed them with the ids.

>>> import torch
>>> from sslang import load_language
>>> from sslang.automaton import build_automaton
>>> auto = build_automaton(load_language())
>>> proc = SceneLogitsProcessor(auto, max_length=30)
>>> ids = torch.tensor([[1], [1]])                       # START, two rows
>>> for _ in range(29):                                  # what generate does, greedy
...     scores = proc(ids, torch.randn(2, auto.vocab_size))
...     ids = torch.cat([ids, scores.argmax(-1, keepdim=True)], dim=1)
>>> [auto.accepts(row, 30) for row in ids.tolist()], proc.slots(ids).shape
([True, True], torch.Size([2, 30]))
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

from .automaton import Automaton, BatchState, DecodeError
from .decoding import Sampling, filter_logits

if TYPE_CHECKING:
    import torch

__all__ = ["SceneLogitsProcessor"]


class SceneLogitsProcessor:
    """A Hugging Face ``LogitsProcessor`` that keeps every row inside the scene language.

    ``max_length`` caps each sequence from START (STOP included; default the tokenizer's): give
    ``generate`` ``max_new_tokens`` of at most the cap minus the tokens already in ``input_ids``.
    ``origin`` (one (x, y, z), or one per input scene; rows are the scenes expanded by the beams or
    return sequences, in order) is what the scenes will be detokenized with. ``prompt_length`` is
    the number of prompt tokens before START in every row (0 for an encoder-decoder, whose decoder
    ids start with START: set ``decoder_start_token_id`` to START). ``sampling`` applies temperature,
    top-k and top-p after the mask (leave generate's own warpers off: they may run before a custom
    processor, and a nucleus taken before the mask can hold no legal token).

    Set ``eos_token_id`` to STOP and ``pad_token_id`` to PAD: after STOP a row only allows PAD, and
    whatever generate appends to a finished row is read as PAD. A prefix (say, the known walls) is
    passed as the decoder's input ids (START and its tokens); the processor checks it on the first
    call.
    """

    def __init__(
        self,
        automaton: Automaton,
        *,
        max_length: int | None = None,
        origin: Sequence[float] | Sequence[Sequence[float] | None] | None = None,
        prompt_length: int = 0,
        sampling: Sampling | None = None,
    ):
        self.automaton = automaton
        self.max_length = automaton.max_length if max_length is None else int(max_length)
        self.origin = origin
        self.prompt_length = int(prompt_length)
        self.sampling = sampling
        self._batch: BatchState | None = None
        self._ids: Any = None  # the rows seen so far, from START
        self._slots: Any = None  # their slots [R, cap]
        self._weights: Any = None

    # -- the LogitsProcessor protocol ---------------------------------------------------
    def __call__(self, input_ids: torch.LongTensor, scores: torch.FloatTensor) -> torch.FloatTensor:
        """``scores`` [R, V] masked for the rows of ``input_ids`` [R, T] (a new tensor)."""
        batch = self._sync(input_ids)
        out = batch.apply(scores, out=scores.new_empty(scores.shape))
        batch.validate(out, rows=~batch.finished)
        return filter_logits(out, self.sampling).to(scores.dtype) if self.sampling is not None else out

    def slots(self, input_ids: torch.LongTensor) -> torch.LongTensor:
        """The slot of every token of ``input_ids`` [R, T] (prompt positions: the PAD slot), [R, T]."""
        import torch

        self._sync(input_ids)
        r, t = input_ids.shape
        out = torch.full((r, t), self.automaton.tokenizer.pad_slot, dtype=torch.long, device=input_ids.device)
        out[:, self.prompt_length :] = self._slots[:, : t - self.prompt_length]
        return out

    @property
    def batch(self) -> BatchState | None:
        """The automaton state of the rows seen last (None before the first call)."""
        return self._batch

    # -- keeping up with generate --------------------------------------------------------
    def _sync(self, input_ids: Any) -> BatchState:
        import torch

        body = input_ids[:, self.prompt_length :]
        r, t = body.shape
        if t > self.max_length:
            raise DecodeError(
                f"the rows have {t} tokens from START; the cap is {self.max_length} (lower generate's max_new_tokens)"
            )
        batch = self._batch
        if batch is None or len(batch) != r or self._ids is None or t < self._ids.shape[1]:
            batch = self._start(body)
            seen = 1
        else:
            seen = self._ids.shape[1]
            prev = body[:, :seen]
            if not torch.equal(prev, self._ids):
                self._follow(prev)
        tok = self.automaton.tokenizer
        for j in range(seen, t):
            col = body[:, j].where(~batch.finished, tok.pad)  # a finished row reads PAD
            before = batch.state.clone()
            batch.advance(col)
            if bool(batch.rejected.any()):
                b = int(batch.rejected.nonzero()[0, 0])
                why = self.automaton.explain(int(before[b]), int(col[b]))
                raise DecodeError(f"row {b}, position {j + self.prompt_length}: {why}")
            self._slots[:, j] = batch.slots
        self._ids = body.clone()
        return batch

    def _start(self, body: Any) -> BatchState:
        import torch

        a, tok = self.automaton, self.automaton.tokenizer
        r = body.shape[0]
        if body.shape[1] == 0 or not bool((body[:, 0] == tok.start).all()):
            raise DecodeError(
                f"every row starts with START ({tok.start}) after {self.prompt_length} prompt tokens "
                "(set decoder_start_token_id, or prompt_length)"
            )
        batch = self._batch = a.start(r, self.max_length, backend="torch", device=body.device, origin=self._origins(r))
        self._slots = torch.full((r, self.max_length), tok.pad_slot, dtype=torch.long, device=body.device)
        self._slots[:, 0] = tok.start_slot
        self._ids = body[:, :1].clone()
        return batch

    def _origins(self, r: int) -> Any:
        o = self.origin
        if o is None or (len(o) == 3 and all(isinstance(v, int | float | np.number) for v in o)):
            return o
        rows = list(o)
        if r % len(rows):
            raise DecodeError(f"{len(rows)} origins for {r} rows: give one, or one per input scene")
        k = r // len(rows)
        return [rows[i // k] for i in range(r)]

    def _follow(self, prev: Any) -> None:
        """Rows reordered (beam search): each follows the old row with the same tokens, or is replayed."""
        import torch

        batch, old = self._batch, self._ids
        assert batch is not None
        s = old.shape[1]
        if self._weights is None or len(self._weights) < s:
            g = torch.Generator().manual_seed(0)
            self._weights = torch.randint(1, 2**62, (self.max_length,), generator=g)
        w = self._weights[:s].to(prev.device)
        where = {int(h): i for i, h in enumerate((old * w).sum(dim=1).tolist())}
        parents = [where.get(int(h), -1) for h in (prev * w).sum(dim=1).tolist()]
        idx = torch.tensor([max(p, 0) for p in parents], device=prev.device)
        same = (old.index_select(0, idx) == prev).all(dim=1).tolist()
        lost = [b for b, (p, ok) in enumerate(zip(parents, same, strict=True)) if p < 0 or not ok]
        batch.reorder(idx)
        self._slots = self._slots.index_select(0, idx)
        if lost:
            a = self.automaton
            rows = [prev[b].tolist() for b in lost]
            batch.reset(lost, prefix=rows, origin=[batch.origins[b] for b in lost])
            for b, row in zip(lost, rows, strict=True):
                self._slots[b, :s] = torch.as_tensor(a.slot[a.trace(row, self.max_length)], device=prev.device)
