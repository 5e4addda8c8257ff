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
start (only those a command that may still start needs are kept, and the states
are bounded by ``max_states``: see :class:`Automaton`). Both are folded into the
state id, so they cost nothing per step. Many
states share a slot (all ase commands share the COMMAND slot; each native
command token has its own), and ``slot[state]`` maps each state to exactly one
slot: the slot input the decoder is fed is the automaton state, mapped.

Three things are kept per sequence beside the state: the remaining length budget
(a command may start only if it can finish, with STOP, within the cap; it stays
put once the sequence is finished), in the native profile the number of entities
of each referenced command emitted so far (a reference is an ordinal < that
count, or NONE where declared), and the origin the scene will be detokenized
with (a coordinate token is allowed only where its shifted value is inside the
declared range: each coordinate class reads its row from a per-sequence
register). The mask row of a sequence is
``row_index[state, remaining] + counts[ref_column[state]]``: budget-dependent rows
differ only where a command or PART may start, and a reference state picks the
window row of its count.

The per-step API is :class:`BatchState` (``start``, ``apply``, ``validate``,
``advance``, ``slots``, ``reset``, ``reorder``); :class:`Cursor` is one sequence
in Python scalars. A sequence can start from a prefix (a partial scene, or
tokens), checked against the grammar, the cap and the origin.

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

from .errors import SslangError, TokenizeError
from .scene import Scene
from .tokenizer import Field, Tokenizer, TokenSequence
from .values import Integer, Real, Ref

if TYPE_CHECKING:
    from .language import Language

__all__ = ["MAX_STATES", "Automaton", "BatchState", "Cursor", "DecodeError", "Prefix", "StateInfo", "build_automaton"]

#: The default bound on the automaton's states (its step tables take ~150 KB per state at a 2k vocabulary).
MAX_STATES = 1024

#: A sequence to start from: a partial scene, a TokenSequence (both completed: their STOP is dropped),
#: or token ids from START (taken as they are; a STOP in them finishes the sequence).
Prefix = Scene | TokenSequence | Sequence[int] | np.ndarray


class DecodeError(SslangError):
    """Decoding cannot go on: a row's logits leave no legal token, a prefix or an origin does not fit,
    or the automaton of a language would exceed its size bound. The message names the row and state."""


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
    language: Language,
    profile: str = "native",
    *,
    ordered: bool = True,
    max_states: int = MAX_STATES,
    **options: object,
) -> Automaton:
    """The automaton of ``language.tokenizer(profile, **options)``, cached by the language hash.

    ``ordered`` (default True) keeps commands in the tokenizer's emission order; with False any
    command may follow any other (sequences then still parse, but need not be canonical).
    ``max_states`` bounds the automaton (see :class:`Automaton`); a language that needs more is a
    :class:`DecodeError` saying why.

    >>> from sslang import load_language
    >>> a = build_automaton(load_language(), "ase")
    >>> a is build_automaton(load_language(), "ase"), a.vocab_size, a.tokenizer.profile
    (True, 646, 'ase')
    """
    key = (language.hash, profile, ordered, max_states, tuple(sorted((k, repr(v)) for k, v in options.items())))
    found = _CACHE.get(key)
    if found is None:
        tok = language.tokenizer(profile, **options)
        found = _CACHE[key] = Automaton(tok, ordered=ordered, max_states=max_states)
    return found


_CACHE: dict[tuple, Automaton] = {}


class Automaton:
    """Tables of the decoding automaton of one tokenizer (see the module docstring).

    Prefer :func:`build_automaton` (cached). Attributes are read-only numpy arrays.

    Size: a state carries which of the commands others must reference (``required``) have an
    entity so far, pruned to those a command that may still start needs. In the worst case each
    such command doubles the states; past ``max_states`` the build stops with a
    :class:`DecodeError` naming them (raise the bound, or declare some references optional).
    A command with a field no token of the profile can decode to an accepted value (a profile's
    ``ranges`` that miss the declared range) cannot start; :attr:`undecodable` says why, and so
    does :meth:`explain`.

    >>> from sslang import load_language
    >>> auto = Automaton(load_language().tokenizer("native"))
    >>> states = auto.trace([1, 3])          # START STOP: the empty scene
    >>> auto.slot[states].tolist(), auto.info(states[-1]).kind
    ([1, 3], 'stop')
    """

    def __init__(self, tokenizer: Tokenizer, *, ordered: bool = True, max_states: int = MAX_STATES):
        tok = self.tokenizer = tokenizer
        self.max_states = max_states
        self.language = tokenizer.language
        self.ordered = ordered
        self.vocab_size = tok.vocab_size
        self.max_length = tok.max_length
        self._names = _token_names(tok)
        cmds = tok.commands
        rank = {c: i for i, c in enumerate(cmds)}
        spans = self._span_finder = _SpanFinder(tok)
        self.spans = {c: tuple(spans(f) for f in tok.fields[c]) for c in cmds}
        #: Commands that cannot start because a field has no decodable value, with the reason.
        self.undecodable: dict[str, str] = {
            c: next(
                f"{f.command}.{f.key}: no token of the {tok.profile} profile decodes to "
                + (f.param.type.describe() if f.param is not None else f.kind)
                for f, (a, b) in zip(tok.fields[c], self.spans[c], strict=True)
                if a >= b
            )
            for c in cmds
            if any(a >= b for a, b in self.spans[c])
        }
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
        # Once d is the last command, only the flags of targets some command that may still start
        # needs are kept (in order, those at d's rank or later): states that differ in the rest merge.
        self._keep = {
            d: sum(
                b
                for t, b in self._flag_bit.items()
                if any(t in self.required[e] for e in cmds if not ordered or rank[e] >= rank[d])
            )
            for d in cmds
        }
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
                if len(keys) >= self.max_states:
                    self._too_many_states()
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
                    if not self.required[d] <= have or d in self.undecodable:
                        continue  # a reference could name nothing, or a field has no decodable value
                    t = tok.command_token[d]
                    kept = (flags | self._flag_bit.get(d, 0)) & self._keep[d]
                    out.append((t, t + 1, sid((COMMAND, d, -1, kept))))
            else:  # COMMAND or FIELD: the next token fills field k + 1, or the entity is complete
                fields = tok.fields[c]
                if k + 1 >= len(fields):
                    out += [(part, part + 1, sid((PART, c, -1, flags))), (stop, stop + 1, stop_id)]
                else:
                    f = fields[k + 1]
                    nxt = sid((FIELD, c, k + 1, flags))
                    lo, hi = self.spans[c][k + 1]
                    if _on_axis(f):  # any origin's span lies in the field's tokens; the mask rows narrow it
                        lo, hi = f.first_token, f.first_token + f.size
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
        self.draft_class, self.draft_classes = self._draft_classes()
        self._build_rows(edges, dist)

    def _draft_classes(self) -> tuple[np.ndarray, tuple[str, ...]]:
        """Per state, the class of the token it expects, for drafting (:func:`sslang.decoding.decode`'s
        ``draft``): every coordinate of one axis shares a class (a wall starts where the last one
        ended, an axis-aligned wall keeps one coordinate), any other field is its own, and so are
        the choice of a command and the choice of PART or STOP. -1: nothing to draft (finished)."""
        names: dict[str, int] = {}
        out = np.full(len(self.states), -1, dtype=np.int64)
        for s, info in enumerate(self.states):
            f = info.expects
            if f is not None:
                axis = getattr(f.param.type, "axis", "") if f.param is not None else ""
                name = f"axis {axis}" if axis else f"{f.command}.{f.key}"
            elif info.kind == PART:
                name = "command"
            elif info.kind in (START, FIELD):
                name = "part or stop"
            else:
                continue
            out[s] = names.setdefault(name, len(names))
        return _readonly(out), tuple(names)

    def _too_many_states(self) -> None:
        flagged = ", ".join(self._flag_bit) or "none"
        raise DecodeError(
            f"the decoding automaton of the {self.tokenizer.profile} profile needs more than {self.max_states} "
            f"states: it tracks which of the {len(self._flag_bit)} commands other commands must reference "
            f"({flagged}) have an entity yet, and each can double the states. Declare some of those references "
            "optional (a none value), or raise max_states (the step tables take ~150 KB per state)"
        )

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
            if f is not None and _on_axis(f):  # the static (origin 0) span, not every token of the field
                lo, hi = self.spans[f.command][tok.fields[f.command].index(f)]
                es = [(lo, hi, t) for _, _, t in es]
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
        # Coordinate fields: their spans move with the origin, so the batched step reads their row
        # from a register per class (see _Fused); the static row here is that of origin 0.
        axis_column = np.full(n, -1, dtype=np.int32)
        classes: dict[tuple, int] = {}
        axis_fields: list[Field] = []
        axis_rows: list[int] = []
        for s, info in enumerate(self.states):
            f = info.expects
            if f is not None and _on_axis(f):
                key = _SpanFinder.key(f)
                if key not in classes:
                    classes[key] = len(axis_fields)
                    axis_fields.append(f)
                    lo, hi = self.spans[f.command][tok.fields[f.command].index(f)]
                    axis_rows.append(keys.setdefault(((lo, hi),), len(keys)))
                axis_column[s] = classes[key]
        self.axis_column = _readonly(axis_column)
        #: One field per class of origin-dependent (coordinate) fields, and each class's static row.
        self.axis_fields: tuple[Field, ...] = tuple(axis_fields)
        self.axis_rows = _readonly(np.array(axis_rows, dtype=np.int64))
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
        self._done_list: list[bool] = self.done.tolist()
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
        """Token ids ``state`` accepts at all (no budget, no reference window, any origin), from the bitmask."""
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
            allowed = lo <= token < hi or token == f.none_token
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
                nxt = int(self.next_state[state, token])
                if nxt == self.reject:
                    return f"after PART: {d} cannot start here"
                need = 1 + int(self.dist[nxt])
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
        if d in self.undecodable:
            return f"{d} can never be decoded in this profile: {self.undecodable[d]}"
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
        origin: Sequence[float] | Sequence[Sequence[float] | None] | None = None,
        prefix: Prefix | Sequence[Prefix | None] | None = None,
    ) -> BatchState:
        """A batch of sequences just after START (or after a prefix), each with a cap (total tokens
        including START and STOP).

        ``backend`` is "torch" (tables on ``device``) or "numpy". ``origin`` (one (x, y, z), or one per
        sequence, None for none) is what the scene will be detokenized with: a coordinate token is then
        allowed only where its value, shifted by the origin, is inside the declared range. ``prefix``
        (one for all, or one per sequence) is what each sequence starts with: a partial Scene (say, its
        known walls), a TokenSequence, or token ids from START; it is checked against the grammar, the
        cap and the origin (:class:`DecodeError` naming the position), and the rest is decoded after it.
        See :meth:`BatchState.reset` for the per-row forms.

        >>> from sslang import load_language
        >>> auto = build_automaton(load_language())
        >>> b = auto.start(3, max_length=[2, 100, 2048], backend="numpy")
        >>> b.mask()[:, auto.tokenizer.part].tolist(), b.slots.tolist()
        ([False, True, True], [1, 1, 1])
        >>> b = auto.start(1, 40, backend="numpy", prefix=[1, 2, 5])  # START PART make_wall
        >>> auto.describe(int(b.state[0])), int(b.remaining[0])
        ('state 6: make_wall, next make_wall.a_x', 37)
        """
        batch = BatchState(self.tables(backend, device), batch_size)
        batch.reset(np.arange(batch_size), max_length=max_length, origin=origin, prefix=prefix)
        return batch

    # -- origins and prefixes (off the hot path) ----------------------------------
    def value_span(self, axis_class: int, origin: Sequence[float] | None) -> tuple[int, int]:
        """The tokens [lo, hi) of coordinate class ``axis_class`` (see :attr:`axis_fields`) whose value,
        shifted by ``origin``, the declaration accepts.

        >>> from sslang import load_language
        >>> auto = build_automaton(load_language())
        >>> j = next(j for j, f in enumerate(auto.axis_fields) if f.param.type.axis == "x")
        >>> lo, hi = auto.value_span(j, (0.05, 0.0, 0.0))
        >>> auto.tokenizer.decode_value(auto.axis_fields[j], hi - 1, (0.05, 0.0, 0.0))
        50.0
        """
        return self._span_finder(self.axis_fields[axis_class], origin)

    def origin_spans(self, origin: Sequence[float] | None) -> list[tuple[int, int]]:
        """:meth:`value_span` of every coordinate class; :class:`DecodeError` when one is empty."""
        if origin is None:
            return [self._span_finder(f) for f in self.axis_fields]
        o = tuple(float(v) for v in origin)
        if len(o) != 3 or not all(np.isfinite(o)):
            raise DecodeError(f"an origin is three finite numbers (x, y, z), got {tuple(origin)}")
        out = []
        for f in self.axis_fields:
            lo, hi = self._span_finder(f, o)
            if lo >= hi:
                what = f.param.type.describe() if f.param is not None else f.kind
                raise DecodeError(
                    f"origin {o}: no {f.command}.{f.key} token decodes to {what} once shifted by it "
                    f"(the {self.tokenizer.profile} profile's values are relative to the origin)"
                )
            out.append((lo, hi))
        return out

    def prefix_tokens(self, prefix: Prefix, origin: Sequence[float] | None = None) -> list[int]:
        """A prefix as token ids from START: a Scene is tokenized with ``origin`` (0 when None) and, like a
        TokenSequence, loses its STOP, so decoding goes on after it; token ids are taken as they are."""
        if isinstance(prefix, Scene):
            prefix = self.tokenizer.tokenize(prefix, (0.0, 0.0, 0.0) if origin is None else origin)
        if isinstance(prefix, TokenSequence):
            toks = [int(t) for t in prefix.tokens]
            return toks[:-1] if toks and toks[-1] == self.tokenizer.stop else toks
        return [int(t) for t in (prefix.tolist() if hasattr(prefix, "tolist") else prefix)]  # type: ignore[union-attr]

    def prefix_rows(
        self,
        prefix: Prefix | Sequence[Prefix | None] | None,
        n: int,
        origins: Sequence[Sequence[float] | None] | None = None,
        caps: Sequence[int] | np.ndarray | None = None,
    ) -> list[list[int] | None]:
        """A ``prefix`` argument (one for all rows, or one per row; see :meth:`BatchState.reset`) as token
        ids per row (None: none), each checked with :meth:`prefix_state` against its cap and origin."""
        origins = [None] * n if origins is None else list(origins)
        out: list[list[int] | None] = []
        for b, p in enumerate(_per_row_prefixes(prefix, n, self.tokenizer.pad)):
            if p is None:
                out.append(None)
                continue
            toks = self.prefix_tokens(p, origins[b])
            self.prefix_state(toks, None if caps is None else int(caps[b]), origins[b])
            out.append(toks)
        return out

    def prefix_state(
        self, tokens: Sequence[int], max_length: int | None = None, origin: Sequence[float] | None = None
    ) -> tuple[int, int, list[int]]:
        """(state, remaining budget, counts) after ``tokens`` (from START), checked against the grammar,
        the cap and the origin; :class:`DecodeError` naming the first bad position."""
        cap = self.max_length if max_length is None else int(max_length)
        tok = self.tokenizer
        if not len(tokens) or tokens[0] != tok.start:
            raise DecodeError(f"a prefix starts with START ({tok.start}), got {list(tokens[:1]) or 'nothing'}")
        if len(tokens) > cap:
            raise DecodeError(f"the prefix has {len(tokens)} tokens; the cap is {cap}")
        nxt, ok, rows, ref, inc = self._scalar_tables()
        spans = self.origin_spans(origin) if origin is not None else None
        state, remaining, counts = self.init, cap, [0] * (len(self.counted) + 1)
        for i, t in enumerate(tokens):
            t = int(t)
            j = int(self.axis_column[state])
            if spans is not None and j >= 0:
                lo, hi = spans[j]
                if not lo <= t < hi:
                    f = self.info(state).expects
                    what = f.param.type.describe() if f is not None and f.param is not None else "its range"
                    raise DecodeError(
                        f"prefix position {i}: {f.command}.{f.key} token {t} is outside {what} once shifted by "  # type: ignore[union-attr]
                        f"the origin {tuple(origin)} (tokens [{lo}, {hi}))"  # type: ignore[arg-type]
                    )
            elif not (0 <= t < self.vocab_size and ok[rows[state][max(remaining, 0)] + counts[ref[state]]][t]):
                raise DecodeError(f"prefix position {i}: {self.explain(state, t, max(remaining, 0), counts)}")
            if not self.done[state]:
                remaining -= 1
            state = nxt[state][t]
            if inc[state] >= 0:
                counts[inc[state]] += 1
        return state, remaining, counts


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


def _on_axis(f: Field) -> bool:
    """Whether a field's decoded value is shifted by the origin (a coordinate on an axis)."""
    return f.kind == "real" and f.param is not None and bool(getattr(f.param.type, "axis", ""))


class _SpanFinder:
    """The value tokens of a field that decode to a value its declaration accepts, as [lo, hi).

    The tokenizer's own decoder (``decode_value``, shifted by the origin as ``detokenize`` does) and
    the declaration's check are the judge: a field's tokens can reach past what its declaration
    accepts when a profile's ranges are wider than the declared ones, or once an origin shifts
    them. Numbers decode monotonically, so the accepted set is an interval: its ends are found by
    bisection on "below the minimum" and "above the maximum" (wherever it lies inside the tokens),
    then checked; other kinds are scanned. Spans are memoized per value type and origin.
    """

    def __init__(self, tok: Tokenizer):
        self.tok = tok
        self.memo: dict[tuple, tuple[int, int]] = {}

    @staticmethod
    def key(f: Field) -> tuple:
        return (f.param.type if f.param is not None else None, f.kind, f.first_token, f.size)

    def __call__(self, f: Field, origin: Sequence[float] | None = None) -> tuple[int, int]:
        if f.kind == "ref":
            return (f.first_token, f.first_token + f.size)
        shift = None
        if origin is not None and _on_axis(f):
            shift = float(origin["xyz".index(f.param.type.axis)])  # type: ignore[union-attr]
        key = (*self.key(f), shift or 0.0)
        found = self.memo.get(key)
        if found is None:
            if len(self.memo) > 1 << 16:  # one entry per (type, origin coordinate) met: bounded
                self.memo.clear()
            o = None if not shift else tuple(shift if a == f.param.type.axis else 0.0 for a in "xyz")  # type: ignore[union-attr]
            found = self.memo[key] = self._find(f, o)
        return found

    def _value(self, f: Field, b: int, origin: tuple[float, ...] | None) -> object:
        try:
            if origin is None:
                return self.tok.decode_value(f, f.first_token + b)
            return self.tok.decode_value(f, f.first_token + b, origin)  # type: ignore[call-arg]
        except (TokenizeError, IndexError, ValueError):
            return None

    def _ok(self, f: Field, b: int, origin: tuple[float, ...] | None) -> bool:
        v = self._value(f, b, origin)
        return v is not None and f.param.type.check(v) == ""  # type: ignore[union-attr]

    def _find(self, f: Field, origin: tuple[float, ...] | None) -> tuple[int, int]:
        n, t = f.size, f.param.type  # type: ignore[union-attr]
        if isinstance(t, Real | Integer) and n > 0:
            lo_v, hi_v = float(t.min), float(t.max)

            def below(b: int) -> bool:
                v = self._value(f, b, origin)
                return v is None or float(v) < lo_v  # type: ignore[arg-type]

            def above(b: int) -> bool:
                v = self._value(f, b, origin)
                return v is None or float(v) > hi_v  # type: ignore[arg-type]

            a, b = 0, n  # the first token not below the minimum
            while a < b:
                m = (a + b) // 2
                a, b = (m + 1, b) if below(m) else (a, m)
            lo = a
            a, b = lo - 1, n - 1  # the last token not above the maximum
            while a < b:
                m = (a + b + 1) // 2
                a, b = (m, b) if not above(m) else (a, m - 1)
            hi = a
            if lo > hi:
                return (f.first_token, f.first_token)
            if self._ok(f, lo, origin) and self._ok(f, hi, origin):
                return (f.first_token + lo, f.first_token + hi + 1)
        good = [b for b in range(n) if self._ok(f, b, origin)]
        if not good:
            return (f.first_token, f.first_token)
        if len(good) != good[-1] - good[0] + 1:
            raise DecodeError(f"{f.command}.{f.key}: the accepted values are not one run of tokens")
        return (f.first_token + good[0], f.first_token + good[-1] + 1)


class _Fused:
    """The step tables of :class:`BatchState`, flattened so that a step is a few whole-array calls.

    Each sequence keeps a row of int64 registers,
    ``regs[b] = (key, rkey, cref, count_0, …, count_{C-1}, 0, axis_0, …, axis_{A-1})``:

    ``key``    ``state * (V + 2) + 1``: ``key + clip(token, -1, V)`` indexes :attr:`delta`; columns
               -1 and V (any token outside the vocabulary) lead to REJECT;
    ``rkey``   ``state * 2(L + 1) + (L + 1) + remaining`` indexes :attr:`row_index` (the budget
               rows twice over, so a negative remaining after a rejected token reads a row of equal
               entries); a finished sequence no longer spends its budget;
    ``cref``   the flat index (into all registers) of the register the state's mask row adds: the
               count of its reference target, its coordinate class's row, or the zero register;
    ``count_c`` the entities emitted of command ``Automaton.counted[c]``;
    ``axis_j`` the mask row of coordinate class ``Automaton.axis_fields[j]`` for this sequence's
               origin (the static row, or one of the batch's own rows; the budget part is 0).

    The row of a sequence is ``row_index[rkey] + regs.flat[cref]``, and a step adds
    ``delta[key + token]`` (the change of every register for that transition) to its registers.
    """

    def __init__(self, a: Automaton):
        n, v, cap, k = a.n_states, a.vocab_size, a.max_length, len(a.counted)
        self.stride, self.width, self.offset = v + 2, 2 * (cap + 1), cap + 1
        self.n_counts, self.n_axes = k, len(a.axis_fields)
        self.zero = 3 + k
        self.n_regs = 3 + k + 1 + self.n_axes
        states = np.arange(n, dtype=np.int64)
        self.key = states * self.stride + 1
        self.rkey = states * self.width + self.offset
        cref = 3 + a.ref_column.astype(np.int64)  # a count register, or the zero register
        axis = a.axis_column >= 0
        cref[axis] = self.zero + 1 + a.axis_column[axis]
        self.cref = cref
        nxt = np.full((n, self.stride), a.reject, dtype=np.int64)
        nxt[:, 1 : v + 1] = a.next_state
        spend = (~a.done).astype(np.int64)[:, None]  # a finished sequence keeps its budget
        delta = np.zeros((n, self.stride, self.n_regs), dtype=np.int64)
        delta[..., 0] = self.key[nxt] - self.key[:, None]
        delta[..., 1] = self.rkey[nxt] - self.rkey[:, None] - spend
        delta[..., 2] = self.cref[nxt] - self.cref[:, None]
        delta[..., 3 : 3 + k] = a.count_step[nxt, :k]
        self.delta = delta.reshape(n * self.stride, self.n_regs)
        rows = np.array(a.row_index, dtype=np.int64)
        rows[axis] = 0
        self.row_index = np.concatenate([rows, rows], axis=1).ravel()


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
    """The automaton state of a batch of sequences: state, budget, reference counts, origins.

    The per-step API (a loop of your own; :func:`sslang.decoding.decode` is one)::

        batch = auto.start(B, max_length=caps, device=dev, origin=origins, prefix=prefixes)
        while not batch.finished.all():
            logits = model(tokens, batch.slots)      # the slot of each token is the decoder's type input
            masked = batch.apply(logits)             # raw logits, before temperature / top-k / top-p
            batch.validate(masked)                   # optional: DecodeError if a row has no legal choice
            nxt = pick(masked)                       # any sampler that only picks finite entries
            batch.advance(nxt)                       # now batch.slots is the slot of nxt
        batch.reset(rows, prefix=...)                # continuous batching: new sequences in those rows
        batch.reorder(parents)                       # beam search: row b continues old row parents[b]

    Every step operation is a few whole-array calls into preallocated buffers (no Python loop over
    sequences or tokens, no allocation, no host synchronisation), on the arrays' own backend and
    device: ``advance`` is clip, add, gather, add; ``row`` is gather, gather, add (see
    :class:`_Fused` for the registers). ``reset``, ``reorder`` and ``validate`` are off that path.

    >>> from sslang import load_language
    >>> auto = build_automaton(load_language())
    >>> b = auto.start(1, backend="numpy")
    >>> import numpy as np
    >>> b.advance(np.array([2])); b.advance(np.array([6]))   # PART, then make_door: no wall yet
    >>> bool(b.rejected[0])
    True
    >>> b.reset([0], prefix=[1, 2, 5]); bool(b.rejected[0]), b.slots.tolist()   # START PART make_wall
    (False, [4])
    """

    def __init__(self, tables: _Tables, batch_size: int):
        """An empty batch (every row in INIT); use :meth:`Automaton.start`."""
        self.tables = tables
        f = tables.fused
        n = int(batch_size)
        v = tables.automaton.vocab_size
        if tables.torch is not None:
            torch, dev = tables.torch, tables.device
            self._regs = torch.zeros((n, f.n_regs), dtype=torch.int64, device=dev)
            self._step = torch.empty_like(self._regs)
            self._idx, self._row = (torch.empty(n, dtype=torch.int64, device=dev) for _ in range(2))
        else:
            self._regs = np.zeros((n, f.n_regs), dtype=np.int64)
            self._step = np.empty_like(self._regs)
            self._idx, self._row = np.empty(n, dtype=np.int64), np.empty(n, dtype=np.int64)
            self._lo, self._hi = np.full(n, -1, dtype=np.int64), np.full(n, v, dtype=np.int64)
        # Views made once: the registers flat (cref indexes them) and the columns.
        self._flat = self._regs.reshape(-1)
        self._key, self._rkey, self._cref = self._regs[:, 0], self._regs[:, 1], self._regs[:, 2]
        self._row_valid = False
        self._buffer: Any = None  # apply's result, when no ``out`` is given
        self._gathered: Any = None  # apply's gathered bias rows
        # The mask tables: the automaton's, or the batch's own copy with one row per sequence and
        # coordinate class after them (made when an origin moves a span; see _own_rows).
        self._bias, self._allowed, self._forced = tables.bias_rows, tables.allowed_rows, tables.forced
        self._cast: dict[str, Any] = {}
        self._own = False
        self._base = len(tables.automaton.rows)
        self._caps = np.full(n, tables.automaton.max_length, dtype=np.int64)
        self._origins: list[tuple[float, ...] | None] = [None] * n
        self._spans: list[list[tuple[int, int]] | None] = [None] * n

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
        """Tokens left in each sequence's budget ([B]; kept as it was at STOP once finished)."""
        f = self.tables.fused
        return self._rkey - self.state * f.width - f.offset

    @property
    def counts(self) -> Any:
        """Entities emitted per :attr:`Automaton.counted` command, and a last column of zeros ([B, C + 1])."""
        return self._regs[:, 3 : 4 + self.tables.fused.n_counts]

    @property
    def origins(self) -> list[tuple[float, ...] | None]:
        """The origin of each sequence (None: none), as given to ``start`` or ``reset``."""
        return list(self._origins)

    @property
    def caps(self) -> np.ndarray:
        """The cap of each sequence (total tokens, START and STOP included)."""
        return self._caps.copy()

    def row(self) -> Any:
        """The mask row of each sequence (an index into the mask tables), valid until the next step."""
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
        return self._allowed[self.row()]

    def apply(self, logits: Any, out: Any = None) -> Any:
        """``logits`` [B, V] with -inf on every token not allowed (into ``out``, or a reused buffer).

        Apply to raw logits, before temperature, top-k or top-p. ``out`` may be ``logits`` itself
        (in place; not another view overlapping it). Without ``out`` the returned array is
        overwritten by the next ``apply`` call.
        Logits should be finite or -inf; :meth:`validate` says which row is not.
        """
        t = self.tables
        bias = self._bias
        if logits.dtype != bias.dtype:
            bias = self._bias_as(logits.dtype)
        if out is None:
            out = self._buffer
            if out is None or out.shape != logits.shape or out.dtype != logits.dtype:
                out = self._buffer = self._empty_like(logits)
        elif out is logits or (t.torch is not None and out.data_ptr() == logits.data_ptr()):
            # In place: the rows are gathered into a buffer of their own, then added.
            g = self._gathered
            if g is None or g.shape != logits.shape or g.dtype != logits.dtype:
                g = self._gathered = self._empty_like(logits)
            if t.torch is not None:
                t.torch.index_select(bias, 0, self.row(), out=g)
                return out.add_(g)
            bias.take(self.row(), 0, g, "clip")
            return np.add(out, g, out=out)
        if t.torch is not None:
            t.torch.index_select(bias, 0, self.row(), out=out)
            return out.add_(logits)
        bias.take(self.row(), 0, out, "clip")
        return np.add(out, logits, out=out)

    def apply_rows(self, logits: Any, rows: Any) -> Any:
        """``logits`` [..., V] masked by the mask rows ``rows`` [...] (:meth:`row`'s values, kept from
        earlier states: a drafting loop masks the positions it drafted in one call); a new array."""
        bias = self._bias
        if logits.dtype != bias.dtype:
            bias = self._bias_as(logits.dtype)
        if self.tables.torch is not None:
            return bias.index_select(0, rows.reshape(-1)).view(logits.shape).add_(logits)
        return bias[np.asarray(rows).reshape(-1)].reshape(logits.shape) + logits

    def _empty_like(self, logits: Any) -> Any:
        if self.tables.torch is not None:
            return logits.new_empty(logits.shape)
        return np.empty(logits.shape, dtype=logits.dtype)

    def _bias_as(self, dtype: Any) -> Any:
        if not self._own:
            return self.tables.bias(dtype).bias_rows
        key = str(dtype)
        if key not in self._cast:
            self._cast[key] = self._bias.to(dtype) if self.tables.torch is not None else self._bias.astype(dtype)
        return self._cast[key]

    def validate(self, masked: Any, rows: Any = None) -> None:
        """:class:`DecodeError` naming the first row of ``masked`` (``apply``'s result) that leaves no legal
        choice: every allowed logit -inf, a NaN, or +inf (on a disallowed token, +inf turns NaN).
        ``rows`` (bool [B]) limits the check to those rows. One reduction and one host synchronisation.

        >>> import numpy as np
        >>> from sslang import load_language
        >>> auto = build_automaton(load_language())
        >>> b = auto.start(2, backend="numpy")
        >>> z = np.zeros((2, auto.vocab_size), dtype=np.float32); z[1] = -np.inf
        >>> b.validate(b.apply(z))
        Traceback (most recent call last):
        ...
        sslang.automaton.DecodeError: row 1 (state 1: START): every allowed token has logit -inf; ...
        """
        best = masked.amax(dim=-1) if self.tables.torch is not None else masked.max(axis=-1)
        ok = self.tables.torch.isfinite(best) if self.tables.torch is not None else np.isfinite(best)
        if rows is not None:
            ok = ok | ~rows
        if bool(ok.all()):
            return
        b = int((~ok).nonzero()[0][0]) if self.tables.torch is None else int((~ok).nonzero()[0, 0])
        row = np.asarray(masked[b].float().cpu() if self.tables.torch is not None else masked[b], dtype=np.float64)
        allowed = np.asarray(self.mask()[b].cpu() if self.tables.torch is not None else self.mask()[b])
        a = self.automaton
        name = a._name
        if np.isnan(row[~allowed]).any():
            k = int(np.flatnonzero(np.isnan(row) & ~allowed)[0])
            why = f"logit NaN or +inf on {name(k)}, which is not allowed here"
        elif np.isnan(row).any():
            why = f"logit NaN on allowed token {name(int(np.flatnonzero(np.isnan(row))[0]))}"
        elif np.isposinf(row).any():
            why = f"logit +inf on allowed token {name(int(np.flatnonzero(np.isposinf(row))[0]))}"
        else:
            why = "every allowed token has logit -inf"
        ids = np.flatnonzero(allowed)
        some = ", ".join(name(int(k)) for k in ids[:3]) + (", …" if len(ids) > 3 else "")
        state = int(self.state[b])
        raise DecodeError(f"row {b} ({a.describe(state)}): {why}; the grammar allows {len(ids)} tokens here ({some})")

    def forced(self) -> Any:
        """The only allowed token of each sequence, or -1 where there is a choice."""
        return self._forced[self.row()]

    def snapshot(self) -> Any:
        """A copy of every sequence's registers (state, budget, counts), for :meth:`restore`: a
        loop that advances along tokens it may take back (drafting) saves and restores them."""
        return self._regs.clone() if self.tables.torch is not None else self._regs.copy()

    def restore(self, snapshot: Any) -> None:
        """Go back to a :meth:`snapshot` of this batch (same rows, no reset or reorder since)."""
        if self.tables.torch is not None:
            self._regs.copy_(snapshot)
        else:
            self._regs[...] = snapshot
        self._row_valid = False

    def advance(self, tokens: Any) -> None:
        """Consume one token per sequence ([B] ints). A token the grammar does not allow in the state (or
        outside the vocabulary) moves its sequence to REJECT; the budget, the reference windows and the
        origin's spans are the mask's, so pick tokens from the mask (``apply`` / ``mask``)."""
        t, idx = self.tables, self._idx
        # Lockstep: every sequence spends one token (finished ones keep their budget).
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

    # -- off the hot path -----------------------------------------------------------
    def reset(
        self,
        rows: Sequence[int] | np.ndarray | Any,
        *,
        max_length: int | Sequence[int] | None = None,
        origin: Sequence[float] | Sequence[Sequence[float] | None] | None = None,
        prefix: Prefix | Sequence[Prefix | None] | None = None,
    ) -> None:
        """Start new sequences in ``rows`` (continuous batching): just after START, or after ``prefix``.

        ``max_length`` (one, or one per row; default: the row's cap so far), ``origin`` (one (x, y, z),
        or one per row; default none) and ``prefix`` (one for all rows, or one per row: a Scene, a
        TokenSequence, token ids from START, or None; a 2-D array gives one row each, trailing PAD
        dropped) are as in :meth:`Automaton.start`. Other rows are untouched.
        """
        a, f = self.automaton, self.tables.fused
        rows = np.atleast_1d(np.asarray(rows.cpu() if hasattr(rows, "cpu") else rows, dtype=np.int64))
        n = len(rows)
        caps = np.broadcast_to(
            np.asarray(self._caps[rows] if max_length is None else max_length, dtype=np.int64), (n,)
        ).copy()
        if n and (caps.min() < 2 or caps.max() > a.max_length):
            raise ValueError(
                f"max_length must be in [2, {a.max_length}] (START and STOP), got {caps.min()}..{caps.max()}"
            )
        origins = _per_row_origins(origin, n)
        prefixes = _per_row_prefixes(prefix, n, a.tokenizer.pad)
        host = np.zeros((n, f.n_regs), dtype=np.int64)
        s0 = a.start_state  # just after START, unless a prefix says otherwise
        host[:, 0], host[:, 1], host[:, 2] = f.key[s0], f.rkey[s0] + caps - 1, rows * f.n_regs + f.cref[s0]
        spans: list[list[tuple[int, int]] | None] = [None] * n
        for i, (b, cap, o, p) in enumerate(zip(rows, caps, origins, prefixes, strict=True)):
            if o is not None:
                spans[i] = a.origin_spans(o)
            if p is not None:
                state, remaining, counts = a.prefix_state(a.prefix_tokens(p, o), int(cap), o)
                host[i, 0] = f.key[state]
                host[i, 1] = f.rkey[state] + remaining
                host[i, 2] = int(b) * f.n_regs + f.cref[state]
                host[i, 3 : 3 + f.n_counts] = counts[: f.n_counts]
        static = [a._span_finder(fl) for fl in a.axis_fields]
        moved = any(s is not None and s != static for s in spans)
        if moved and not self._own:
            self._own_rows()
        for i, b in enumerate(rows):
            self._caps[b] = caps[i]
            self._origins[b] = None if origins[i] is None else tuple(float(v) for v in origins[i])  # type: ignore[union-attr]
            self._spans[b] = spans[i]
        if self._own:
            host[:, 4 + f.n_counts :] = self._base + rows[:, None] * f.n_axes + np.arange(f.n_axes)
            self._fill_rows(rows)
        else:
            host[:, 4 + f.n_counts :] = a.axis_rows
        if self.tables.torch is not None:
            torch = self.tables.torch
            self._regs[torch.as_tensor(rows, device=self.tables.device)] = torch.as_tensor(
                host, device=self.tables.device
            )
        else:
            self._regs[rows] = host
        self._row_valid = False

    def reorder(self, indices: Sequence[int] | np.ndarray | Any) -> None:
        """Row ``b`` continues what row ``indices[b]`` was (beam search: the parent of each beam).
        Registers, caps, origins and the batch's own mask rows follow; the state of every row is copied."""
        f = self.tables.fused
        n = len(self)
        host = np.asarray(indices.cpu() if hasattr(indices, "cpu") else indices, dtype=np.int64).reshape(-1)
        if len(host) != n or (n and (host.min() < 0 or host.max() >= n)):
            raise ValueError(f"reorder needs {n} row indices in [0, {n}), got {host.tolist()[:8]}…")
        shift = (np.arange(n, dtype=np.int64) - host) * f.n_regs  # cref indexes the flat registers
        if self.tables.torch is not None:
            torch, dev = self.tables.torch, self.tables.device
            idx = torch.as_tensor(host, device=dev)
            torch.index_select(self._regs, 0, idx, out=self._step)
            self._regs.copy_(self._step)
            self._cref.add_(torch.as_tensor(shift, device=dev))
        else:
            self._regs[...] = self._regs[host]
            self._cref += shift
        self._caps = self._caps[host]
        self._origins = [self._origins[i] for i in host]
        self._spans = [self._spans[i] for i in host]
        if self._own:
            rows = np.arange(n, dtype=np.int64)
            pos = self._base + rows[:, None] * f.n_axes + np.arange(f.n_axes)
            if self.tables.torch is not None:
                self._regs[:, 4 + f.n_counts :] = torch.as_tensor(pos, device=dev)
            else:
                self._regs[:, 4 + f.n_counts :] = pos
            self._fill_rows(rows)
        self._row_valid = False

    def _own_rows(self) -> None:
        """Give this batch its own mask tables: the automaton's rows, then one row per sequence and
        coordinate class (row ``base + b * A + j``), rewritten when a row's origin changes."""
        f = self.tables.fused
        extra = len(self) * f.n_axes
        if self.tables.torch is not None:
            torch = self.tables.torch
            t = self.tables
            self._bias = torch.cat([t.bias_rows, t.bias_rows[:1].expand(extra, -1)]).contiguous()
            self._allowed = torch.cat([t.allowed_rows, t.allowed_rows[:1].expand(extra, -1)]).contiguous()
            self._forced = torch.cat([t.forced, t.forced[:1].expand(extra)]).contiguous()
        else:
            t = self.tables
            self._bias = np.concatenate([t.bias_rows, np.repeat(t.bias_rows[:1], extra, 0)])
            self._allowed = np.concatenate([t.allowed_rows, np.repeat(t.allowed_rows[:1], extra, 0)])
            self._forced = np.concatenate([t.forced, np.repeat(t.forced[:1], extra)])
        self._own = True
        rows = np.arange(len(self), dtype=np.int64)
        pos = self._base + rows[:, None] * f.n_axes + np.arange(f.n_axes)
        if self.tables.torch is not None:
            self._regs[:, 4 + f.n_counts :] = self.tables.torch.as_tensor(pos, device=self.tables.device)
        else:
            self._regs[:, 4 + f.n_counts :] = pos
        self._fill_rows(rows)

    def _fill_rows(self, rows: np.ndarray) -> None:
        """Write the coordinate rows of ``rows`` from their spans (static where a row has no origin)."""
        a, f = self.automaton, self.tables.fused
        if not len(rows) or not f.n_axes:
            return
        static = [a._span_finder(fl) for fl in a.axis_fields]
        allowed = np.zeros((len(rows), f.n_axes, a.vocab_size), dtype=bool)
        forced = np.full((len(rows), f.n_axes), -1, dtype=np.int64)
        for i, b in enumerate(rows):
            for j, (lo, hi) in enumerate(self._spans[b] or static):
                allowed[i, j, lo:hi] = True
                if hi - lo == 1:
                    forced[i, j] = lo
        at = (self._base + rows[:, None] * f.n_axes + np.arange(f.n_axes)).reshape(-1)
        allowed = allowed.reshape(-1, a.vocab_size)
        bias = np.where(allowed, 0.0, -np.inf)
        if self.tables.torch is not None:
            torch, dev = self.tables.torch, self.tables.device
            idx = torch.as_tensor(at, device=dev)
            self._allowed[idx] = torch.as_tensor(allowed, device=dev)
            self._bias[idx] = torch.as_tensor(bias, device=dev, dtype=self._bias.dtype)
            self._forced[idx] = torch.as_tensor(forced.reshape(-1), device=dev, dtype=self._forced.dtype)
        else:
            self._allowed[at] = allowed
            self._bias[at] = bias
            self._forced[at] = forced.reshape(-1)
        self._cast.clear()


def _per_row_origins(origin: Any, n: int) -> list[Sequence[float] | None]:
    if origin is None:
        return [None] * n
    arr = np.asarray(origin, dtype=object)
    if arr.ndim == 1 and len(arr) == 3 and all(isinstance(v, int | float | np.number) for v in arr):
        return [tuple(float(v) for v in arr)] * n
    rows = list(origin)
    if len(rows) != n:
        raise ValueError(f"origin: one (x, y, z), or one per sequence ({n}); got {len(rows)}")
    return [None if o is None else tuple(float(v) for v in o) for o in rows]


def _per_row_prefixes(prefix: Any, n: int, pad: int) -> list[Any]:
    if prefix is None:
        return [None] * n
    if isinstance(prefix, Scene | TokenSequence):
        return [prefix] * n
    if hasattr(prefix, "ndim") and prefix.ndim == 2:  # an array or tensor, one row each
        rows = [[int(t) for t in r] for r in (prefix.tolist() if hasattr(prefix, "tolist") else prefix)]
        out = []
        for r in rows:
            while r and r[-1] == pad:
                r.pop()
            out.append(r)
        prefix = out
    elif hasattr(prefix, "ndim") or (len(prefix) and isinstance(prefix[0], int | np.integer)):
        return [prefix] * n  # one token sequence for every row
    rows = list(prefix)
    if len(rows) != n:
        raise ValueError(f"prefix: one for every sequence, or one per sequence ({n}); got {len(rows)}")
    return rows


class Cursor:
    """One sequence's automaton state in Python scalars (see :meth:`Automaton.cursor`).

    A step is a few list lookups: :attr:`mask_row` (the current row of ``automaton.rows``, kept up
    to date by ``advance``) is the mask; ``allowed()`` is a read-only view of it (no copy).
    """

    __slots__ = (
        "_done",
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
        self._done = a._done_list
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
        r = self.remaining
        if not self._done[self.state]:  # a finished sequence keeps its budget
            r = self.remaining = r - 1
        self.state = s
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
