"""The decoding automaton of a tokenizer profile: tables, batched state, explanations.

At the token level the language is regular: a sequence is
``START (PART CMD v1 … vk)* STOP`` with every value token inside its field's
range. This module derives, from a tokenizer's structure (its fields, command
tokens and slots, never by hand), a deterministic automaton whose state after
each token says exactly which slot that token filled, and tables that make one
decoding step a couple of gathers:

``next_state[S, V]``
    the state after a token (``REJECT`` where the token is not allowed);
``allowed[S, ⌈V/8⌉]``
    the tokens the grammar allows in each state, as a little-endian bitmask;
``dist[S]``
    the fewest tokens (STOP included) that finish a scene from each state;
``slot[S]``
    the tokenizer's slot id of the token that led to each state.

A state is (what the next token fills, the last command emitted, which
referenced commands have at least one entity). The last command is the rank
register that keeps commands in the tokenizer's emission order (native:
``language.order``; ase: walls, doors, windows, bboxes, extensions), so that
``tokenize(detokenize(t)) == t`` in the native profile; the "has one" flags say
whether a command whose reference may not be empty (a door's ``wall0_id``) can
start. Both are folded into the state id, so they cost nothing per step. Many
states share a slot (all ase commands share the COMMAND slot; each native
command token has its own), and ``slot[state]`` maps each state to exactly one
slot: the slot input the decoder is fed is the automaton state, mapped.

Two things are kept per sequence beside the state: the remaining length budget
(a command may start only if it can finish, with STOP, within the cap), and in
the native profile the number of entities of each referenced command emitted so
far (a reference is an ordinal < that count, or NONE where declared). The mask
row of a sequence is ``row_index[state, remaining] + counts[ref_column[state]]``:
budget-dependent rows differ only where a command or PART may start, and a
reference state picks the window row of its count.

>>> from sslang import load_language
>>> lang = load_language()
>>> auto = build_automaton(lang, "native")
>>> batch = auto.start(2, max_length=[11, 12], backend="numpy")  # a wall needs 12 with START, STOP
>>> batch.mask()[:, [auto.tokenizer.part, auto.tokenizer.stop]].tolist()
[[False, True], [True, True]]
>>> auto.explain(auto.trace([1, 2, 5])[-1], 2)
'parameter a_x of make_wall expects a coord_x in [-50, 50] m (tokens [9, 2010)); got PART (2)'
"""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from .errors import TokenizeError
from .tokenizer import Field, Tokenizer
from .values import Ref

if TYPE_CHECKING:
    from .language import Language

__all__ = ["Automaton", "BatchState", "Cursor", "StateInfo", "build_automaton"]

# State kinds.
INIT, START, PART, COMMAND, FIELD, STOP, PAD, REJECT = (
    "init",
    "start",
    "part",
    "command",
    "field",
    "stop",
    "pad",
    "reject",
)


@dataclass(frozen=True)
class StateInfo:
    """What a state means: its kind, the last command (rank register), the field index, the flags.

    ``expects`` is the field the *next* token fills (None between entities and after PART).
    """

    kind: str
    command: str = ""
    index: int = -1
    flags: int = 0
    expects: Field | None = None


def build_automaton(
    language: Language, profile: str = "native", *, ordered: bool = True, **options: object
) -> Automaton:
    """The automaton of ``language.tokenizer(profile, **options)``, cached by the language hash.

    ``ordered`` (default True) keeps commands in the tokenizer's emission order; with False any
    command may follow any other (sequences then still parse, but need not be canonical).

    >>> from sslang import load_language
    >>> a = build_automaton(load_language(), "ase")
    >>> a is build_automaton(load_language(), "ase"), a.vocab_size, a.tokenizer.profile
    (True, 646, 'ase')
    """
    key = (language.hash, profile, ordered, tuple(sorted((k, repr(v)) for k, v in options.items())))
    found = _CACHE.get(key)
    if found is None:
        found = _CACHE[key] = Automaton(language.tokenizer(profile, **options), ordered=ordered)
    return found


_CACHE: dict[tuple, Automaton] = {}


class Automaton:
    """Tables of the decoding automaton of one tokenizer (see the module docstring).

    Prefer :func:`build_automaton` (cached). Attributes are read-only numpy arrays.

    >>> from sslang import load_language
    >>> auto = Automaton(load_language().tokenizer("native"))
    >>> states = auto.trace([1, 3])          # START STOP: the empty scene
    >>> auto.slot[states].tolist(), auto.info(states[-1]).kind
    ([1, 3], 'stop')
    """

    def __init__(self, tokenizer: Tokenizer, *, ordered: bool = True):
        tok = self.tokenizer = tokenizer
        self.language = tokenizer.language
        self.ordered = ordered
        self.vocab_size = tok.vocab_size
        self.max_length = tok.max_length
        self._names = _token_names(tok)
        cmds = tok.commands
        rank = {c: i for i, c in enumerate(cmds)}
        spans = _SpanFinder(tok)
        self.spans = {c: tuple(spans(f) for f in tok.fields[c]) for c in cmds}
        # Commands whose reference may not be empty need an entity of the target first (flags), and
        # tokenized references need the count of their target (registers, one column per target).
        self.required = {
            c: frozenset(
                p.type.command
                for p in self.language.commands[c].params
                if isinstance(p.type, Ref) and p.type.none is None
            )  # type: ignore[attr-defined]
            for c in cmds
        }
        flagged = [c for c in cmds if any(c in r for r in self.required.values())]
        self._flag_bit = {c: 1 << i for i, c in enumerate(flagged)}
        self.counted = tuple(dict.fromkeys(f.target for c in cmds for f in tok.fields[c] if f.kind == "ref"))
        self._column = {c: i for i, c in enumerate(self.counted)}
        self._build(cmds, rank)

    # -- construction ---------------------------------------------------------
    def _build(self, cmds: tuple[str, ...], rank: dict[str, int]) -> None:
        tok = self.tokenizer
        # A state key is (kind, command, field index, flags): plain tuples keep the build fast.
        keys: list[tuple[str, str, int, int]] = []
        ids: dict[tuple[str, str, int, int], int] = {}
        edges: list[list[tuple[int, int, int]]] = []  # per state: (lo, hi, next state) token spans
        queue: deque[int] = deque()

        def sid(key: tuple[str, str, int, int]) -> int:
            found = ids.get(key)
            if found is None:
                found = ids[key] = len(keys)
                keys.append(key)
                edges.append([])
                queue.append(found)
            return found

        for fixed in (INIT, START, STOP, PAD, REJECT):
            sid((fixed, "", -1, 0))
        part, stop, pad = tok.part, tok.stop, tok.pad
        stop_id = ids[(STOP, "", -1, 0)]
        while queue:
            s = queue.popleft()
            kind, c, k, flags = keys[s]
            out = edges[s]
            if kind == INIT:
                out.append((tok.start, tok.start + 1, ids[(START, "", -1, 0)]))
            elif kind == START:
                out += [(part, part + 1, sid((PART, "", -1, 0))), (stop, stop + 1, stop_id)]
            elif kind in (STOP, PAD, REJECT):
                out.append((pad, pad + 1, sid((REJECT if kind == REJECT else PAD, "", -1, 0))))
            elif kind == PART:
                have = {x for x, b in self._flag_bit.items() if flags & b}
                for d in cmds:
                    if self.ordered and c and rank[d] < rank[c]:
                        continue
                    if not self.required[d] <= have or any(a >= b for a, b in self.spans[d]):
                        continue  # a reference could name nothing, or a field has no decodable value
                    t = tok.command_token[d]
                    out.append((t, t + 1, sid((COMMAND, d, -1, flags | self._flag_bit.get(d, 0)))))
            else:  # COMMAND or FIELD: the next token fills field k + 1, or the entity is complete
                fields = tok.fields[c]
                if k + 1 >= len(fields):
                    out += [(part, part + 1, sid((PART, c, -1, flags))), (stop, stop + 1, stop_id)]
                else:
                    f = fields[k + 1]
                    nxt = sid((FIELD, c, k + 1, flags))
                    lo, hi = self.spans[c][k + 1]
                    out.append((lo, hi, nxt))
                    if f.none_token is not None:
                        out.append((f.none_token, f.none_token + 1, nxt))

        def info(key: tuple[str, str, int, int]) -> StateInfo:
            kind, c, k, flags = key
            fields = tok.fields.get(c, ())
            expects = fields[k + 1] if kind in (COMMAND, FIELD) and k + 1 < len(fields) else None
            return StateInfo(kind, c, k, flags, expects)

        self.states: tuple[StateInfo, ...] = tuple(info(key) for key in keys)
        n = self.n_states = len(keys)
        self.init, self.start_state, self.stop_state, self.pad_state, self.reject = range(5)

        nxt_tab = np.full((n, self.vocab_size), self.reject, dtype=np.int32)
        for s, es in enumerate(edges):
            for lo, hi, t in es:
                nxt_tab[s, lo:hi] = t
        self.next_state = _readonly(nxt_tab)
        static = nxt_tab != self.reject
        self.allowed = _readonly(np.packbits(static, axis=1, bitorder="little"))

        big = 1 << 30
        dist = np.full(n, big, dtype=np.int64)
        dist[[self.stop_state, self.pad_state]] = 0
        pred: list[set[int]] = [set() for _ in range(n)]
        for s, es in enumerate(edges):
            if s not in (self.stop_state, self.pad_state, self.reject):
                for _, _, t in es:
                    pred[t].add(s)
        # Every edge into a sequence state costs one token: a breadth-first search backwards from STOP.
        frontier = deque([self.stop_state])
        while frontier:
            t = frontier.popleft()
            for s in pred[t]:
                if dist[s] > dist[t] + 1:
                    dist[s] = dist[t] + 1
                    frontier.append(s)
        self.dist = _readonly(dist.astype(np.int32))
        self.slot = _readonly(np.array([self._slot_of(i) for i in self.states], dtype=np.int32))
        done = np.zeros(n, dtype=bool)
        done[[self.stop_state, self.pad_state, self.reject]] = True
        self.done = _readonly(done)
        self._build_rows(edges, dist)

    def _slot_of(self, info: StateInfo) -> int:
        tok = self.tokenizer
        if info.kind == FIELD:
            return tok.fields[info.command][info.index].slot
        if info.kind == COMMAND:
            return tok.command_slot[info.command]
        return {START: tok.start_slot, PART: tok.part_slot, STOP: tok.stop_slot}.get(info.kind, tok.pad_slot)

    def _build_rows(self, edges: list, dist: np.ndarray) -> None:
        """Mask rows, deduplicated: static rows per (state, budget class), then reference windows."""
        tok = self.tokenizer
        n, v, cap = self.n_states, self.vocab_size, self.max_length
        keys: dict[tuple, int] = {(): 0}  # row 0: nothing allowed (unreachable budgets)
        ref_column = np.full(n, len(self.counted), dtype=np.int32)  # the last column is always 0
        windows: list[tuple[int, int, int | None, int, int]] = []  # (first, size, none, base, kmax)
        window_base: dict[tuple, int] = {}
        pending_windows: list[tuple[int, tuple, int]] = []
        # Rows change with the budget only below the largest threshold; columns past it repeat.
        steps: list[tuple[int, int, int]] = []  # (state, threshold, row)
        for s, es in enumerate(edges):
            info = self.states[s]
            f = info.expects
            if f is not None and f.kind == "ref":
                key = (f.first_token, f.size, f.none_token, f.target)
                pending_windows.append((s, key, -1 if f.target == info.command else 0))
                ref_column[s] = self._column[f.target]
                continue
            # A token is allowed when the scene can still finish after it: 1 + dist(next) <= remaining.
            by_threshold: dict[int, list[tuple[int, int]]] = {}
            for lo, hi, t in es:
                # PAD after STOP (and in REJECT, so a rejected sequence still has a token) costs nothing.
                thr = 0 if t == self.pad_state or t == self.reject else 1 + int(dist[t])
                if thr <= cap:
                    by_threshold.setdefault(thr, []).append((lo, hi))
            spans: list[tuple[int, int]] = []
            for thr in sorted(by_threshold):
                spans = sorted(spans + by_threshold[thr])
                steps.append((s, thr, keys.setdefault(tuple(spans), len(keys))))
        width = 1 + max((thr for _, thr, _ in steps), default=0)
        small = np.zeros((n, width), dtype=np.int32)
        for s, thr, row in steps:
            small[s, thr:] = row
        base = len(keys)
        for _, key, _ in pending_windows:
            if key not in window_base:
                first, size, none, target = key
                kmax = (cap - 2) // tok.entity_length(target) + 1
                window_base[key] = base
                windows.append((first, size, none, base, kmax))
                base += kmax + 1
        for s, key, offset in pending_windows:
            small[s, :] = window_base[key] + offset
        row_index = small[:, np.minimum(np.arange(cap + 1), width - 1)]
        rows = np.zeros((base, v), dtype=bool)
        for key, row in keys.items():
            for lo, hi in key:
                rows[row, lo:hi] = True
        for first, size, none, b, kmax in windows:
            # Row b + k allows the first k ordinals: a lower-triangular block.
            rows[b : b + kmax + 1, first : first + size] = np.tri(kmax + 1, size, -1, dtype=bool)
            if none is not None:
                rows[b : b + kmax + 1, none] = True
        self.row_index = _readonly(row_index)
        self.rows = _readonly(rows)
        self.ref_column = _readonly(ref_column)
        count_step = np.zeros((n, len(self.counted) + 1), dtype=np.int32)
        for s, info in enumerate(self.states):
            if info.kind == COMMAND and info.command in self._column:
                count_step[s, self._column[info.command]] = 1
        self.count_step = _readonly(count_step)
        # The only allowed token of each row, or -1 (counted from the spans: cheaper than summing rows).
        forced = np.full(base, -1, dtype=np.int32)
        for key, row in keys.items():
            if len(key) == 1 and key[0][1] - key[0][0] == 1:
                forced[row] = key[0][0]
        for first, size, none, b, _kmax in windows:
            if none is not None:
                forced[b] = none
            elif size >= 1:
                forced[b + 1] = first
        self.forced = _readonly(forced)
        self._tables: dict[tuple, _Tables] = {}
        self._lists: tuple | None = None
        self._fused_tables: _Fused | None = None

    def _scalar_tables(self) -> tuple:
        """Cursor's tables as Python lists and bytes (built on first use, off the build time):
        next state per state and token, allowed bytes per mask row, budget rows per state, the
        reference column per state and the counter each state increments (-1: none)."""
        if self._lists is None:
            inc = np.where(self.count_step.any(axis=1), self.count_step.argmax(axis=1), -1)
            ok = self.rows.view(np.uint8)
            self._lists = (
                self.next_state.tolist(),
                [ok[r].tobytes() for r in range(len(ok))],
                self.row_index.tolist(),
                self.ref_column.tolist(),
                inc.tolist(),
            )
        return self._lists

    def _fused(self) -> _Fused:
        if self._fused_tables is None:
            self._fused_tables = _Fused(self)
        return self._fused_tables

    # -- introspection ----------------------------------------------------------
    def info(self, state: int) -> StateInfo:
        """What a state means."""
        return self.states[int(state)]

    def allowed_tokens(self, state: int) -> np.ndarray:
        """Token ids the grammar allows in ``state`` (no budget, no reference window), from the bitmask."""
        bits = np.unpackbits(self.allowed[int(state)], bitorder="little")[: self.vocab_size]
        return np.flatnonzero(bits)

    def row(self, state: int, remaining: int, counts: Sequence[int] | None = None) -> int:
        """The mask row of one sequence (``counts`` per :attr:`counted` command; zeros when None)."""
        col = int(self.ref_column[state])
        c = 0 if counts is None or col >= len(self.counted) else int(counts[col])
        return int(self.row_index[state, min(max(remaining, 0), self.max_length)]) + c

    def trace(self, tokens: Sequence[int] | np.ndarray, max_length: int | None = None) -> np.ndarray:
        """States after each token, checking budget and references; TokenizeError naming the position.

        PAD after STOP is accepted. ``slot[trace(t)]`` is the slot sequence the tokenizer emits.

        >>> from sslang import load_language
        >>> auto = build_automaton(load_language())
        >>> auto.trace([1, 2, 6])
        Traceback (most recent call last):
        ...
        sslang.errors.TokenizeError: position 2: after PART: make_door needs a make_wall before it (wall0_id names one)
        """
        cur = self.cursor(max_length, at_start=False)
        out = np.empty(len(tokens), dtype=np.int32)
        for i, t in enumerate(tokens):
            t = int(t)
            if not cur.allows(t):
                raise TokenizeError(f"position {i}: {cur.explain(t)}")
            out[i] = cur.advance(t)
        return out

    def cursor(self, max_length: int | None = None, *, at_start: bool = True) -> Cursor:
        """One sequence's state as plain Python scalars: the fastest path at batch size 1.

        Starts just after START (``at_start``) or before it.

        >>> from sslang import load_language
        >>> cur = build_automaton(load_language()).cursor(max_length=100)
        >>> cur.allows(2), cur.allows(5), cur.advance(2), cur.allows(5)
        (True, False, 5, True)
        """
        return Cursor(self, self.max_length if max_length is None else int(max_length), at_start)

    def accepts(self, tokens: Sequence[int] | np.ndarray, max_length: int | None = None) -> bool:
        """Whether ``tokens`` is a complete sequence (ends with STOP, PAD after) within the cap."""
        try:
            states = self.trace(tokens, max_length)
        except TokenizeError:
            return False
        return len(states) > 0 and bool(self.done[states[-1]])

    def explain(self, state: int, token: int, remaining: int | None = None, counts: Sequence[int] | None = None) -> str:
        """Why ``token`` is (or is not) allowed in ``state``, in words (off the hot path).

        >>> from sslang import load_language
        >>> auto = build_automaton(load_language())
        >>> s = auto.trace([1, 2, 5, 9, 9, 9, 9, 9, 9])[-1]
        >>> auto.explain(s, 2)
        'parameter height of make_wall expects a length in [0, 25.6] m (tokens [9, 1290)); got PART (2)'
        """
        info = self.info(state)
        tok = self.tokenizer
        got = self._name(token)
        if not 0 <= token < self.vocab_size:
            return f"token {token} is outside the vocabulary [0, {self.vocab_size})"
        allowed = bool(self.next_state[state, token] != self.reject)
        if info.kind == INIT:
            return "a sequence starts with START" + ("" if token == tok.start else f" ({tok.start}); got {got}")
        if info.kind in (STOP, PAD, REJECT):
            return f"after STOP only PAD ({tok.pad}) may follow; got {got}"
        if info.expects is not None:
            f = info.expects
            lo, hi = self.spans[f.command][tok.fields[f.command].index(f)]
            what = f.param.type.describe() if f.param is not None else f.kind
            none = f" or NONE ({f.none_token})" if f.none_token is not None else ""
            expect = f"parameter {f.key} of {f.command} expects {what} (tokens [{lo}, {hi}){none})"
            if not allowed:
                return f"{expect}; got {got}"
            if f.kind == "ref" and token != f.none_token:
                col = self._column[f.target]
                have = None if counts is None else int(counts[col]) - (f.target == f.command)
                ordinal = token - f.first_token
                if have is not None and ordinal >= have:
                    return f"{f.command}.{f.key} names {f.target} #{ordinal}, but only {have} came before"
            return f"{expect}; {got} is allowed"
        budget = "" if remaining is None else f"; {remaining} tokens remain"
        after = f" (after {info.command})" if info.command else ""
        if info.kind == PART:
            if token in tok.command_token.values():
                d = next(c for c, t in tok.command_token.items() if t == token)
                why = self._why_not_command(info, d)
                if why:
                    return f"after PART: {why}"
                need = 1 + int(self.dist[self.next_state[state, token]])
                if remaining is not None and need > remaining:
                    return f"after PART: {d} needs {need} tokens with STOP{budget}"
                return f"after PART: {d} is allowed"
            names = ", ".join(f"{c} ({t})" for c, t in tok.command_token.items())
            return f"after PART{after} a command token is expected ({names}); got {got}"
        # Between entities (after START or a complete entity).
        if token in (tok.part, tok.stop) and remaining is not None and not self.rows[self.row(state, remaining), token]:
            if token == tok.stop:
                return f"STOP needs one token{budget}"
            return f"no entity fits the length budget: STOP must come now{budget}"
        if allowed:
            return f"between entities{after}: {got} is allowed"
        return f"between entities{after} PART ({tok.part}) or STOP ({tok.stop}) is expected; got {got}"

    def _why_not_command(self, info: StateInfo, d: str) -> str:
        tok = self.tokenizer
        order = list(tok.commands)
        if self.ordered and info.command and order.index(d) < order.index(info.command):
            return (
                f"{d} cannot follow {info.command}: the {tok.profile} profile emits commands in the order "
                + ", ".join(order)
            )
        have = {c for c, b in self._flag_bit.items() if info.flags & b}
        for target in sorted(self.required[d] - have):
            keys = [
                p.key
                for p in self.language.commands[d].params
                if isinstance(p.type, Ref) and p.type.command == target and p.type.none is None
            ]  # type: ignore[attr-defined]
            return f"{d} needs a {target} before it ({', '.join(keys)} names one)"
        return ""

    def _name(self, token: int) -> str:
        if 0 <= token < len(self._names) and self._names[token]:
            return f"{self._names[token]} ({token})"
        return f"token {token}"

    def describe(self, state: int) -> str:
        """A state in words: ``make_wall.height`` (the slot just filled) and what comes next."""
        info = self.info(state)
        name = self.tokenizer.slot_names[self.slot[state]] if info.kind not in (INIT, REJECT) else info.kind.upper()
        nxt = f", next {info.expects.command}.{info.expects.key}" if info.expects is not None else ""
        return f"state {state}: {name}{nxt}"

    # -- batched state ------------------------------------------------------------
    def tables(self, backend: str = "numpy", device: object = None, dtype: object = None) -> _Tables:
        """The runtime tables on one backend ("numpy" or "torch") and device, built once each."""
        key = (backend, str(device), str(dtype))
        found = self._tables.get(key)
        if found is None:
            found = self._tables[key] = _Tables.make(self, backend, device, dtype)
        return found

    def start(
        self,
        batch_size: int,
        max_length: int | Sequence[int] | None = None,
        *,
        backend: str = "torch",
        device: object = None,
    ) -> BatchState:
        """A batch of sequences just after START, each with a cap (total tokens including START and STOP).

        ``backend`` is "torch" (tables on ``device``) or "numpy".

        >>> from sslang import load_language
        >>> auto = build_automaton(load_language())
        >>> b = auto.start(3, max_length=[2, 100, 2048], backend="numpy")
        >>> b.mask()[:, auto.tokenizer.part].tolist(), b.slots.tolist()
        ([False, True, True], [1, 1, 1])
        """
        caps = np.broadcast_to(np.asarray(self.max_length if max_length is None else max_length), (batch_size,))
        if caps.min(initial=2) < 2 or caps.max(initial=2) > self.max_length:
            raise ValueError(
                f"max_length must be in [2, {self.max_length}] (START and STOP), got {caps.min()}..{caps.max()}"
            )
        t = self.tables(backend, device)
        state = np.full(batch_size, self.start_state, dtype=np.int64)
        remaining = caps.astype(np.int64) - 1
        counts = np.zeros((batch_size, len(self.counted) + 1), dtype=np.int64) if self.counted else None
        return BatchState(t, state, remaining, counts)


def _readonly(a: np.ndarray) -> np.ndarray:
    a.flags.writeable = False
    return a


def _token_names(tok: Tokenizer) -> list[str]:
    names = [""] * tok.vocab_size
    for i, n in ((tok.pad, "PAD"), (tok.start, "START"), (tok.part, "PART"), (tok.stop, "STOP")):
        names[i] = n
    if tok.profile == "native":
        names[tok.NONE] = "NONE"  # type: ignore[attr-defined]
        for c, t in tok.command_token.items():
            names[t] = c
    return names


class _SpanFinder:
    """The value tokens of a field that decode to a value its declaration accepts, as [lo, hi).

    The tokenizer's own decoder (``decode_value``) and the declaration's range are the judge: a
    field's span can be wider than what its declaration accepts when a profile's ranges are
    configured wider than the declared ones. Decoding is monotone, so the valid set is an interval
    found by bisection; spans are memoized per value type.
    """

    def __init__(self, tok: Tokenizer):
        self.tok = tok
        self.memo: dict[tuple, tuple[int, int]] = {}

    def __call__(self, f: Field) -> tuple[int, int]:
        if f.kind == "ref":
            return (f.first_token, f.first_token + f.size)
        key = (f.param.type if f.param is not None else None, f.kind, f.first_token, f.size)
        if key not in self.memo:
            self.memo[key] = self._find(f)
        return self.memo[key]

    def ok(self, f: Field, b: int) -> bool:
        t = f.param.type  # type: ignore[union-attr]
        try:
            v = self.tok.decode_value(f, f.first_token + b)
        except (TokenizeError, IndexError, ValueError):
            return False
        return t.check(v) == ""

    def _find(self, f: Field) -> tuple[int, int]:
        n = f.size
        first, last = self.ok(f, 0), self.ok(f, n - 1)
        if first and last:
            return (f.first_token, f.first_token + n)
        inside = 0 if first else n - 1 if last else next((b for b in (n // 2, n // 4, 3 * n // 4) if self.ok(f, b)), -1)
        if inside < 0:
            return (f.first_token, f.first_token)
        a, b = 0, inside  # smallest valid in [a, b]
        while a < b:
            m = (a + b) // 2
            a, b = (a, m) if self.ok(f, m) else (m + 1, b)
        lo_b = a
        a, b = inside, n - 1  # largest valid in [a, b]
        while a < b:
            m = (a + b + 1) // 2
            a, b = (m, b) if self.ok(f, m) else (a, m - 1)
        hi_b = a
        return (f.first_token + lo_b, f.first_token + hi_b + 1)


class _Fused:
    """The step tables of :class:`BatchState`, flattened so that a step is a few whole-array calls.

    Each sequence keeps a row of int64 registers, ``regs[b] = (key, rkey, cref, count_0, …, 0)``:

    ``key``    ``state * (V + 2) + 1``: ``key + clip(token, -1, V)`` indexes :attr:`delta`; columns
               -1 and V (any token outside the vocabulary) lead to REJECT;
    ``rkey``   ``state * 2(L + 1) + (L + 1) + remaining`` indexes :attr:`row_index` (the budget
               rows twice over, so a negative remaining past STOP reads a row of equal entries);
    ``cref``   the flat index (into all registers) of the count the state's mask row adds: that of
               its reference target, or the last register, always 0;
    ``count_c`` the entities emitted of command ``Automaton.counted[c]``.

    The row of a sequence is ``row_index[rkey] + regs.flat[cref]``, and a step adds
    ``delta[key + token]`` (the change of every register for that transition) to its registers.
    """

    def __init__(self, a: Automaton):
        n, v, cap, k = a.n_states, a.vocab_size, a.max_length, len(a.counted)
        self.stride, self.width, self.offset = v + 2, 2 * (cap + 1), cap + 1
        self.n_regs = 3 + k + 1
        states = np.arange(n, dtype=np.int64)
        self.key = states * self.stride + 1
        self.rkey = states * self.width + self.offset
        self.cref = 3 + a.ref_column.astype(np.int64)  # the register index within a sequence's row
        nxt = np.full((n, self.stride), a.reject, dtype=np.int64)
        nxt[:, 1 : v + 1] = a.next_state
        delta = np.zeros((n, self.stride, self.n_regs), dtype=np.int64)
        delta[..., 0] = self.key[nxt] - self.key[:, None]
        delta[..., 1] = self.rkey[nxt] - self.rkey[:, None] - 1  # every step spends one token of the budget
        delta[..., 2] = self.cref[nxt] - self.cref[:, None]
        delta[..., 3 : 3 + k] = a.count_step[nxt, :k]
        self.delta = delta.reshape(n * self.stride, self.n_regs)
        self.row_index = np.concatenate([a.row_index, a.row_index], axis=1).astype(np.int64).ravel()


# The clip ufunc itself: np.clip adds a microsecond of argument checks per call.
_clip = getattr(getattr(np, "_core", None), "umath", np).clip


@dataclass(frozen=True)
class _Tables:
    """The runtime tables on one backend and device (indices as int64 for torch)."""

    backend: str
    device: object
    automaton: Automaton
    slot: Any
    done: Any
    allowed_rows: Any
    bias_rows: Any  # 0 where allowed, -inf elsewhere: added to logits
    forced: Any
    delta: Any  # _Fused.delta and .row_index on this backend
    row_index: Any
    fused: _Fused
    torch: Any = None  # the torch module, for the torch backend

    @staticmethod
    def make(a: Automaton, backend: str, device: object, dtype: object) -> _Tables:
        bias = np.where(a.rows, np.float32(0.0), np.float32(-np.inf))
        fused = a._fused()
        if backend == "numpy":
            if dtype is not None:
                bias = bias.astype(dtype)
            return _Tables(
                "numpy", None, a, a.slot, a.done, a.rows, bias, a.forced, fused.delta, fused.row_index, fused
            )
        if backend != "torch":
            raise ValueError(f"unknown backend '{backend}' (numpy or torch)")
        import torch

        def t(x: np.ndarray, dt: object = torch.int64) -> Any:
            return torch.from_numpy(np.array(x)).to(device=device, dtype=dt)  # type: ignore[arg-type]

        return _Tables(
            "torch",
            torch.device(device) if device is not None else torch.device("cpu"),
            a,
            t(a.slot),
            t(a.done, torch.bool),
            t(a.rows, torch.bool),
            t(bias, dtype or torch.float32),
            t(a.forced),
            t(fused.delta),
            t(fused.row_index),
            fused,
            torch,
        )

    def asarray(self, x: np.ndarray) -> Any:
        if self.torch is None:
            return np.array(x)
        return self.torch.as_tensor(x).to(self.device)

    def bias(self, dtype: object) -> _Tables:
        """These tables with bias rows in ``dtype`` (e.g. the logits' half precision)."""
        return self.automaton.tables(self.backend, self.device, dtype)


class BatchState:
    """The automaton state of a batch of sequences: state, remaining budget, reference counts.

    Every operation is a few whole-array calls into preallocated buffers (no Python loop over
    sequences or tokens, no allocation, no host synchronisation), on the arrays' own backend and
    device: ``advance`` is clip, add, gather, add; ``row`` is gather, shift, and, add (see
    :class:`_Fused` for the registers).

    >>> from sslang import load_language
    >>> auto = build_automaton(load_language())
    >>> b = auto.start(1, backend="numpy")
    >>> import numpy as np
    >>> b.advance(np.array([2])); b.advance(np.array([6]))   # PART, then make_door: no wall yet
    >>> bool(b.rejected[0])
    True
    """

    def __init__(self, tables: _Tables, state: Any, remaining: Any, counts: Any):
        self.tables = tables
        f = tables.fused
        state, remaining = np.asarray(state, dtype=np.int64), np.asarray(remaining, dtype=np.int64)
        n, k = len(state), len(tables.automaton.counted)
        regs = np.zeros((n, f.n_regs), dtype=np.int64)
        regs[:, 0], regs[:, 1] = f.key[state], f.rkey[state] + remaining
        regs[:, 2] = np.arange(n) * f.n_regs + f.cref[state]
        if counts is not None:
            regs[:, 3 : 3 + k] = np.asarray(counts)[:, :k]
        v = tables.automaton.vocab_size
        if tables.torch is not None:
            torch, dev = tables.torch, tables.device
            self._regs = tables.asarray(regs)
            self._step = torch.empty_like(self._regs)
            self._idx, self._row = (torch.empty(n, dtype=torch.int64, device=dev) for _ in range(2))
        else:
            self._regs = regs
            self._step = np.empty_like(self._regs)
            self._idx, self._row = np.empty(n, dtype=np.int64), np.empty(n, dtype=np.int64)
            self._lo, self._hi = np.full(n, -1, dtype=np.int64), np.full(n, v, dtype=np.int64)
        # Views made once: the registers flat (cref indexes them) and the columns.
        self._flat = self._regs.reshape(-1)
        self._key, self._rkey, self._cref = self._regs[:, 0], self._regs[:, 1], self._regs[:, 2]
        self._row_valid = False
        self._buffer: Any = None

    def __len__(self) -> int:
        return len(self._key)

    @property
    def automaton(self) -> Automaton:
        return self.tables.automaton

    @property
    def state(self) -> Any:
        """The automaton state of each sequence ([B] int64)."""
        s = self._key // self.tables.fused.stride  # key = state * stride + 1
        return s if self.tables.torch is not None else s.astype(np.int64)

    @property
    def remaining(self) -> Any:
        """Tokens left in each sequence's budget ([B]; negative past STOP)."""
        f = self.tables.fused
        return self._rkey - self.state * f.width - f.offset

    @property
    def counts(self) -> Any:
        """Entities emitted per :attr:`Automaton.counted` command, and a last column of zeros ([B, C + 1])."""
        return self._regs[:, 3:]

    def row(self) -> Any:
        """The mask row of each sequence (an index into ``automaton.rows``), valid until ``advance``."""
        if not self._row_valid:
            t, out = self.tables, self._row
            if t.torch is not None:
                torch = t.torch
                torch.index_select(t.row_index, 0, self._rkey, out=out)
                out.add_(torch.index_select(self._flat, 0, self._cref))
            else:
                np.add(t.row_index[self._rkey], self._flat[self._cref], out=out)
            self._row_valid = True
        return self._row

    def mask(self) -> Any:
        """Allowed tokens per sequence, bool [B, V]."""
        return self.tables.allowed_rows[self.row()]

    def apply(self, logits: Any, out: Any = None) -> Any:
        """``logits`` [B, V] with -inf on every token not allowed (into ``out``, or a reused buffer).

        Apply to raw logits, before temperature, top-k or top-p. Logits must be finite or -inf.
        The returned array is overwritten by the next ``apply`` call unless ``out`` is given.
        """
        t = self.tables
        bias = t.bias_rows
        if logits.dtype != bias.dtype:
            bias = t.bias(logits.dtype).bias_rows
        if out is None:
            out = self._buffer
            if out is None or out.shape != logits.shape or out.dtype != logits.dtype:
                out = self._buffer = (
                    logits.new_empty(logits.shape)
                    if t.torch is not None
                    else np.empty(logits.shape, dtype=logits.dtype)
                )
        if t.torch is not None:
            t.torch.index_select(bias, 0, self.row(), out=out)
            return out.add_(logits)
        bias.take(self.row(), 0, out, "clip")
        return np.add(out, logits, out=out)

    def forced(self) -> Any:
        """The only allowed token of each sequence, or -1 where there is a choice."""
        return self.tables.forced[self.row()]

    def advance(self, tokens: Any) -> None:
        """Consume one token per sequence ([B] ints). A token the grammar does not allow (or outside
        the vocabulary) moves its sequence to REJECT; the budget and reference windows are the mask's."""
        t, idx = self.tables, self._idx
        # Lockstep: every sequence spends one token (past STOP the rows ignore the budget).
        if t.torch is not None:
            t.torch.clamp(tokens, -1, self.automaton.vocab_size, out=idx)
            idx.add_(self._key)
            t.torch.index_select(t.delta, 0, idx, out=self._step)
            self._regs.add_(self._step)
        else:
            _clip(tokens, self._lo, self._hi, out=idx)
            np.add(idx, self._key, out=idx)
            t.delta.take(idx, 0, self._step, "clip")  # in range by construction
            np.add(self._regs, self._step, out=self._regs)
        self._row_valid = False

    @property
    def slots(self) -> Any:
        """The slot of the token each sequence consumed last (the decoder's "type" input)."""
        return self.tables.slot[self.state]

    @property
    def finished(self) -> Any:
        """Sequences past STOP (or rejected): only PAD is allowed."""
        return self.tables.done[self.state]

    @property
    def rejected(self) -> Any:
        """Sequences that consumed a token the automaton does not allow."""
        return self.state == self.automaton.reject


class Cursor:
    """One sequence's automaton state in Python scalars (see :meth:`Automaton.cursor`).

    A step is a few list lookups: :attr:`mask_row` (the current row of ``automaton.rows``, kept up
    to date by ``advance``) is the mask; ``allowed()`` is a read-only view of it (no copy).
    """

    __slots__ = (
        "_inc",
        "_next",
        "_ok",
        "_ref",
        "_reject",
        "_rows",
        "automaton",
        "counts",
        "mask_row",
        "remaining",
        "state",
    )

    def __init__(self, automaton: Automaton, max_length: int, at_start: bool = True):
        if not 2 <= max_length <= automaton.max_length:
            raise ValueError(f"max_length must be in [2, {automaton.max_length}], got {max_length}")
        a = self.automaton = automaton
        self.state = a.start_state if at_start else a.init
        self.remaining = max_length - 1 if at_start else max_length
        self.counts = [0] * (len(a.counted) + 1)
        self._next, self._ok, self._rows, self._ref, self._inc = a._scalar_tables()
        self._reject = a.reject
        self.mask_row = self._rows[self.state][self.remaining] + self.counts[self._ref[self.state]]

    def row(self) -> int:
        return self.mask_row

    def allowed(self) -> np.ndarray:
        """The allowed tokens, bool [V] (a view of the table row)."""
        return self.automaton.rows[self.mask_row]

    def allows(self, token: int) -> bool:
        return 0 <= token < self.automaton.vocab_size and self._ok[self.mask_row][token] == 1

    def forced(self) -> int:
        """The only allowed token, or -1."""
        return self.automaton.forced.item(self.mask_row)

    def advance(self, token: int) -> int:
        """Consume ``token`` (REJECT when it is not allowed); return the new state."""
        try:  # the mask row as bytes (1: allowed); a token >= V raises, a negative one must not wrap
            s = self._next[self.state][token] if token >= 0 and self._ok[self.mask_row][token] else self._reject
        except IndexError:
            s = self._reject
        self.state = s
        r = self.remaining = self.remaining - 1
        col = self._inc[s]
        if col >= 0:
            self.counts[col] += 1
        # Past STOP the budget no longer matters (done rows are equal for every budget).
        self.mask_row = self._rows[s][r if r > 0 else 0] + self.counts[self._ref[s]]
        return s

    @property
    def slot(self) -> int:
        return self.automaton.slot.item(self.state)

    @property
    def finished(self) -> bool:
        return bool(self.automaton.done[self.state])

    def explain(self, token: int) -> str:
        """Why ``token`` is or is not allowed now (see :meth:`Automaton.explain`)."""
        return self.automaton.explain(self.state, token, max(self.remaining, 0), self.counts)
